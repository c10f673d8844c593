"""The episodes of one shard as plain arrays: what every export format is made from.

:func:`shard_scenes` reads the kept episodes of shard ``s`` of a
:class:`~pemn_datagen.data.loaders.Selection` from its four tables (only their rows, by an
``episode_id`` predicate pushed down to Parquet, unless the shard is kept whole) and returns
one :class:`Scene` per episode: the present cars' labels, their poses and velocities per
step, the road and the obstacles. Every file is checked against the manifest when the
selection was made, and again (unchanged on disk) here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as pads

from ..data.loaders import Selection
from ..data.loaders.shards import feature_points
from ..data.schema import DatasetError

#: per-step channels a scene carries, float32, map frame
STATE = ("x", "y", "yaw", "vx", "vy")
_EPISODE_COLUMNS = ("episode_id", "level", "split", "scene_id", "map_seed", "num_steps", "dt",
                    "yielder")  # fmt: skip
_AGENT_COLUMNS = ("episode_id", "agent_id", "role", "alpha", "beta", "policy", "checkpoint",
                  "outcome", "outcome_step", "present", "length", "width")  # fmt: skip


@dataclass(frozen=True)
class Car:
    """One present car of an episode (a row of the ``agents`` table)."""

    agent_id: int
    role: str  # "left" (drives +s) or "right"
    alpha: float | None  # personality: weight on the own reward (None: a policy without one),
    beta: float | None  # 1 - alpha; both the shortest decimals of the stored float32
    policy: str
    checkpoint: str | None
    outcome: str | None  # goal / collision / offroad / deadlock / timeout
    outcome_step: int | None  # [step]
    length: float  # [m]
    width: float  # [m]


@dataclass(frozen=True)
class Road:
    """The map of an episode (its ``maps`` rows), float32, map frame [m]."""

    left_edge: np.ndarray  # (P, 2): the edge at d > 0 (road_edge 0), from s = 0
    right_edge: np.ndarray  # (P, 2): the edge at d < 0 (road_edge 1), from s = 0
    centerline: np.ndarray  # (P, 2), from s = 0
    obstacles: np.ndarray  # (K, 4, 2): box corners, counter-clockwise

    def obstacle_boxes(self) -> np.ndarray:
        """(K, 5) float64: centre x, centre y, yaw, length, width [m, m, rad, m, m], recovered
        from the stored corners (front right, front left, rear left, rear right)."""
        c = self.obstacles.astype(np.float64)
        centre = c.mean(axis=1)
        along = c[:, 0] - c[:, 3]  # rear right -> front right
        across = c[:, 1] - c[:, 0]  # front right -> front left
        yaw = np.arctan2(along[:, 1], along[:, 0])
        length = np.hypot(along[:, 0], along[:, 1])
        width = np.hypot(across[:, 0], across[:, 1])
        return np.column_stack([centre, yaw, length, width])


@dataclass(frozen=True)
class Scene:
    """One episode: N present cars over T steps of ``dt``.

    ``state[c]`` for ``c`` in :data:`STATE` is (T, N) float32 (x, y [m], yaw [rad, CCW from
    +x], vx, vy [m/s]), exactly as the ``steps`` table holds it; ``valid`` (T, N) is the
    table's ``valid`` (false before a car enters and after it reached its goal).
    """

    episode_id: str
    level: int
    split: str
    map_seed: int
    dt: float  # [s], the shortest decimal of the stored float32
    t: np.ndarray  # (T,) float32 [s] since the episode start
    cars: tuple[Car, ...]  # by agent id
    state: dict[str, np.ndarray]
    valid: np.ndarray
    road: Road
    yielder: int | None  # agent id of the car that gave way (None: no yield found)
    scene_id: str | None = None  # the counterfactual scene (None: an ordinary episode)

    @property
    def num_steps(self) -> int:
        return len(self.t)

    def labels(self, car: Car) -> dict:
        """What the exports carry of a car beyond its track: personality, policy, outcome and
        whether it gave way (None when nobody did)."""
        return {
            "agent_id": car.agent_id,
            "role": car.role,
            "alpha": car.alpha,
            "beta": car.beta,
            "policy": car.policy,
            "checkpoint": car.checkpoint,
            "outcome": car.outcome,
            "outcome_step": car.outcome_step,
            "yielded": None if self.yielder is None else car.agent_id == self.yielder,
        }

    def car_index(self, agent_id: int) -> int:
        return next(i for i, c in enumerate(self.cars) if c.agent_id == agent_id)


def _read(sel: Selection, s: int, table: str, columns: Sequence[str],
          predicate: pc.Expression | None) -> pa.Table:  # fmt: skip
    path = sel.shards[s].paths[table]
    sel.check_unchanged(path)
    try:
        data = pads.dataset(path, format="parquet", partitioning=None)
        return data.to_table(columns=list(columns), filter=predicate, use_threads=False)
    except (OSError, pa.ArrowException) as exc:
        raise DatasetError(path, f"unreadable Parquet file ({exc})") from exc


def _index(values: pa.ChunkedArray, ids: list[str], path: object) -> np.ndarray:
    """(rows,) the index of each row's episode in ``ids``."""
    idx = pc.index_in(values, value_set=pa.array(ids, pa.string()))
    if idx.null_count:
        raise DatasetError(str(path), "rows of an episode that its episodes table lacks")
    return idx.to_numpy(zero_copy_only=False).astype(np.int64)


def _np(table: pa.Table, name: str) -> np.ndarray:
    return table[name].to_numpy(zero_copy_only=False)


def _decimal(v: float) -> float:
    """A stored float32 as the shortest decimal that reads back to it (dt 0.1, not
    0.10000000149...)."""
    return float(str(np.float32(v)))


