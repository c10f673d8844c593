"""The map sampler's numba core: level parameters + 64-bit seed -> map arrays.

One implementation serves both ``scenario.sample_map`` (one map, as a ``RoadMap``) and the
engine's auto-reset (``sample_into``: many maps straight into the engine's buffers, in
parallel), so a map is the same wherever it is drawn. Random numbers come from splitmix64
seeded with the map seed and the level: 64-bit seeds, no collisions between streams.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from ..config import EngineSpec, LevelSpec
from ..jit import njit

GEOMETRIES = ("straight", "arc", "s_bend")

# indices into the float64 level-parameter vector
(
    G_LEN0, G_LEN1, G_W0, G_W1, G_VAR0, G_VAR1, G_DEPTH0, G_DEPTH1, G_TURN0, G_TURN1,
    G_SPACING, G_CNT0, G_CNT1, G_OLEN0, G_OLEN1, G_FREE0, G_FREE1, G_GAP0, G_GAP1,
    G_FIRST, G_MARGIN, G_OFF0, G_OFF1, G_QUEUE, G_SPD0, G_SPD1, G_DEL0, G_DEL1, G_JIT,
    G_SOLO, G_DT, G_GOAL, G_LEVEL, G_NGEOM, G_GEOM,  # G_GEOM.. : geometry codes
) = range(35)  # fmt: skip

# indices into the float64 per-map scalar output
M_LENGTH, M_NSEG, M_NOBS, M_GEOM, M_WIDTH, M_VAR, M_DEPTH, M_TURN, M_SIDE0, M_SOLO = range(10)
N_SCALARS = 10


def level_params(level: LevelSpec, engine: EngineSpec) -> np.ndarray:
    """The level's distributions as the float64 vector the kernels read, each value written
    at its named index (``G_*``), the geometry codes from ``G_GEOM`` on."""
    r, o, s = level.road, level.obstacles, level.spawn
    g = np.zeros(G_GEOM + len(r.geometry), np.float64)
    g[G_LEN0], g[G_LEN1] = r.length_m
    g[G_W0], g[G_W1] = r.width_m
    g[G_VAR0], g[G_VAR1] = r.width_variation_m
    g[G_DEPTH0], g[G_DEPTH1] = r.bottleneck_depth_m
    g[G_TURN0], g[G_TURN1] = math.radians(r.turn_deg[0]), math.radians(r.turn_deg[1])
    g[G_SPACING] = r.point_spacing_m
    g[G_CNT0], g[G_CNT1] = o.count
    g[G_OLEN0], g[G_OLEN1] = o.length_m
    g[G_FREE0], g[G_FREE1] = o.free_width_m
    g[G_GAP0], g[G_GAP1] = o.gap_m
    g[G_FIRST] = {"random": 0.0, "right": -1.0, "left": 1.0}[o.first_side]
    g[G_MARGIN] = o.end_margin_m
    g[G_OFF0], g[G_OFF1] = s.offset_m
    g[G_QUEUE] = s.spacing_m
    g[G_SPD0], g[G_SPD1] = s.speed_mps
    g[G_DEL0], g[G_DEL1] = s.delay_s
    g[G_JIT] = s.lateral_jitter_m
    g[G_SOLO] = s.solo_prob
    g[G_DT] = engine.dt_s
    g[G_GOAL] = engine.goal_margin_m
    g[G_LEVEL] = level.level
    g[G_NGEOM] = len(r.geometry)
    g[G_GEOM:] = [GEOMETRIES.index(x) for x in r.geometry]
    return g


def buffer_sizes(level: LevelSpec) -> tuple[int, int, int]:
    """(points, obstacles, agents) a map of this level can need."""
    n_pts = math.ceil(level.road.length_m[1] / level.road.point_spacing_m) + 1
    return n_pts, max(level.obstacles.count[1], 1), 2 * level.spawn.agents_per_end


def seed_state(seed: int, level: int) -> np.uint64:
    """The splitmix64 start state of a map: its seed mixed with the level."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed: must be an integer, got {type(seed).__name__} {seed!r}")
    mixed = (int(seed) ^ (int(level) * 0x632BE59BD9B4E019)) & (2**64 - 1)
    return np.uint64(mixed)


_jit = njit(cache=True, nogil=True)


@_jit
def _rand(st):
    """Next uniform in [0, 1) of the splitmix64 stream in st[0]."""
    st[0] += np.uint64(0x9E3779B97F4A7C15)
    z = st[0]
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@_jit
def _uni(st, lo, hi):
    return lo + (hi - lo) * _rand(st)


@_jit
def _pose_at(pts, s, n_seg, q):
    """x, y and segment heading at arc length q of the polyline."""
    j = 0
    while j < n_seg - 1 and s[j + 1] < q:
        j += 1
    ex = pts[j + 1, 0] - pts[j, 0]
    ey = pts[j + 1, 1] - pts[j, 1]
    t = (q - s[j]) / (s[j + 1] - s[j])
    return pts[j, 0] + t * ex, pts[j, 1] + t * ey, math.atan2(ey, ex)


