"""numba kernels of the batched engine: one fused step over all envs (``prange``).

The kernels take the engine's state as the named tuples of :mod:`.state` (``Road``, ``Cars``,
``Outputs``, ``Logs``, ``Config``; shapes are given there) and take their arrays out once, in
:func:`_advance`; the functions called for every env or car take arrays. Poses are
integrated in float64 (four numbers a car, so that 200-step parity with highway-env holds
to 1e-4 m); observations and rewards are float32. Status codes and the observation layout
are in :mod:`.codes` (and re-exported here, as are the parameter indices of :mod:`.state`).

Log replay (``logs.replay[e, a]``, only read when ``any_replay``): a replayed car is not
integrated; on each step it is in play its pose is set from its log (``logs.pose[e, a, t]``
after t steps, its applied command from ``logs.command[e, a, t - 1]``) and its status follows
the log: it ends with ``logs.outcome[e, a]`` on step ``logs.outcome_step[e, a]``, and is never
judged by the engine (no collision, off-road, goal or deadlock test of its own). It is a body
and is sensed like any car, so the other cars collide with it and see it; its dense reward is
computed from its motion as for any car, its terminal reward from its recorded outcome.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from ..jit import njit
from ..scenario.sampler import corners_into as car_corners

# the codes, layout and parameter indices, re-exported here for the modules that read them
# as kernels.GOAL, kernels.P_CAR_L, ...
from .codes import (  # noqa: F401
    ABSENT,
    CAR_FEATURES,
    COLLISION,
    DEADLOCK,
    EGO_FEATURES,
    ENDED,
    GOAL,
    IN_PLAY,
    OFFROAD,
    OUTCOMES,
    PENDING,
    TIMEOUT,
    ZONE_FAR,
    ZONE_FEATURES,
)
from .codes import OUTCOME_NAMES as OUTCOME_NAMES
from .codes import obs_size as obs_size
from .state import N_PARAMS as N_PARAMS
from .state import (
    P_AMAX,
    P_CAR_L,
    P_CAR_RANGE,
    P_CAR_W,
    P_DEAD_DIST,
    P_DEAD_STEPS,
    P_DT,
    P_HORIZON,
    P_K1,
    P_K2,
    P_OBSERVE,
    P_R_COLL,
    P_R_DEAD,
    P_R_GOAL,
    P_R_OFF,
    P_R_TIMEOUT,
    P_RADIUS,
    P_RANGE,
    P_ROUTE_SP,
    P_SMAX,
    P_VMAX,
    P_VMIN,
    P_ZONES,
)

EDGE_SEG_MAX = 1.5  # no road-edge segment is longer than this times the centreline spacing

_jit = njit(cache=True, fastmath=False, nogil=True)


@_jit
def _wrap(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@_jit
def _seg_dist2(px, py, ax, ay, bx, by):
    ex = bx - ax
    ey = by - ay
    l2 = ex * ex + ey * ey
    t = ((px - ax) * ex + (py - ay) * ey) / l2
    if t < 0.0:
        t = 0.0
    elif t > 1.0:
        t = 1.0
    dx = px - (ax + t * ex)
    dy = py - (ay + t * ey)
    return dx * dx + dy * dy


@_jit
def locate(px, py, cl, n_seg, hint):
    """Index of the centreline segment nearest to (px, py): a window around ``hint``, then
    hill climbing while a neighbour is nearer."""
    best = -1
    bd = 1e300
    lo = max(hint - 3, 0)
    hi = min(hint + 3, n_seg - 1)
    for j in range(lo, hi + 1):
        d = _seg_dist2(px, py, cl[j, 0], cl[j, 1], cl[j + 1, 0], cl[j + 1, 1])
        if d < bd:
            bd = d
            best = j
    while best > 0:
        d = _seg_dist2(px, py, cl[best - 1, 0], cl[best - 1, 1], cl[best, 0], cl[best, 1])
        if d < bd:
            bd = d
            best -= 1
        else:
            break
    while best < n_seg - 1:
        d = _seg_dist2(px, py, cl[best + 1, 0], cl[best + 1, 1], cl[best + 2, 0], cl[best + 2, 1])
        if d < bd:
            bd = d
            best += 1
        else:
            break
    return best


@_jit
def frenet(px, py, cl, cs, j):
    """(s, d, t) of a point against segment j: s of the nearest point of the segment (t
    clipped to [0, 1]), d the signed offset from the segment's line, t unclipped."""
    ax = cl[j, 0]
    ay = cl[j, 1]
    ex = cl[j + 1, 0] - ax
    ey = cl[j + 1, 1] - ay
    ln = math.sqrt(ex * ex + ey * ey)
    rx = px - ax
    ry = py - ay
    t = (rx * ex + ry * ey) / (ln * ln)
    d = (ex * ry - ey * rx) / ln
    return cs[j] + min(max(t, 0.0), 1.0) * ln, d, t


