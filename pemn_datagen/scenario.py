"""Narrow-road maps per difficulty level, sampled from a seed.

Conventions (used by the engine, the rule driver and the datasets alike):

- The road is a polyline ``centerline`` (P, 2) with arc length ``s`` (P,) and a half width
  ``half_width`` (P,) per point; both road edges are the centreline offset by the half width
  along the left normal. The polylines *are* the road: edges, off-road tests and lidar all
  use the straight segments between the points.
- ``d`` is the signed lateral offset, positive to the left of the +s direction.
- The "left" car enters at s = 0 and drives +s; the "right" car enters at s = L and drives
  -s. Traffic keeps right: the left car's lane is d < 0, the right car's lane d > 0.
- Obstacle sides are seen from +s: side -1 blocks the left car's lane (d < 0), +1 the right
  car's. Sides alternate; each obstacle covers the centre line, leaving ``free_width`` beside
  it: one car fits, two never do. The gaps between obstacles are the avoidance areas.
- A car's route coordinate is r = s (left car) or L - s (right car); its goal is
  r >= L - goal_margin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .spec import EngineSpec, LevelSpec


@dataclass(frozen=True)
class RoadMap:
    """One sampled map. Arrays are float64; shapes in the comments."""

    level: int
    seed: int
    geometry: str
    length: float  # [m] along the centreline
    centerline: np.ndarray  # (P, 2) [m]
    s: np.ndarray  # (P,) [m]
    half_width: np.ndarray  # (P,) [m]
    obstacles: np.ndarray  # (O, 5): cx, cy, yaw, length, width [m, m, rad, m, m]
    obstacle_s: np.ndarray  # (O, 2): s interval covered [m]
    obstacle_side: np.ndarray  # (O,) int8: -1 blocks d < 0 (left car's lane), +1 blocks d > 0
    free_width: np.ndarray  # (O,) width left beside each obstacle [m]
    spawn: np.ndarray  # (A, 4): x, y, yaw, speed [m, m, rad, m/s]
    direction: np.ndarray  # (A,) int8: +1 left car (drives +s), -1 right car
    start_step: np.ndarray  # (A,) int32: the car stands still until this step
    present: np.ndarray  # (A,) bool: False for a car left out of a solo episode
    goal_r: float  # route coordinate of the goal [m]
    params: dict = field(default_factory=dict)

    @property
    def num_agents(self) -> int:
        return len(self.direction)

    @property
    def roles(self) -> list[str]:
        return ["left" if d > 0 else "right" for d in self.direction]

    def normals(self) -> np.ndarray:
        """Left unit normal at each centreline point, (P, 2)."""
        return _normals(self.centerline)

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Left (d > 0) and right (d < 0) road edge polylines, each (P, 2)."""
        n = self.normals()
        hw = self.half_width[:, None]
        return self.centerline + n * hw, self.centerline - n * hw

    def obstacle_corners(self) -> np.ndarray:
        """(O, 4, 2) corners of each obstacle box, counter-clockwise."""
        return box_corners(self.obstacles)

    def features(self) -> list[dict]:
        """Road edges, centreline and obstacles as plain records for the maps table."""
        left, right = self.edges()
        out = [
            {"kind": "road_edge", "feature_id": 0, "xs": left[:, 0], "ys": left[:, 1]},
            {"kind": "road_edge", "feature_id": 1, "xs": right[:, 0], "ys": right[:, 1]},
            {
                "kind": "centerline",
                "feature_id": 0,
                "xs": self.centerline[:, 0],
                "ys": self.centerline[:, 1],
            },
        ]
        for i, c in enumerate(self.obstacle_corners()):
            out.append({"kind": "obstacle", "feature_id": i, "xs": c[:, 0], "ys": c[:, 1]})
        return out

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact projection of points (..., 2) onto the centreline polyline.

        Returns s, d and the segment index, each shaped like xy[..., 0].
        """
        return project_polyline(self.centerline, self.s, xy)


def _normals(pts: np.ndarray) -> np.ndarray:
    tan = np.empty_like(pts)
    tan[1:-1] = pts[2:] - pts[:-2]
    tan[0] = pts[1] - pts[0]
    tan[-1] = pts[-1] - pts[-2]
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    return np.stack([-tan[:, 1], tan[:, 0]], axis=1)


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners (N, 4, 2) of boxes (N, 5) = cx, cy, yaw, length, width; counter-clockwise."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    hl, hw = boxes[:, 3] / 2, boxes[:, 4] / 2
    local = np.array([[1, -1], [1, 1], [-1, 1], [-1, -1]], dtype=np.float64)
    lx = local[None, :, 0] * hl[:, None]
    ly = local[None, :, 1] * hw[:, None]
    x = boxes[:, 0, None] + c[:, None] * lx - s[:, None] * ly
    y = boxes[:, 1, None] + s[:, None] * lx + c[:, None] * ly
    return np.stack([x, y], axis=-1)


def project_polyline(
    pts: np.ndarray, s: np.ndarray, xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest point on a polyline for each query point, by brute force over all segments."""
    xy = np.asarray(xy, dtype=np.float64)
    q = xy.reshape(-1, 1, 2)
    a, b = pts[None, :-1], pts[None, 1:]
    ab = b - a
    seg_len2 = np.sum(ab * ab, axis=-1)
    t = np.clip(np.sum((q - a) * ab, axis=-1) / seg_len2, 0.0, 1.0)
    foot = a + t[..., None] * ab
    dist2 = np.sum((q - foot) ** 2, axis=-1)
    j = np.argmin(dist2, axis=1)
    rows = np.arange(len(j))
    tj = t[rows, j]
    abj = ab[0, j]
    rel = q[:, 0] - a[0, j]
    seg_len = np.sqrt(seg_len2[0, j])
    s_out = s[j] + tj * seg_len
    d_out = (abj[:, 0] * rel[:, 1] - abj[:, 1] * rel[:, 0]) / seg_len
    shape = xy.shape[:-1]
    return s_out.reshape(shape), d_out.reshape(shape), j.reshape(shape)


