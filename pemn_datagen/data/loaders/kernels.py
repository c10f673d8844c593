"""numba kernels that gather trajectory windows and nearby map features."""

from __future__ import annotations

import numpy as np

from ...jit import njit


def _flat2(x: np.ndarray) -> np.ndarray:
    """A view of (B, N, ...) as (B * N, ...)."""
    out = x.view()
    out.shape = (x.shape[0] * x.shape[1], *x.shape[2:])
    return out


@njit(cache=True, nogil=True, inline="always")
def _put(dst, r, k, state, e, t, a, C, agent, x0, y0, c, s, ix, iy, iyaw, ivx, ivy, yaw0):
    """dst[r, k, :C] = the first C channels of state[e, t, a], in the frame at (x0, y0,
    yaw0) (c, s: its cos and sin) if agent (full indices: no array views in the loop)."""
    for ch in range(C):
        dst[r, k, ch] = state[e, t, a, ch]
    if agent:
        dx = state[e, t, a, ix] - x0
        dy = state[e, t, a, iy] - y0
        vx = state[e, t, a, ivx]
        vy = state[e, t, a, ivy]
        if ix < C:
            dst[r, k, ix] = c * dx + s * dy
        if iy < C:
            dst[r, k, iy] = c * dy - s * dx
        if iyaw < C:  # both in [-pi, pi): one turn at most
            d = state[e, t, a, iyaw] - yaw0
            if d >= np.pi:
                d -= 2 * np.pi
            elif d < -np.pi:
                d += 2 * np.pi
            dst[r, k, iyaw] = d
        if ivx < C:
            dst[r, k, ivx] = c * vx + s * vy
        if ivy < C:
            dst[r, k, ivy] = c * vy - s * vx


@njit(cache=True, nogil=True)
def _fill_windows(state, valid, present, alpha, role, outcome, level, episode, e, a, t, rows,
                  H, F, agent, ix, iy, iyaw, ivx, ivy, C, hist, hist_ok, fut, fut_ok, nb_x,
                  nb_ok, nb_mask, nb_id, nb_alpha, nb_role, nb_outcome, origin, o_alpha, o_role,
                  o_outcome, o_level, o_episode, o_agent, o_step):  # fmt: skip
    """Windows (e[j], a[j], t[j]) into rows rows[j] of the (zeroed) outputs: the agent's
    H + F steps, its N nearest neighbours (on the road at t first, by distance, then the
    other present agents by id) over the neighbour steps, the frame origin and the labels.
    ``nb_x`` and ``nb_ok`` come flattened to (B * N, Wn, C) and (B * N, Wn)."""
    _, T, A, _ = state.shape
    N = nb_mask.shape[1]
    Wn = nb_x.shape[1]
    key = np.empty(A)
    order = np.empty(A, np.int64)
    for j in range(len(e)):
        r, ei, ai, ti = rows[j], e[j], a[j], t[j]
        x0 = state[ei, ti, ai, ix]
        y0 = state[ei, ti, ai, iy]
        yaw0 = state[ei, ti, ai, iyaw]
        c, s = np.cos(yaw0), np.sin(yaw0)
        origin[r, 0], origin[r, 1], origin[r, 2] = x0, y0, yaw0
        o_alpha[r] = alpha[ei, ai]
        o_role[r] = role[ei, ai]
        o_outcome[r] = outcome[ei, ai]
        o_level[r] = level[ei]
        o_episode[r] = episode[ei]
        o_agent[r] = ai
        o_step[r] = ti
        for k in range(H + F):
            tt = ti - H + 1 + k
            if tt < 0 or tt >= T or not valid[ei, tt, ai]:
                continue
            if k < H:
                hist_ok[r, k] = True
                _put(hist, r, k, state, ei, tt, ai, C, agent, x0, y0, c, s, ix, iy, iyaw,
                     ivx, ivy, yaw0)  # fmt: skip
            else:
                fut_ok[r, k - H] = True
                _put(fut, r, k - H, state, ei, tt, ai, C, agent, x0, y0, c, s, ix, iy, iyaw,
                     ivx, ivy, yaw0)  # fmt: skip
        for o in range(A):
            order[o] = o
            if o == ai or not present[ei, o]:
                key[o] = np.inf
            elif valid[ei, ti, o]:
                dx = state[ei, ti, o, ix] - x0
                dy = state[ei, ti, o, iy] - y0
                key[o] = np.sqrt(dx * dx + dy * dy)
            else:
                key[o] = 1.0e6 + o
        for i in range(1, A):  # insertion sort: A is small; stable
            o = order[i]
            m = i - 1
            while m >= 0 and key[order[m]] > key[o]:
                order[m + 1] = order[m]
                m -= 1
            order[m + 1] = o
        for slot in range(N):
            o = order[slot] if slot < A else -1
            if o < 0 or not np.isfinite(key[o]):
                nb_id[r, slot] = -1
                nb_alpha[r, slot] = np.nan
                nb_role[r, slot] = -1
                nb_outcome[r, slot] = -1
                continue
            nb_mask[r, slot] = True
            nb_id[r, slot] = o
            nb_alpha[r, slot] = alpha[ei, o]
            nb_role[r, slot] = role[ei, o]
            nb_outcome[r, slot] = outcome[ei, o]
            row = r * N + slot
            for k in range(Wn):
                tt = ti - H + 1 + k
                if tt < 0 or tt >= T or not valid[ei, tt, o]:
                    continue
                nb_ok[row, k] = True
                _put(nb_x, row, k, state, ei, tt, o, C, agent, x0, y0, c, s, ix, iy, iyaw,
                     ivx, ivy, yaw0)  # fmt: skip


@njit(cache=True, nogil=True)
def _fill_nearest(centre, ok, pts, pts_ok, e, rows, origin, radius, agent, out, out_ok,
                  feature_ok):  # fmt: skip
    """For each window j, the k = out.shape[1] map features of episode e[j] whose centres
    lie nearest to the origin (within ``radius``), nearest first: points (k, P, 2) into
    out[rows[j]] (in the window's frame if agent), their mask into out_ok[rows[j]] and
    which slots hold a feature into feature_ok[rows[j]]."""
    Q = centre.shape[1]
    K = out.shape[1]
    P = out.shape[2]
    dist = np.empty(Q)
    order = np.empty(Q, np.int64)
    for j in range(len(e)):
        r, ei = rows[j], e[j]
        x0, y0, yaw0 = origin[r, 0], origin[r, 1], origin[r, 2]
        c, s = np.cos(yaw0), np.sin(yaw0)
        n = 0
        for q in range(Q):
            if not ok[ei, q]:
                continue
            dx = centre[ei, q, 0] - x0
            dy = centre[ei, q, 1] - y0
            d = np.sqrt(dx * dx + dy * dy)
            if d > radius:
                continue
            m = n - 1  # insertion into the sorted prefix
            while m >= 0 and dist[m] > d:
                dist[m + 1] = dist[m]
                order[m + 1] = order[m]
                m -= 1
            dist[m + 1] = d
            order[m + 1] = q
            n += 1
        for slot in range(min(n, K)):
            q = order[slot]
            feature_ok[r, slot] = True
            for i in range(P):
                if not pts_ok[ei, q, i]:
                    continue
                out_ok[r, slot, i] = True
                px, py = pts[ei, q, i, 0], pts[ei, q, i, 1]
                if agent:
                    px, py = c * (px - x0) + s * (py - y0), c * (py - y0) - s * (px - x0)
                out[r, slot, i, 0] = px
                out[r, slot, i, 1] = py