@_jit
def _half_width_at(hw, j, t):
    if t < 0.0:
        t = 0.0
    elif t > 1.0:
        t = 1.0
    return hw[j] + t * (hw[j + 1] - hw[j])


@_jit
def boxes_overlap(a, b):
    """Separating-axis test of two convex quadrilaterals (4, 2): True if they overlap
    (touching counts as overlap)."""
    for poly in range(2):
        p = a if poly == 0 else b
        for k in range(4):
            k2 = (k + 1) % 4
            nx = -(p[k2, 1] - p[k, 1])
            ny = p[k2, 0] - p[k, 0]
            amin = 1e300
            amax = -1e300
            bmin = 1e300
            bmax = -1e300
            for m in range(4):
                pa = a[m, 0] * nx + a[m, 1] * ny
                pb = b[m, 0] * nx + b[m, 1] * ny
                amin = min(amin, pa)
                amax = max(amax, pa)
                bmin = min(bmin, pb)
                bmax = max(bmax, pb)
            if amax < bmin or bmax < amin:
                return False
    return True


@_jit
def fast_atan2(y, x):
    """atan2 to within 1e-5 rad: only used to pick candidate rays, never for a distance."""
    ax = abs(x)
    ay = abs(y)
    mx = max(ax, ay)
    if mx == 0.0:
        return 0.0
    q = min(ax, ay) / mx
    s = q * q
    r = ((((0.0208351 * s - 0.085133) * s + 0.180141) * s - 0.3302995) * s + 0.999866) * q
    if ay > ax:
        r = 1.5707963267948966 - r
    if x < 0.0:
        r = math.pi - r
    if y < 0.0:
        r = -r
    return r


@_jit
def _rel_angle(fx, fy, wx, wy):
    """Angle of (wx, wy) from the forward axis (fx, fy), in [0, 2pi)."""
    th = fast_atan2(fx * wy - fy * wx, fx * wx + fy * wy)
    if th < 0.0:
        th += 2.0 * math.pi
    return th


@_jit
def _cast_segment(wax, way, th0, wbx, wby, th1, wdir, out):
    """Update ``out`` (R,) ray distances with the segment from a to b, given relative to the
    ray origin (w = point - origin) with angles th from the forward axis; ``wdir`` (R, 2) are
    the rays' world-frame directions. Only the rays whose angle lies within the segment's
    angular span, widened by 1e-3 rad (the angles come from fast_atan2, good to 1e-5), are
    intersected, each exactly: a ray outside the span cannot meet the segment, and a far
    segment often spans no ray at all."""
    n_rays = wdir.shape[0]
    dth = th1 - th0
    if dth > math.pi:
        dth -= 2.0 * math.pi
    elif dth < -math.pi:
        dth += 2.0 * math.pi
    lo = th0 if dth >= 0.0 else th1
    step = 2.0 * math.pi / n_rays
    k0 = int(math.ceil((lo - 1e-3) / step))
    k1 = int(math.floor((lo + abs(dth) + 1e-3) / step))
    if k1 < k0:
        return
    if k1 - k0 >= n_rays:
        k0 = 0
        k1 = n_rays - 1
    ex = wbx - wax
    ey = wby - way
    for kk in range(k0, k1 + 1):
        # kk lies in [-1, 2 n_rays): a conditional wrap is cheaper than Python's modulo
        k = kk + n_rays if kk < 0 else (kk - n_rays if kk >= n_rays else kk)
        ux = wdir[k, 0]
        uy = wdir[k, 1]
        den = ux * ey - uy * ex
        if abs(den) < 1e-12:
            continue
        t = (wax * ey - way * ex) / den
        tau = (wax * uy - way * ux) / den
        if t >= 0.0 and tau >= 0.0 and tau <= 1.0 and t < out[k]:
            out[k] = t


@_jit
def _cast_box(ox, oy, fx, fy, corners, wdir, rng_m, out):
    cx = 0.25 * (corners[0, 0] + corners[1, 0] + corners[2, 0] + corners[3, 0])
    cy = 0.25 * (corners[0, 1] + corners[1, 1] + corners[2, 1] + corners[3, 1])
    rad = math.sqrt((corners[0, 0] - cx) ** 2 + (corners[0, 1] - cy) ** 2)
    if math.sqrt((cx - ox) ** 2 + (cy - oy) ** 2) - rad > rng_m:
        return
    wx0 = corners[3, 0] - ox
    wy0 = corners[3, 1] - oy
    th0 = _rel_angle(fx, fy, wx0, wy0)
    for k in range(4):
        wx1 = corners[k, 0] - ox
        wy1 = corners[k, 1] - oy
        th1 = _rel_angle(fx, fy, wx1, wy1)
        _cast_segment(wx0, wy0, th0, wx1, wy1, th1, wdir, out)
        wx0 = wx1
        wy0 = wy1
        th0 = th1


@_jit
def _collinear(ax, ay, bx, by, cx, cy):
    """Whether c continues the line a-b, in the same direction (to 1e-10 rad)."""
    ux = bx - ax
    uy = by - ay
    vx = cx - bx
    vy = cy - by
    cross = ux * vy - uy * vx
    return ux * vx + uy * vy > 0.0 and cross * cross <= 1e-20 * (ux * ux + uy * uy) * (
        vx * vx + vy * vy
    )