def _uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(r[0]) if r[0] == r[1] else float(rng.uniform(r[0], r[1]))


def sample_map(level: LevelSpec, engine: EngineSpec, seed: int) -> RoadMap:
    """Draw one map of ``level`` from ``seed`` (deterministic: same seed, same map)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed: must be an integer, got {type(seed).__name__} {seed!r}")
    rng = np.random.default_rng([int(seed) & (2**63 - 1), level.level])
    rs, os_, sp = level.road, level.obstacles, level.spawn

    geometry = rs.geometry[int(rng.integers(len(rs.geometry)))]
    length = _uniform(rng, rs.length_m)
    n_seg = max(2, math.ceil(length / rs.point_spacing_m))
    s = np.linspace(0.0, length, n_seg + 1)

    turn = math.radians(_uniform(rng, rs.turn_deg)) * (1 if rng.random() < 0.5 else -1)
    if geometry == "straight":
        theta = np.zeros_like(s)
    elif geometry == "arc":
        theta = turn * (s / length - 0.5)
    else:  # s_bend: heading swings +turn then -turn
        theta = turn * np.sin(2 * np.pi * s / length)
    # integrate the heading finely, then keep the polyline points
    fine = 8
    sf = np.linspace(0.0, length, n_seg * fine + 1)
    th_f = np.interp(sf, s, theta)
    ds = np.diff(sf)
    mid = 0.5 * (th_f[1:] + th_f[:-1])
    xf = np.concatenate([[0.0], np.cumsum(np.cos(mid) * ds)])
    yf = np.concatenate([[0.0], np.cumsum(np.sin(mid) * ds)])
    pts = np.stack([xf[::fine], yf[::fine]], axis=1)
    # arc length of the polyline itself (the road is the polyline)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    length = float(s[-1])

    width0 = _uniform(rng, rs.width_m)
    var = _uniform(rng, rs.width_variation_m)
    wavelength = rng.uniform(60.0, 120.0)
    phase = rng.uniform(0, 2 * np.pi)
    width = width0 + var * np.sin(2 * np.pi * s / wavelength + phase)
    depth = _uniform(rng, rs.bottleneck_depth_m)
    if depth > 0:
        centre = rng.uniform(length / 3, 2 * length / 3)
        half = rng.uniform(15.0, 25.0)
        u = np.clip((s - centre) / half, -1.0, 1.0)
        width = width - depth * np.cos(u * np.pi / 2) ** 2
    half_width = width / 2

    # obstacles: alternating sides, gaps between them are the avoidance areas
    n_obs = int(rng.integers(os_.count[0], os_.count[1] + 1))
    lengths = rng.uniform(os_.length_m[0], os_.length_m[1], n_obs)
    gaps = rng.uniform(os_.gap_m[0], os_.gap_m[1], max(n_obs - 1, 0))
    frees = rng.uniform(os_.free_width_m[0], os_.free_width_m[1], n_obs)
    room = length - 2 * os_.end_margin_m
    total = lengths.sum() + gaps.sum()
    if n_obs > 1 and total > room:  # squeeze the gaps towards their lower bound to fit
        slack = gaps - os_.gap_m[0]
        gaps = gaps - slack * min(1.0, (total - room) / max(slack.sum(), 1e-9))
        total = lengths.sum() + gaps.sum()
    start = os_.end_margin_m + rng.uniform(0.0, max(room - total, 0.0))
    if os_.first_side == "random":
        side0 = -1 if rng.random() < 0.5 else 1
    else:
        side0 = -1 if os_.first_side == "right" else 1
    sides = np.where(np.arange(n_obs) % 2 == 0, side0, -side0).astype(np.int8)
    s0 = start + np.concatenate([[0.0], np.cumsum(lengths[:-1] + gaps)]) if n_obs else np.zeros(0)
    obstacle_s = np.stack([s0, s0 + lengths], axis=1)
    s_c = s0 + lengths / 2
    p, yaw = _pose_at(pts, s, s_c)
    hw = np.interp(s_c, s, half_width)
    w = 2 * hw - frees
    d_c = sides * (hw - w / 2)
    c = p + np.stack([-np.sin(yaw), np.cos(yaw)], axis=1) * d_c[:, None]
    obstacles = np.column_stack([c, yaw, lengths, w])

    # spawns: left cars drive +s in d < 0, right cars drive -s in d > 0; k = 0 leads
    n_end = sp.agents_per_end
    direction = np.repeat(np.array([1, -1], dtype=np.int8), n_end)
    offsets = np.repeat(rng.uniform(sp.offset_m[0], sp.offset_m[1], 2), n_end)
    r = offsets + np.tile((n_end - 1 - np.arange(n_end)) * sp.spacing_m, 2)
    s_a = np.where(direction > 0, r, length - r)
    p, yaw = _pose_at(pts, s, s_a)
    hw = np.interp(s_a, s, half_width)
    jitter = rng.uniform(-sp.lateral_jitter_m, sp.lateral_jitter_m, 2 * n_end)
    d = -direction * hw / 2 + jitter
    xy = p + np.stack([-np.sin(yaw), np.cos(yaw)], axis=1) * d[:, None]
    heading = np.where(direction > 0, yaw, (yaw + 2 * np.pi) % (2 * np.pi) - np.pi)
    speed = rng.uniform(sp.speed_mps[0], sp.speed_mps[1], 2 * n_end)
    spawn = np.column_stack([xy, heading, speed])
    delay = rng.uniform(sp.delay_s[0], sp.delay_s[1], 2 * n_end)
    start_step = np.round(delay / engine.dt_s).astype(np.int32)
    present = np.ones(2 * n_end, dtype=bool)
    solo = bool(rng.random() < sp.solo_prob)
    if solo:
        keep = int(rng.integers(2))
        present[:] = False
        present[keep * n_end : (keep + 1) * n_end] = True
    params = {
        "geometry": geometry,
        "length_m": length,
        "width_m": width0,
        "width_variation_m": var,
        "bottleneck_depth_m": depth,
        "turn_deg": math.degrees(turn),
        "num_obstacles": n_obs,
        "first_side": int(side0),
        "solo": solo,
    }
    return RoadMap(
        level=level.level,
        seed=int(seed),
        geometry=geometry,
        length=length,
        centerline=pts,
        s=s,
        half_width=half_width,
        obstacles=obstacles,
        obstacle_s=obstacle_s,
        obstacle_side=sides,
        free_width=frees,
        spawn=spawn,
        direction=direction,
        start_step=start_step,
        present=present,
        goal_r=length - engine.goal_margin_m,
        params=params,
    )


def _pose_at(pts: np.ndarray, s: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 2) on the polyline at arc lengths q (N,), and the segment headings there."""
    j = np.clip(np.searchsorted(s, q) - 1, 0, len(s) - 2)
    t = (q - s[j]) / (s[j + 1] - s[j])
    seg = pts[j + 1] - pts[j]
    return pts[j] + t[:, None] * seg, np.arctan2(seg[:, 1], seg[:, 0])


def max_points(level: LevelSpec) -> int:
    """Most centreline points a map of this level can have (for padded engine buffers)."""
    # the polyline is a little shorter than the sampled length on curves, never longer
    return math.ceil(level.road.length_m[1] / level.road.point_spacing_m) + 1