def _opt_decimal(v: float | None) -> float | None:
    return None if v is None else _decimal(v)


def _roads(sel: Selection, s: int, ids: list[str], pred: pc.Expression | None) -> list[Road]:
    path = sel.shards[s].paths["maps"]
    df = _read(sel, s, "maps", ["episode_id", "kind", "feature_id", "xs", "ys"], pred)
    e = _index(df["episode_id"], ids, path)
    kind = _np(df, "kind")
    fid = _np(df, "feature_id").astype(np.int64)
    flat, n = feature_points(df, path)
    start = np.concatenate([[0], np.cumsum(n)])
    lines: list[dict[tuple[str, int], np.ndarray]] = [{} for _ in ids]
    boxes: list[list[tuple[int, np.ndarray]]] = [[] for _ in ids]
    for r in range(len(df)):
        pts = flat[start[r] : start[r + 1]]
        if kind[r] == "obstacle":
            if len(pts) != 4:
                raise DatasetError(path, f"episode {ids[e[r]]!r}: an obstacle without 4 corners")
            boxes[e[r]].append((int(fid[r]), pts))
        else:
            lines[e[r]][(str(kind[r]), int(fid[r]))] = pts
    out = []
    for i, eid in enumerate(ids):
        got = lines[i]
        need = [("road_edge", 0), ("road_edge", 1), ("centerline", 0)]
        missing = [f"{k} {f}" for k, f in need if (k, f) not in got]
        if missing:
            raise DatasetError(path, f"episode {eid!r}: no {', '.join(missing)} in the maps table")
        sizes = {len(got[k]) for k in need}
        if len(sizes) != 1 or sizes.pop() < 2:
            raise DatasetError(path, f"episode {eid!r}: road edges and centreline differ in "
                               "length (or have fewer than 2 points)")  # fmt: skip
        corners = [c for _, c in sorted(boxes[i], key=lambda b: b[0])]
        obstacles = np.stack(corners) if corners else np.zeros((0, 4, 2), np.float32)
        out.append(Road(got[need[0]], got[need[1]], got[need[2]], obstacles))
    return out


def shard_scenes(sel: Selection, s: int) -> list[Scene]:
    """The kept episodes of shard ``s`` of ``sel``, in the selection's order."""
    sl = sel.shard_episodes(s)
    ids = [str(i) for i in sel.episode_ids[sl]]
    if not ids:
        return []
    pred = None if sel.complete[s] else pc.field("episode_id").isin(ids)
    paths = sel.shards[s].paths

    eps = _read(sel, s, "episodes", _EPISODE_COLUMNS, pred)
    e_of = _index(eps["episode_id"], ids, paths["episodes"])
    ep_rows = [None] * len(ids)
    for r, row in enumerate(eps.to_pylist()):
        ep_rows[e_of[r]] = row

    ag = _read(sel, s, "agents", _AGENT_COLUMNS, pred)
    cars: list[list[Car]] = [[] for _ in ids]
    for r, row in zip(_index(ag["episode_id"], ids, paths["agents"]), ag.to_pylist(),
                      strict=True):  # fmt: skip
        if not row["present"]:
            continue
        cars[r].append(Car(
            agent_id=int(row["agent_id"]), role=row["role"], alpha=_opt_decimal(row["alpha"]),
            beta=_opt_decimal(row["beta"]), policy=row["policy"], checkpoint=row["checkpoint"],
            outcome=row["outcome"], outcome_step=row["outcome_step"],
            length=float(row["length"]), width=float(row["width"]),
        ))  # fmt: skip
    for c in cars:
        c.sort(key=lambda car: car.agent_id)

    st = _read(sel, s, "steps", ["episode_id", "step", "agent_id", "t", "valid", *STATE], pred)
    e = _index(st["episode_id"], ids, paths["steps"])
    t = _np(st, "step").astype(np.int64)
    a = _np(st, "agent_id").astype(np.int64)
    roads = _roads(sel, s, ids, pred)

    out = []
    order = np.argsort(e, kind="stable")
    bounds = np.searchsorted(e[order], np.arange(len(ids) + 1))
    cols = {c: _np(st, c) for c in (*STATE, "t", "valid")}
    for i, eid in enumerate(ids):
        ep = ep_rows[i]
        if ep is None:
            raise DatasetError(paths["episodes"], f"no row for episode {eid!r}")
        rows = order[bounds[i] : bounds[i + 1]]
        T = int(ep["num_steps"])
        slot = {c.agent_id: k for k, c in enumerate(cars[i])}
        N = len(slot)
        ti, ai = t[rows], a[rows]
        col = np.array([slot.get(int(x), -1) for x in ai], np.int64) if len(ai) else ai
        if len(rows) != T * N or (len(rows) and (col.min() < 0 or ti.min() < 0 or ti.max() >= T)):
            raise DatasetError(paths["steps"], f"episode {eid!r}: {len(rows)} step rows, expected "
                               f"{T} steps x {N} present cars")  # fmt: skip
        state = {}
        for c in STATE:
            g = np.zeros((T, N), np.float32)
            g[ti, col] = cols[c][rows]
            state[c] = g
        valid = np.zeros((T, N), bool)
        valid[ti, col] = cols["valid"][rows]
        times = np.zeros(T, np.float32)
        times[ti] = cols["t"][rows]
        yielder = ep["yielder"]
        out.append(Scene(
            episode_id=eid, level=int(ep["level"]), split=str(ep["split"]),
            map_seed=int(ep["map_seed"]), dt=_decimal(ep["dt"]), t=times, cars=tuple(cars[i]),
            state=state, valid=valid, road=roads[i],
            yielder=None if yielder is None or yielder not in slot else int(yielder),
            scene_id=ep["scene_id"],
        ))  # fmt: skip
    return out