@njit(cache=True, nogil=True)
def edge_runs(envs, road):
    """For the envs ``envs``: ``road.edge_run[e, side, k]`` = the last point of the straight
    run of road-edge segments that starts at point k (side 0 left, 1 right): points k ..
    edge_run[e, side, k] lie on one line, so the lidar casts them as one segment."""
    out = road.edge_run
    for e in envs:
        n = road.n_segments[e]
        for side in range(2):
            pts = road.edge_left[e] if side == 0 else road.edge_right[e]
            k = 0
            while k < n:
                m = k + 1
                while m < n and _collinear(pts[k, 0], pts[k, 1], pts[m, 0], pts[m, 1],
                                           pts[m + 1, 0], pts[m + 1, 1]):  # fmt: skip
                    m += 1
                for i in range(k, m):
                    out[e, side, i] = m
                k = m
            out[e, side, n] = n


@_jit
def _cast_polyline(ox, oy, fx, fy, pts, run, n_seg, j_center, window, seg_max, wdir, rng_m,
                   out):  # fmt: skip
    """Cast against the polyline's segments within ``window`` of segment ``j_center``; a
    straight run of them (``run``, see :func:`edge_runs`) is cast as one segment, which
    gives the same hits. A single segment whose ends are both farther than rng_m + seg_max
    (no segment is longer) cannot be within range; a longer run is tested exactly."""
    lo = max(j_center - window, 0)
    hi = min(j_center + window, n_seg - 1)
    far2 = (rng_m + seg_max) ** 2
    r2 = rng_m * rng_m
    wx0 = pts[lo, 0] - ox
    wy0 = pts[lo, 1] - oy
    d0 = wx0 * wx0 + wy0 * wy0
    th0 = -1.0  # angle computed lazily
    nxt = lo  # the next point a segment starts from (past a run cast whole)
    for j in range(lo, hi + 1):
        if j < nxt:
            continue
        m = run[j]
        if m == j + 1:
            wx1 = pts[j + 1, 0] - ox
            wy1 = pts[j + 1, 1] - oy
            d1 = wx1 * wx1 + wy1 * wy1
            near = d0 <= far2 or d1 <= far2
        else:
            m = min(m, hi + 1)
            wx1 = pts[m, 0] - ox
            wy1 = pts[m, 1] - oy
            d1 = wx1 * wx1 + wy1 * wy1
            near = _seg_dist2(0.0, 0.0, wx0, wy0, wx1, wy1) <= r2
        th1 = -1.0
        if near:
            if th0 < 0.0:
                th0 = _rel_angle(fx, fy, wx0, wy0)
            th1 = _rel_angle(fx, fy, wx1, wy1)
            _cast_segment(wx0, wy0, th0, wx1, wy1, th1, wdir, out)
        wx0 = wx1
        wy0 = wy1
        d0 = d1
        th0 = th1
        nxt = m


@_jit
def is_body(status):
    """Whether a car in this status is on the road as a solid body."""
    return (
        status == IN_PLAY
        or status == COLLISION
        or status == OFFROAD
        or status == DEADLOCK
        or status == TIMEOUT
    )