@_jit
def _interp(s, v, n, q):
    if q <= s[0]:
        return v[0]
    for j in range(n - 1):
        if q <= s[j + 1]:
            return v[j] + (q - s[j]) / (s[j + 1] - s[j]) * (v[j + 1] - v[j])
    return v[n - 1]


@_jit
def sample_core(
    state,
    g,
    pts,
    s,
    hw,
    obstacles,
    obstacle_s,
    sides,
    free,
    spawn,
    direction,
    start_step,
    present,
    scal,
):
    """Draw one map into the given arrays (see ``scenario.sample_map`` for the meaning)."""
    st = np.empty(1, dtype=np.uint64)
    st[0] = state
    _rand(st)  # decorrelate nearby seeds
    n_geom = int(g[G_NGEOM])
    geom = int(g[G_GEOM + min(int(_rand(st) * n_geom), n_geom - 1)])
    length = _uni(st, g[G_LEN0], g[G_LEN1])
    n_seg = max(2, int(math.ceil(length / g[G_SPACING] - 1e-9)))
    turn = _uni(st, g[G_TURN0], g[G_TURN1])
    if _rand(st) >= 0.5:
        turn = -turn
    # centreline: integrate the heading finely, keep every 8th point
    fine = 8
    dsf = length / (n_seg * fine)
    x = 0.0
    y = 0.0
    pts[0, 0] = 0.0
    pts[0, 1] = 0.0
    for k in range(n_seg * fine):
        sm = (k + 0.5) * dsf
        if geom == 0:
            th = 0.0
        elif geom == 1:
            th = turn * (sm / length - 0.5)
        else:
            th = turn * math.sin(2.0 * math.pi * sm / length)
        x += math.cos(th) * dsf
        y += math.sin(th) * dsf
        if (k + 1) % fine == 0:
            pts[(k + 1) // fine, 0] = x
            pts[(k + 1) // fine, 1] = y
    s[0] = 0.0
    for j in range(n_seg):
        s[j + 1] = s[j] + math.hypot(pts[j + 1, 0] - pts[j, 0], pts[j + 1, 1] - pts[j, 1])
    length = s[n_seg]  # the road is the polyline
    # width profile: slow variation and an optional bottleneck
    width0 = _uni(st, g[G_W0], g[G_W1])
    var = _uni(st, g[G_VAR0], g[G_VAR1])
    wavelength = _uni(st, 60.0, 120.0)
    phase = _uni(st, 0.0, 2.0 * math.pi)
    depth = _uni(st, g[G_DEPTH0], g[G_DEPTH1])
    centre = _uni(st, length / 3.0, 2.0 * length / 3.0)
    half = _uni(st, 15.0, 25.0)
    for j in range(n_seg + 1):
        w = width0 + var * math.sin(2.0 * math.pi * s[j] / wavelength + phase)
        if depth > 0.0:
            u = min(max((s[j] - centre) / half, -1.0), 1.0)
            w -= depth * math.cos(u * math.pi / 2.0) ** 2
        hw[j] = 0.5 * w
    # obstacles on alternating sides; the gaps between them are the avoidance areas
    n_obs = int(g[G_CNT0]) + min(
        int(_rand(st) * (g[G_CNT1] - g[G_CNT0] + 1)), int(g[G_CNT1] - g[G_CNT0])
    )
    total = 0.0
    for i in range(n_obs):
        obstacle_s[i, 1] = _uni(st, g[G_OLEN0], g[G_OLEN1])  # length, for now
        free[i] = _uni(st, g[G_FREE0], g[G_FREE1])
        total += obstacle_s[i, 1]
    gaps = np.empty(max(n_obs - 1, 0))
    slack = 0.0
    for i in range(n_obs - 1):
        gaps[i] = _uni(st, g[G_GAP0], g[G_GAP1])
        total += gaps[i]
        slack += gaps[i] - g[G_GAP0]
    room = length - 2.0 * g[G_MARGIN]
    if n_obs > 1 and total > room:  # squeeze the gaps towards their lower bound to fit
        f = min(1.0, (total - room) / max(slack, 1e-9))
        for i in range(n_obs - 1):
            total -= (gaps[i] - g[G_GAP0]) * f
            gaps[i] -= (gaps[i] - g[G_GAP0]) * f
    cursor = g[G_MARGIN] + _rand(st) * max(room - total, 0.0)
    side0 = int(g[G_FIRST])
    if side0 == 0:
        side0 = -1 if _rand(st) < 0.5 else 1
    for i in range(n_obs):
        ln = obstacle_s[i, 1]
        side = side0 if i % 2 == 0 else -side0
        s_c = cursor + 0.5 * ln
        px, py, yaw = _pose_at(pts, s, n_seg, s_c)
        h = _interp(s, hw, n_seg + 1, s_c)
        w = 2.0 * h - free[i]
        d_c = side * (h - 0.5 * w)
        obstacles[i, 0] = px - math.sin(yaw) * d_c
        obstacles[i, 1] = py + math.cos(yaw) * d_c
        obstacles[i, 2] = yaw
        obstacles[i, 3] = ln
        obstacles[i, 4] = w
        obstacle_s[i, 0] = cursor
        obstacle_s[i, 1] = cursor + ln
        sides[i] = side
        cursor += ln + (gaps[i] if i < n_obs - 1 else 0.0)
    # spawns: left cars drive +s in d < 0, right cars drive -s in d > 0; k = 0 leads
    n_agents = spawn.shape[0]
    n_end = n_agents // 2
    for end in range(2):
        sign = 1 if end == 0 else -1
        offset = _uni(st, g[G_OFF0], g[G_OFF1])
        for k in range(n_end):
            a = end * n_end + k
            r = offset + (n_end - 1 - k) * g[G_QUEUE]
            s_a = r if sign > 0 else length - r
            px, py, yaw = _pose_at(pts, s, n_seg, s_a)
            h = _interp(s, hw, n_seg + 1, s_a)
            d = -sign * 0.5 * h + _uni(st, -g[G_JIT], g[G_JIT])
            spawn[a, 0] = px - math.sin(yaw) * d
            spawn[a, 1] = py + math.cos(yaw) * d
            heading = yaw if sign > 0 else yaw + math.pi
            spawn[a, 2] = (heading + math.pi) % (2.0 * math.pi) - math.pi
            spawn[a, 3] = _uni(st, g[G_SPD0], g[G_SPD1])
            direction[a] = sign
            start_step[a] = int(round(_uni(st, g[G_DEL0], g[G_DEL1]) / g[G_DT]))
            present[a] = True
    solo = _rand(st) < g[G_SOLO]
    if solo:
        keep = 0 if _rand(st) < 0.5 else 1
        for a in range(n_agents):
            present[a] = (a // n_end) == keep
    scal[M_LENGTH] = length
    scal[M_NSEG] = n_seg
    scal[M_NOBS] = n_obs
    scal[M_GEOM] = geom
    scal[M_WIDTH] = width0
    scal[M_VAR] = var
    scal[M_DEPTH] = depth
    scal[M_TURN] = turn
    scal[M_SIDE0] = side0
    scal[M_SOLO] = 1.0 if solo else 0.0


@_jit
def edges_of(pts, hw, n_pts, left, right):
    """Road edges: the centreline offset by the half width along each point's left normal."""
    for j in range(n_pts):
        lo = max(j - 1, 0)
        hi = min(j + 1, n_pts - 1)
        tx = pts[hi, 0] - pts[lo, 0]
        ty = pts[hi, 1] - pts[lo, 1]
        ln = math.hypot(tx, ty)
        nx = -ty / ln
        ny = tx / ln
        left[j, 0] = pts[j, 0] + nx * hw[j]
        left[j, 1] = pts[j, 1] + ny * hw[j]
        right[j, 0] = pts[j, 0] - nx * hw[j]
        right[j, 1] = pts[j, 1] - ny * hw[j]


@_jit
def corners_into(x, y, yaw, length, width, out):
    """Corners (4, 2) of a box centred at (x, y), counter-clockwise from front-right."""
    c = math.cos(yaw)
    sn = math.sin(yaw)
    hl = 0.5 * length
    hwd = 0.5 * width
    lx = (hl, hl, -hl, -hl)
    ly = (-hwd, hwd, hwd, -hwd)
    for k in range(4):
        out[k, 0] = x + c * lx[k] - sn * ly[k]
        out[k, 1] = y + sn * lx[k] + c * ly[k]


@njit(cache=True, parallel=True, nogil=True)
def sample_into(
    env_ids,
    states,
    g,
    cl,
    cs,
    hw,
    edge_l,
    edge_r,
    n_seg,
    obs_c,
    n_obs,
    obs_s,
    obs_side,
    obs_free,
    length,
    goal_r,
    spawn,
    start_step,
    present,
    direction,
    scal,
):
    """Draw a map for each env in env_ids (seeded by states) straight into engine buffers."""
    n_obs_max = obs_c.shape[1]
    for i in nb.prange(len(env_ids)):
        e = env_ids[i]
        boxes = np.zeros((n_obs_max, 5))
        sides = np.zeros(n_obs_max, dtype=np.int8)
        sample_core(
            states[i],
            g,
            cl[e],
            cs[e],
            hw[e],
            boxes,
            obs_s[e],
            sides,
            obs_free[e],
            spawn[e],
            direction[e],
            start_step[e],
            present[e],
            scal[e],
        )
        ns = int(scal[e, M_NSEG])
        for j in range(ns + 1, cl.shape[1]):  # pad past the end
            cl[e, j, 0] = cl[e, ns, 0]
            cl[e, j, 1] = cl[e, ns, 1]
            cs[e, j] = cs[e, ns]
            hw[e, j] = hw[e, ns]
        n_seg[e] = ns
        edges_of(cl[e], hw[e], ns + 1, edge_l[e], edge_r[e])
        n_obs[e] = int(scal[e, M_NOBS])
        for o in range(n_obs[e]):
            b = boxes[o]
            corners_into(b[0], b[1], b[2], b[3], b[4], obs_c[e, o])
            obs_side[e, o] = sides[o]
        length[e] = scal[e, M_LENGTH]
        goal_r[e] = scal[e, M_LENGTH] - g[G_GOAL]
