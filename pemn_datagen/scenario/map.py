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

from ..config import EngineSpec, LevelSpec
from . import sampler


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
        left, _ = self.edges()
        return (left - self.centerline) / self.half_width[:, None]

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Left (d > 0) and right (d < 0) road edge polylines, each (P, 2)."""
        n = len(self.s)
        left, right = np.empty((n, 2)), np.empty((n, 2))
        sampler.edges_of(self.centerline, self.half_width, n, left, right)
        return left, right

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


def sample_map(level: LevelSpec, engine: EngineSpec, seed: int) -> RoadMap:
    """Draw one map of ``level`` from ``seed`` (deterministic: same seed, same map; the
    engine's auto-reset draws the same map from the same seed, see ``sampler``)."""
    state = sampler.seed_state(seed, level.level)  # validates the seed
    g = sampler.level_params(level, engine)
    n_pts, n_obs, n_agents = sampler.buffer_sizes(level)
    pts = np.zeros((n_pts, 2))
    s = np.zeros(n_pts)
    hw = np.zeros(n_pts)
    boxes = np.zeros((n_obs, 5))
    obs_s = np.zeros((n_obs, 2))
    sides = np.zeros(n_obs, np.int8)
    free = np.zeros(n_obs)
    spawn = np.zeros((n_agents, 4))
    direction = np.zeros(n_agents, np.int8)
    start_step = np.zeros(n_agents, np.int32)
    present = np.zeros(n_agents, np.bool_)
    scal = np.zeros(sampler.N_SCALARS)
    sampler.sample_core(
        state,
        g,
        pts,
        s,
        hw,
        boxes,
        obs_s,
        sides,
        free,
        spawn,
        direction,
        start_step,
        present,
        scal,
    )
    n = int(scal[sampler.M_NSEG]) + 1
    k = int(scal[sampler.M_NOBS])
    length = float(scal[sampler.M_LENGTH])
    geometry = sampler.GEOMETRIES[int(scal[sampler.M_GEOM])]
    params = {
        "geometry": geometry,
        "length_m": length,
        "width_m": float(scal[sampler.M_WIDTH]),
        "width_variation_m": float(scal[sampler.M_VAR]),
        "bottleneck_depth_m": float(scal[sampler.M_DEPTH]),
        "turn_deg": math.degrees(scal[sampler.M_TURN]),
        "num_obstacles": k,
        "first_side": int(scal[sampler.M_SIDE0]),
        "solo": bool(scal[sampler.M_SOLO]),
    }
    return RoadMap(
        level=level.level,
        seed=int(seed),
        geometry=geometry,
        length=length,
        centerline=pts[:n],
        s=s[:n],
        half_width=hw[:n],
        obstacles=boxes[:k],
        obstacle_s=obs_s[:k],
        obstacle_side=sides[:k],
        free_width=free[:k],
        spawn=spawn,
        direction=direction,
        start_step=start_step,
        present=present,
        goal_r=length - engine.goal_margin_m,
        params=params,
    )