@_jit
def observe_agent(e, a,
                  centerline, centerline_s, half_width, edge_left, edge_right, edge_run,
                  n_segments, obstacle_corners, n_obstacles, obstacle_s, obstacle_side, length,
                  pose, status, direction, segment, progress, last_action,
                  t_now, horizon, prm, ray_dirs, route_points, nearest, car_c, out):  # fmt: skip
    """Write the observation of agent a of env e into ``out`` (D,); ``car_c`` (A, 4, 2) holds
    the corners of env e's cars that are bodies. Called for every car, it takes the arrays
    it reads, not the state's named tuples (see :func:`_advance`)."""
    n_rays = ray_dirs.shape[0]
    rng_m = prm[P_RANGE]
    vmax = prm[P_VMAX]
    x = pose[e, a, 0]
    y = pose[e, a, 1]
    yaw = pose[e, a, 2]
    fx = math.cos(yaw)
    fy = math.sin(yaw)
    n_agents = pose.shape[1]
    # --- lidar: obstacles, other cars, road edges ---
    dist = np.empty(n_rays)
    wdir = np.empty((n_rays, 2))
    for k in range(n_rays):
        dist[k] = rng_m
        wdir[k, 0] = fx * ray_dirs[k, 0] - fy * ray_dirs[k, 1]
        wdir[k, 1] = fy * ray_dirs[k, 0] + fx * ray_dirs[k, 1]
    for o in range(n_obstacles[e]):
        _cast_box(x, y, fx, fy, obstacle_corners[e, o], wdir, rng_m, dist)
    for b in range(n_agents):
        if b != a and is_body(status[e, b]):
            _cast_box(x, y, fx, fy, car_c[b], wdir, rng_m, dist)
    spacing = length[e] / n_segments[e]
    # an edge point within range lies within ~1.1 range of the car along the centreline
    window = int((1.1 * rng_m + 2.0 * half_width[e, segment[e, a]]) / spacing) + 3
    seg_max = EDGE_SEG_MAX * spacing
    j = segment[e, a]
    _cast_polyline(x, y, fx, fy, edge_left[e], edge_run[e, 0], n_segments[e], j, window, seg_max,
                   wdir, rng_m, dist)  # fmt: skip
    _cast_polyline(x, y, fx, fy, edge_right[e], edge_run[e, 1], n_segments[e], j, window, seg_max,
                   wdir, rng_m, dist)  # fmt: skip
    for k in range(n_rays):
        out[k] = min(dist[k], rng_m) / rng_m
    i = n_rays
    # --- ego state ---
    j = segment[e, a]
    s_c, d_c, tt = frenet(x, y, centerline[e], centerline_s[e], j)
    half = _half_width_at(half_width[e], j, tt)
    sgn = float(direction[e, a])
    road_yaw = math.atan2(
        centerline[e, j + 1, 1] - centerline[e, j, 1], centerline[e, j + 1, 0] - centerline[e, j, 0]
    )
    if sgn < 0:
        road_yaw += math.pi
    herr = _wrap(yaw - road_yaw)
    d_own = d_c * sgn
    out[i + 0] = pose[e, a, 3] / vmax
    out[i + 1] = math.sin(herr)
    out[i + 2] = math.cos(herr)
    out[i + 3] = d_own / half
    out[i + 4] = (half - d_own) / (2.0 * half)
    out[i + 5] = (half + d_own) / (2.0 * half)
    out[i + 6] = progress[e, a] / length[e]
    out[i + 7] = last_action[e, a, 0]
    out[i + 8] = last_action[e, a, 1]
    out[i + 9] = 1.0 - t_now / horizon
    i += EGO_FEATURES
    # --- route points ahead, in the ego frame ---
    sp = prm[P_ROUTE_SP]
    scale = route_points * sp
    jj = j
    for k in range(route_points):
        target = s_c + sgn * sp * (k + 1)
        if target < 0.0:
            target = 0.0
        elif target > centerline_s[e, n_segments[e]]:
            target = centerline_s[e, n_segments[e]]
        while jj < n_segments[e] - 1 and centerline_s[e, jj + 1] < target:
            jj += 1
        while jj > 0 and centerline_s[e, jj] > target:
            jj -= 1
        w = (target - centerline_s[e, jj]) / (centerline_s[e, jj + 1] - centerline_s[e, jj])
        px = centerline[e, jj, 0] + w * (centerline[e, jj + 1, 0] - centerline[e, jj, 0]) - x
        py = centerline[e, jj, 1] + w * (centerline[e, jj + 1, 1] - centerline[e, jj, 1]) - y
        out[i + 2 * k] = (fx * px + fy * py) / scale
        out[i + 2 * k + 1] = (-fy * px + fx * py) / scale
    i += 2 * route_points
    # --- nearest other cars: relative position, heading and velocity in the ego frame ---
    used = np.zeros(n_agents, dtype=np.bool_)
    vx_a = pose[e, a, 3] * fx
    vy_a = pose[e, a, 3] * fy
    for m in range(nearest):
        best = -1
        bd = prm[P_CAR_RANGE] * prm[P_CAR_RANGE]
        for b in range(n_agents):
            if b == a or used[b] or not is_body(status[e, b]):
                continue
            dx = pose[e, b, 0] - x
            dy = pose[e, b, 1] - y
            d2 = dx * dx + dy * dy
            if d2 <= bd:
                bd = d2
                best = b
        base = i + CAR_FEATURES * m
        if best < 0:
            for k in range(CAR_FEATURES):
                out[base + k] = 0.0
            continue
        used[best] = True
        dx = pose[e, best, 0] - x
        dy = pose[e, best, 1] - y
        dpsi = pose[e, best, 2] - yaw
        vbx = pose[e, best, 3] * math.cos(pose[e, best, 2]) - vx_a
        vby = pose[e, best, 3] * math.sin(pose[e, best, 2]) - vy_a
        out[base + 0] = 1.0
        out[base + 1] = (fx * dx + fy * dy) / prm[P_CAR_RANGE]
        out[base + 2] = (-fy * dx + fx * dy) / prm[P_CAR_RANGE]
        out[base + 3] = math.cos(dpsi)
        out[base + 4] = math.sin(dpsi)
        out[base + 5] = (fx * vbx + fy * vby) / vmax
        out[base + 6] = (-fy * vbx + fx * vby) / vmax
    i += CAR_FEATURES * nearest
    # --- the next obstacle zones along the route, from the map ---
    n_zones = int(prm[P_ZONES])
    if n_zones > 0:
        zones = out[i : i + ZONE_FEATURES * n_zones]
        _zone_features(e, a, pose, status, progress, direction, obstacle_s, obstacle_side,
                       n_obstacles, length, prm, n_zones, zones)  # fmt: skip


