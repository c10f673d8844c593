"""Exact, unoptimised reference implementations in numpy (float64).

Used as ground truth by the tests (lidar against every segment, no pruning) and by the
highway-env environment to compute the same observation as the engine. Slow on purpose:
every ray meets every segment.
"""

from __future__ import annotations

import math

import numpy as np

from ..config import EngineSpec
from ..scenario import RoadMap, box_corners
from . import codes


def box_segments(corners: np.ndarray) -> np.ndarray:
    """(N, 4, 2) corners -> (4N, 4) segments x0, y0, x1, y1."""
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    nxt = np.roll(c, -1, axis=1)
    return np.concatenate([c, nxt], axis=-1).reshape(-1, 4)


def polyline_segments(pts: np.ndarray) -> np.ndarray:
    return np.concatenate([pts[:-1], pts[1:]], axis=1)


def lidar(origin: np.ndarray, yaw: float, segments: np.ndarray, n_rays: int, rng: float):
    """Distance along each of n_rays rays (ray k at yaw + 2 pi k / n_rays) to the nearest
    segment, capped at rng. Brute force over all rays x all segments."""
    ang = yaw + 2 * np.pi * np.arange(n_rays) / n_rays
    u = np.stack([np.cos(ang), np.sin(ang)], axis=1)[:, None, :]  # (R, 1, 2)
    a = segments[None, :, :2] - origin  # (1, M, 2)
    e = segments[None, :, 2:] - segments[None, :, :2]
    den = u[..., 0] * e[..., 1] - u[..., 1] * e[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (a[..., 0] * e[..., 1] - a[..., 1] * e[..., 0]) / den
        tau = (a[..., 0] * u[..., 1] - a[..., 1] * u[..., 0]) / den
    ok = (np.abs(den) >= 1e-12) & (t >= 0) & (tau >= 0) & (tau <= 1)
    t = np.where(ok, t, np.inf)
    return np.minimum(t.min(axis=1), rng) if segments.size else np.full(n_rays, rng)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two convex quadrilaterals (4, 2); touching counts."""
    for poly in (a, b):
        for k in range(4):
            p, q = poly[k], poly[(k + 1) % 4]
            n = np.array([-(q[1] - p[1]), q[0] - p[0]])
            pa, pb = a @ n, b @ n
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def is_body(status: int) -> bool:
    return status in (codes.IN_PLAY, codes.COLLISION, codes.OFFROAD, codes.DEADLOCK, codes.TIMEOUT)


def observe(
    road: RoadMap,
    kin: np.ndarray,
    status: np.ndarray,
    last_u: np.ndarray,
    t: int,
    horizon: int,
    engine: EngineSpec,
    outcome_step: np.ndarray | None = None,
) -> np.ndarray:
    """The engine's observation (A, D) for every agent, computed from scratch: for the cars
    in play, and (given ``outcome_step``) those whose episode ended at step t; zeros else."""
    n_agents = len(kin)
    d_obs = codes.obs_size(engine.lidar_rays, engine.route_points, engine.nearest_cars,
                       engine.route_zones)  # fmt: skip
    out = np.zeros((n_agents, d_obs), dtype=np.float64)
    car_c = box_corners(
        np.column_stack(
            [
                kin[:, 0],
                kin[:, 1],
                kin[:, 2],
                np.full(n_agents, engine.car_length_m),
                np.full(n_agents, engine.car_width_m),
            ]
        )
    )
    left, right = road.edges()
    static = [polyline_segments(left), polyline_segments(right)]
    if len(road.obstacles):
        static.append(box_segments(road.obstacle_corners()))
    static = np.concatenate(static)
    rng, vmax = engine.lidar_range_m, engine.v_max_mps
    n_rays = engine.lidar_rays
    for a in range(n_agents):
        just_ended = (
            outcome_step is not None and status[a] != codes.PENDING and outcome_step[a] == t
        )
        if status[a] != codes.IN_PLAY and not just_ended:
            continue
        x, y, yaw, v = kin[a]
        others = [car_c[b] for b in range(n_agents) if b != a and is_body(status[b])]
        segs = np.concatenate([static, box_segments(np.array(others))]) if others else static
        out[a, :n_rays] = lidar(np.array([x, y]), yaw, segs, n_rays, rng) / rng
        i = n_rays
        s_c, d_c, j = road.project(np.array([x, y]))
        j = int(j)
        seg = road.centerline[j + 1] - road.centerline[j]
        tt = np.clip((np.array([x, y]) - road.centerline[j]) @ seg / (seg @ seg), 0.0, 1.0)
        half = road.half_width[j] + tt * (road.half_width[j + 1] - road.half_width[j])
        sgn = float(road.direction[a])
        road_yaw = math.atan2(seg[1], seg[0]) + (math.pi if sgn < 0 else 0.0)
        herr = (yaw - road_yaw + math.pi) % (2 * math.pi) - math.pi
        d_own = float(d_c) * sgn
        r = float(s_c) if sgn > 0 else road.length - float(s_c)
        out[a, i : i + codes.EGO_FEATURES] = [
            v / vmax,
            math.sin(herr),
            math.cos(herr),
            d_own / half,
            (half - d_own) / (2 * half),
            (half + d_own) / (2 * half),
            r / road.length,
            last_u[a, 0],
            last_u[a, 1],
            1.0 - t / horizon,
        ]
        i += codes.EGO_FEATURES
        fx, fy = math.cos(yaw), math.sin(yaw)
        scale = engine.route_points * engine.route_spacing_m
        for k in range(engine.route_points):
            target = np.clip(float(s_c) + sgn * engine.route_spacing_m * (k + 1), 0, road.s[-1])
            px = np.interp(target, road.s, road.centerline[:, 0]) - x
            py = np.interp(target, road.s, road.centerline[:, 1]) - y
            out[a, i + 2 * k] = (fx * px + fy * py) / scale
            out[a, i + 2 * k + 1] = (-fy * px + fx * py) / scale
        i += 2 * engine.route_points
        cand = []
        for b in range(n_agents):
            if b == a or not is_body(status[b]):
                continue
            d2 = (kin[b, 0] - x) ** 2 + (kin[b, 1] - y) ** 2
            if d2 <= engine.car_sensing_range_m**2:
                cand.append((d2, b))
        cand.sort()
        for m, (_, b) in enumerate(cand[: engine.nearest_cars]):
            dx, dy = kin[b, 0] - x, kin[b, 1] - y
            vbx = kin[b, 3] * math.cos(kin[b, 2]) - v * fx
            vby = kin[b, 3] * math.sin(kin[b, 2]) - v * fy
            dpsi = kin[b, 2] - yaw
            base = i + codes.CAR_FEATURES * m
            out[a, base : base + codes.CAR_FEATURES] = [
                1.0,
                (fx * dx + fy * dy) / engine.car_sensing_range_m,
                (-fy * dx + fx * dy) / engine.car_sensing_range_m,
                math.cos(dpsi),
                math.sin(dpsi),
                (fx * vbx + fy * vby) / vmax,
                (-fy * vbx + fx * vby) / vmax,
            ]
        i += codes.CAR_FEATURES * engine.nearest_cars
        if engine.route_zones:
            out[a, i:] = zone_features(road, kin, status, a, engine)
    return out.astype(np.float32)


def zone_features(
    road: RoadMap, kin: np.ndarray, status: np.ndarray, a: int, engine: EngineSpec
) -> np.ndarray:
    """The next ``engine.route_zones`` obstacle zones of agent a (see kernels._zone_features),
    computed from the map by brute force."""
    far, rng, half_l = codes.ZONE_FAR, engine.lidar_range_m, 0.5 * engine.car_length_m
    L = road.length

    def route(b: int) -> float:
        s_c = float(road.project(kin[b, :2])[0])
        return s_c if road.direction[b] > 0 else L - s_c

    r, sgn = route(a), int(road.direction[a])
    onc = [
        route(b)
        for b in range(len(kin))
        if b != a and road.direction[b] != sgn and is_body(status[b])
        and math.dist(kin[b, :2], kin[a, :2]) <= engine.car_sensing_range_m
    ]  # fmt: skip
    onc = [rb for rb in onc if (L - rb) - r > -half_l]
    zones = []
    for o, (s0, s1) in enumerate(road.obstacle_s):
        z0, z1 = (s0, s1) if sgn > 0 else (L - s1, L - s0)
        if z1 + half_l >= r:
            zones.append((z0, z1, o))
    zones.sort()
    out = []
    for z in range(engine.route_zones):
        if z >= len(zones):
            out += [far, far, 0.0, far]
            continue
        z0, z1, o = zones[z]
        blocks = 1.0 if road.obstacle_side[o] * sgn < 0 else -1.0
        near = ((L - z1) - max(onc)) / rng if onc else far
        out += [(z0 - r) / rng, (z1 - r) / rng, blocks, near]
    out = np.array(out)
    for k in (0, 1, 3):
        out[k::4] = np.clip(out[k::4], -far, far)
    return out