@_jit
def _zone_features(e, a, pose, status, progress, direction, obstacle_s, obstacle_side,
                   n_obstacles, length, prm, n_zones, out):  # fmt: skip
    """Per zone (the next obstacles whose far end the car has not passed, nearest first):
    distance along the route to its near and far end, +1 if it blocks the car's own lane
    (-1 if the free side is the car's), and the nearest oncoming car's distance along the
    road to the zone's near end on its side (all distances in lidar ranges, clipped to
    [-ZONE_FAR, ZONE_FAR]; ZONE_FAR and 0 for a missing zone or car)."""
    rng_m = prm[P_RANGE]
    half_l = 0.5 * prm[P_CAR_L]
    r = progress[e, a]
    sgn = direction[e, a]
    L = length[e]
    # the nearest oncoming car within sensing range, by road distance ahead of this one
    onc = ZONE_FAR * rng_m
    have = False
    for b in range(pose.shape[1]):
        if b == a or direction[e, b] == sgn or not is_body(status[e, b]):
            continue
        dx = pose[e, b, 0] - pose[e, a, 0]
        dy = pose[e, b, 1] - pose[e, a, 1]
        if dx * dx + dy * dy > prm[P_CAR_RANGE] * prm[P_CAR_RANGE]:
            continue
        rb = progress[e, b]
        if (L - rb) - r > -half_l and (not have or rb > onc):
            onc = rb  # the oncoming car furthest along its route (nearest to us)
            have = True
    last = -1e300
    for z in range(n_zones):
        best = -1
        best_start = 1e300
        for o in range(n_obstacles[e]):
            if sgn > 0:
                z0, z1 = obstacle_s[e, o, 0], obstacle_s[e, o, 1]
            else:
                z0, z1 = L - obstacle_s[e, o, 1], L - obstacle_s[e, o, 0]
            if z1 + half_l < r or z0 <= last:
                continue
            if z0 < best_start:
                best_start = z0
                best = o
        k = ZONE_FEATURES * z
        if best < 0:
            out[k + 0] = ZONE_FAR
            out[k + 1] = ZONE_FAR
            out[k + 2] = 0.0
            out[k + 3] = ZONE_FAR
            continue
        last = best_start
        if sgn > 0:
            z0, z1 = obstacle_s[e, best, 0], obstacle_s[e, best, 1]
        else:
            z0, z1 = L - obstacle_s[e, best, 1], L - obstacle_s[e, best, 0]
        out[k + 0] = _clip_far((z0 - r) / rng_m)
        out[k + 1] = _clip_far((z1 - r) / rng_m)
        out[k + 2] = 1.0 if obstacle_side[e, best] * sgn < 0 else -1.0
        if have:
            out[k + 3] = _clip_far(((L - z1) - onc) / rng_m)
        else:
            out[k + 3] = ZONE_FAR


@_jit
def _clip_far(v):
    return min(max(v, -ZONE_FAR), ZONE_FAR)


@_jit
def _fill_car_corners(e, pose, status, car_l, car_w, car_c):
    """``car_c[b]`` = the footprint corners of every car b of env e that is a body."""
    for b in range(pose.shape[1]):
        if is_body(status[e, b]):
            car_corners(pose[e, b, 0], pose[e, b, 1], pose[e, b, 2], car_l, car_w, car_c[b])


@_jit
def _terminal_reward(code, prm):
    """The terminal reward of a car whose episode ended with status ``code``."""
    if code == GOAL:
        return prm[P_R_GOAL]
    if code == COLLISION:
        return prm[P_R_COLL]
    if code == OFFROAD:
        return prm[P_R_OFF]
    if code == DEADLOCK:
        return prm[P_R_DEAD]
    if code == TIMEOUT:
        return prm[P_R_TIMEOUT]
    return 0.0


@njit(cache=True, parallel=True, nogil=True)
def _advance(stepping, mask, actions, road, cars, logs, any_replay, cfg, out):
    """Step every env (``stepping``) or reset the envs in ``mask``, then observe them: the
    body of :func:`step_kernel` and :func:`reset_kernel`, one loop over the envs so that
    the observation is written in one place."""
    # the arrays are taken out of the named tuples here, before the prange loop, and never
    # inside it: numba 0.68 drops the writes made through a tuple's field in a prange body
    # (``cars.status[e, a] = x`` there is lost). Nor in a function called for every env or
    # car: numba passes a named tuple as all its arrays' fields, one by one, and an array
    # taken out of one is a new reference (an atomic count the threads share); together
    # some 5 % of a step.
    prm = cfg.params
    ray_dirs = cfg.ray_dirs
    route_points = cfg.route_points
    nearest = cfg.nearest
    centerline = road.centerline
    centerline_s = road.centerline_s
    half_width = road.half_width
    edge_left = road.edge_left
    edge_right = road.edge_right
    edge_run = road.edge_run
    n_segments = road.n_segments
    obstacle_corners = road.obstacle_corners
    n_obstacles = road.n_obstacles
    obstacle_s = road.obstacle_s
    obstacle_side = road.obstacle_side
    length = road.length
    goal_progress = road.goal_progress
    spawn = road.spawn
    start_step = road.start_step
    present = road.present
    direction = road.direction
    pose = cars.pose
    applied = cars.applied
    last_action = cars.last_action
    segment = cars.segment
    progress = cars.progress
    status = cars.status
    outcome_step = cars.outcome_step
    anchor = cars.anchor
    anchor_step = cars.anchor_step
    collided = cars.collided
    offroad = cars.offroad
    alpha = cars.alpha
    episode_step = cars.episode_step
    replay = logs.replay
    log_pose = logs.pose
    log_command = logs.command
    log_outcome = logs.outcome
    log_outcome_step = logs.outcome_step
    obs = out.obs
    reward = out.reward
    reward_self = out.reward_self
    reward_coop = out.reward_coop
    reward_dense = out.reward_dense
    reward_terminal = out.reward_terminal
    env_done = out.env_done
    n_env = pose.shape[0]
    n_agents = pose.shape[1]
    dt = prm[P_DT]
    vmax = prm[P_VMAX]
    vmin = prm[P_VMIN]
    half_l = 0.5 * prm[P_CAR_L]
    car_l = prm[P_CAR_L]
    car_w = prm[P_CAR_W]
    for e in nb.prange(n_env):
        if not stepping:
            if not mask[e]:
                continue
            episode_step[e] = 0
            for a in range(n_agents):
                for k in range(4):
                    pose[e, a, k] = spawn[e, a, k]
                applied[e, a, 0] = 0.0
                applied[e, a, 1] = 0.0
                last_action[e, a, 0] = 0.0
                last_action[e, a, 1] = 0.0
                collided[e, a] = False
                offroad[e, a] = False
                outcome_step[e, a] = -1
                if not present[e, a]:
                    status[e, a] = ABSENT
                elif start_step[e, a] > 0:
                    status[e, a] = PENDING
                else:
                    status[e, a] = IN_PLAY
                # global search once, then the local search keeps track
                best = 0
                bd = 1e300
                for j in range(n_segments[e]):
                    d = _seg_dist2(
                        pose[e, a, 0],
                        pose[e, a, 1],
                        centerline[e, j, 0],
                        centerline[e, j, 1],
                        centerline[e, j + 1, 0],
                        centerline[e, j + 1, 1],
                    )
                    if d < bd:
                        bd = d
                        best = j
                segment[e, a] = best
                s_c, d_c, tt = frenet(
                    pose[e, a, 0], pose[e, a, 1], centerline[e], centerline_s[e], best
                )
                progress[e, a] = s_c if direction[e, a] > 0 else length[e] - s_c
                anchor[e, a, 0] = pose[e, a, 0]
                anchor[e, a, 1] = pose[e, a, 1]
                anchor_step[e, a] = 0
        else:
            live = False
            for a in range(n_agents):
                if status[e, a] == IN_PLAY or status[e, a] == PENDING:
                    live = True
            if not live:
                env_done[e] = True
                continue  # an ended episode stays as it ended until the env is reset
            episode_step[e] += 1
            tn = episode_step[e]
            was = np.zeros(n_agents, dtype=np.bool_)
            r_old = np.empty(n_agents)
            rd = np.zeros(n_agents)
            rp = np.zeros(n_agents)
            for a in range(n_agents):
                collided[e, a] = False
                offroad[e, a] = False
                if status[e, a] != IN_PLAY:
                    continue
                was[a] = True
                r_old[a] = progress[e, a]
                if any_replay and replay[e, a]:
                    # --- replayed: the pose after tn steps and the command that led there ---
                    ti = min(tn, log_pose.shape[2] - 1)
                    for k in range(4):
                        pose[e, a, k] = log_pose[e, a, ti, k]
                    applied[e, a, 0] = log_command[e, a, ti - 1, 0]
                    applied[e, a, 1] = log_command[e, a, ti - 1, 1]
                    last_action[e, a, 0] = min(max(applied[e, a, 0] / prm[P_AMAX], -1.0), 1.0)
                    last_action[e, a, 1] = min(max(applied[e, a, 1] / prm[P_SMAX], -1.0), 1.0)
                else:
                    # --- highway-env's kinematic bicycle model, speed kept in [vmin, vmax] ---
                    u0 = min(max(actions[e, a, 0], -1.0), 1.0)
                    u1 = min(max(actions[e, a, 1], -1.0), 1.0)
                    last_action[e, a, 0] = u0
                    last_action[e, a, 1] = u1
                    v = pose[e, a, 3]
                    acc = float(u0) * prm[P_AMAX]
                    acc = min(max(acc, (vmin - v) / dt), (vmax - v) / dt)
                    delta = float(u1) * prm[P_SMAX]
                    beta = math.atan(0.5 * math.tan(delta))
                    pose[e, a, 0] += v * math.cos(pose[e, a, 2] + beta) * dt
                    pose[e, a, 1] += v * math.sin(pose[e, a, 2] + beta) * dt
                    pose[e, a, 2] += v * math.sin(beta) / half_l * dt
                    pose[e, a, 3] = v + acc * dt
                    applied[e, a, 0] = acc
                    applied[e, a, 1] = delta
                j = locate(
                    pose[e, a, 0], pose[e, a, 1], centerline[e], n_segments[e], segment[e, a]
                )
                segment[e, a] = j
                s_c, d_c, tt = frenet(
                    pose[e, a, 0], pose[e, a, 1], centerline[e], centerline_s[e], j
                )
                progress[e, a] = s_c if direction[e, a] > 0 else length[e] - s_c
            # --- collisions: car-obstacle and car-car (oriented boxes) ---
            car_c = np.empty((n_agents, 4, 2))
            _fill_car_corners(e, pose, status, car_l, car_w, car_c)
            diag = math.sqrt(car_l * car_l + car_w * car_w)
            for a in range(n_agents):
                if not was[a]:
                    continue
                # a replayed car is never judged, but the cars in play are tested against it
                rep_a = any_replay and replay[e, a]
                for o in range(0 if rep_a else n_obstacles[e]):
                    ob = obstacle_corners[e, o]
                    ocx = 0.25 * (ob[0, 0] + ob[1, 0] + ob[2, 0] + ob[3, 0])
                    ocy = 0.25 * (ob[0, 1] + ob[1, 1] + ob[2, 1] + ob[3, 1])
                    orad = math.sqrt((ob[0, 0] - ocx) ** 2 + (ob[0, 1] - ocy) ** 2)
                    if math.hypot(ocx - pose[e, a, 0], ocy - pose[e, a, 1]) > orad + 0.5 * diag:
                        continue
                    if boxes_overlap(car_c[a], ob):
                        collided[e, a] = True
                for b in range(n_agents):
                    if b == a or not is_body(status[e, b]):
                        continue
                    if b < a and was[b]:
                        continue  # pair already tested from b's side
                    if (
                        math.hypot(pose[e, b, 0] - pose[e, a, 0], pose[e, b, 1] - pose[e, a, 1])
                        > diag
                    ):
                        continue
                    if boxes_overlap(car_c[a], car_c[b]):
                        if not rep_a:
                            collided[e, a] = True
                        if was[b] and not (any_replay and replay[e, b]):
                            collided[e, b] = True
            # --- off road: any footprint corner beyond the road edge ---
            for a in range(n_agents):
                if not was[a] or collided[e, a] or (any_replay and replay[e, a]):
                    continue
                for k in range(4):
                    j = locate(
                        car_c[a, k, 0], car_c[a, k, 1], centerline[e], n_segments[e], segment[e, a]
                    )
                    s_k, d_k, t_k = frenet(
                        car_c[a, k, 0], car_c[a, k, 1], centerline[e], centerline_s[e], j
                    )
                    if abs(d_k) > _half_width_at(half_width[e], j, t_k):
                        offroad[e, a] = True
                        break
            # --- outcomes and dense rewards ---
            for a in range(n_agents):
                if not was[a]:
                    continue
                rd[a] = prm[P_K1] * (progress[e, a] - r_old[a]) + prm[P_K2] * pose[e, a, 3] / vmax
                if any_replay and replay[e, a]:
                    # the recorded outcome on its recorded step (the pose is the log's, its
                    # speed already zero for a crash); the flags as the recorder saw them
                    if tn == log_outcome_step[e, a]:
                        code = log_outcome[e, a]
                        status[e, a] = code
                        outcome_step[e, a] = tn
                        collided[e, a] = code == COLLISION
                        offroad[e, a] = code == OFFROAD
                        rp[a] = _terminal_reward(code, prm)
                    continue
                if collided[e, a]:
                    status[e, a] = COLLISION
                    rp[a] = prm[P_R_COLL]
                elif offroad[e, a]:
                    status[e, a] = OFFROAD
                    rp[a] = prm[P_R_OFF]
                elif progress[e, a] >= goal_progress[e]:
                    status[e, a] = GOAL
                    rp[a] = prm[P_R_GOAL]
                if status[e, a] != IN_PLAY:
                    outcome_step[e, a] = tn
                    if status[e, a] != GOAL:
                        pose[e, a, 3] = 0.0  # crashed cars stop where they are
            # --- deadlock: every car in play moved less than a set distance for a set time ---
            n_play = 0
            n_pending = 0
            all_still = True
            for a in range(n_agents):
                if status[e, a] == PENDING:
                    n_pending += 1
                if status[e, a] != IN_PLAY:
                    continue
                n_play += 1
                dx = pose[e, a, 0] - anchor[e, a, 0]
                dy = pose[e, a, 1] - anchor[e, a, 1]
                if dx * dx + dy * dy > prm[P_DEAD_DIST] * prm[P_DEAD_DIST]:
                    anchor[e, a, 0] = pose[e, a, 0]
                    anchor[e, a, 1] = pose[e, a, 1]
                    anchor_step[e, a] = tn
                if tn - anchor_step[e, a] < prm[P_DEAD_STEPS]:
                    all_still = False
            if prm[P_DEAD_STEPS] > 0 and n_play > 0 and n_pending == 0 and all_still:
                for a in range(n_agents):
                    if status[e, a] == IN_PLAY and not (any_replay and replay[e, a]):
                        status[e, a] = DEADLOCK
                        outcome_step[e, a] = tn
                        rp[a] += prm[P_R_DEAD]
            # --- timeout ---
            if tn >= prm[P_HORIZON]:
                for a in range(n_agents):
                    if status[e, a] == IN_PLAY or status[e, a] == PENDING:
                        if status[e, a] == IN_PLAY:
                            rp[a] += prm[P_R_TIMEOUT]
                        status[e, a] = TIMEOUT
                        outcome_step[e, a] = tn
            # --- personality mixing: r = alpha r_d + beta sum_j r_d,j (within radius) + r_p ---
            rad2 = prm[P_RADIUS] * prm[P_RADIUS]
            for a in range(n_agents):
                if not was[a]:
                    reward[e, a] = 0.0
                    reward_self[e, a] = 0.0
                    reward_coop[e, a] = 0.0
                    reward_dense[e, a] = 0.0
                    reward_terminal[e, a] = 0.0
                    continue
                near = False
                rc = 0.0
                for b in range(n_agents):
                    if b == a or not was[b]:
                        continue
                    dx = pose[e, b, 0] - pose[e, a, 0]
                    dy = pose[e, b, 1] - pose[e, a, 1]
                    if dx * dx + dy * dy <= rad2:
                        near = True
                        rc += rd[b]
                al = alpha[e, a]
                if near:
                    r_self = al * rd[a] + rp[a]
                    r_coop = (1.0 - al) * rc
                else:
                    r_self = rd[a] + rp[a]
                    r_coop = 0.0
                reward_self[e, a] = r_self
                reward_coop[e, a] = r_coop
                reward[e, a] = r_self + r_coop
                reward_dense[e, a] = rd[a]
                reward_terminal[e, a] = rp[a]
            # --- cars whose start delay is over enter the road ---
            for a in range(n_agents):
                if status[e, a] == PENDING and tn >= start_step[e, a]:
                    status[e, a] = IN_PLAY
                    anchor[e, a, 0] = pose[e, a, 0]
                    anchor[e, a, 1] = pose[e, a, 1]
                    anchor_step[e, a] = tn
            done = True
            for a in range(n_agents):
                if status[e, a] == IN_PLAY or status[e, a] == PENDING:
                    done = False
            env_done[e] = done
        # --- observations: the cars in play, and those whose episode ended at this very
        # step (their last observation, for bootstrapping); zeros for the rest ---
        if prm[P_OBSERVE] < 0.5:
            continue  # nobody reads them (Params.observe)
        car_c = np.empty((n_agents, 4, 2))
        _fill_car_corners(e, pose, status, car_l, car_w, car_c)
        horizon = prm[P_HORIZON]
        for a in range(n_agents):
            if status[e, a] == IN_PLAY or (
                status[e, a] != PENDING and outcome_step[e, a] == episode_step[e]
            ):
                observe_agent(
                    e,
                    a,
                    centerline,
                    centerline_s,
                    half_width,
                    edge_left,
                    edge_right,
                    edge_run,
                    n_segments,
                    obstacle_corners,
                    n_obstacles,
                    obstacle_s,
                    obstacle_side,
                    length,
                    pose,
                    status,
                    direction,
                    segment,
                    progress,
                    last_action,
                    float(episode_step[e]),
                    horizon,
                    prm,
                    ray_dirs,
                    route_points,
                    nearest,
                    car_c,
                    obs[e, a],
                )
            else:
                for k in range(obs.shape[2]):
                    obs[e, a, k] = 0.0


@njit(cache=True, nogil=True)
def reset_kernel(mask, road, cars, logs, cfg, out):
    """Put the envs with ``mask`` at the start of the episode their map arrays describe,
    and observe them. (``logs`` is not read; cars.last_action stands in for the actions.)"""
    _advance(False, mask, cars.last_action, road, cars, logs, False, cfg, out)


@njit(cache=True, nogil=True)
def step_kernel(actions, road, cars, logs, any_replay, cfg, out):
    """Advance every env by one step of ``cfg.params[P_DT]`` seconds (see module docstring):
    move the cars in play (or replay them), judge collisions, departures from the road,
    arrivals, deadlock and timeout, write the rewards into ``out``, let the pending cars
    whose start step came enter, and observe. ``actions`` (E, A, 2) float32.

    ``any_replay`` (bool) tells whether any car is replayed; if not, ``logs`` is never read.
    """
    _advance(True, out.env_done, actions, road, cars, logs, any_replay, cfg, out)
