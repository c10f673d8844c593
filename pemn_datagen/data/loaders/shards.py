"""A shard's kept episodes decoded into dense arrays, and a per-process LRU cache."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ..schema import OUTCOMES, DatasetError
from .selection import ROLES, STEP_FEATURES, Expr, Selection, _isin, _np, _read


def _codes(values: pa.ChunkedArray, categories: Sequence[str], fill: int | None = None,
           path: object = None) -> np.ndarray:  # fmt: skip
    """(rows,) int64 index of each value in ``categories``; a value not there (or null) is
    ``fill`` (None: every value must be there, else :class:`DatasetError` for ``path``)."""
    idx = pc.index_in(values, value_set=pa.array(list(categories), pa.string()))
    if fill is None:
        if idx.null_count:
            raise DatasetError(str(path), "rows of an episode that its episodes table lacks")
        return idx.to_numpy(zero_copy_only=False).astype(np.int64)
    return pc.fill_null(idx, fill).to_numpy(zero_copy_only=False).astype(np.int64)


@dataclass
class _Agents:
    present: np.ndarray  # (E, A) bool
    alpha: np.ndarray  # (E, A) float32, NaN: none
    role: np.ndarray  # (E, A) int64 index into ROLES, -1 none
    outcome: np.ndarray  # (E, A) int64 index into OUTCOMES, -1 none
    outcome_step: np.ndarray  # (E, A) int64, -1 none


@dataclass
class _Maps:
    lines: np.ndarray  # (E, Q, P, 2) float32 map frame
    lines_valid: np.ndarray  # (E, Q, P) bool
    line_centre: np.ndarray  # (E, Q, 2) float32 (mean of the valid points)
    line_ok: np.ndarray  # (E, Q) bool
    obstacles: np.ndarray  # (E, K, 4, 2) float32 corners, CCW
    obstacle_ok: np.ndarray  # (E, K) bool
    obstacle_centre: np.ndarray  # (E, K, 2)
    obstacle_corner_ok: np.ndarray  # (E, K, 4) bool: the corners of a real obstacle


@dataclass
class _Shard:
    """One shard's kept episodes as dense arrays (E episodes, T = longest, A agent slots)."""

    ids: np.ndarray  # (E,) object
    episode: np.ndarray  # (E,) int64 global episode index in the selection
    level: np.ndarray  # (E,) int64
    num_steps: np.ndarray  # (E,) int64
    state: np.ndarray  # (E, T, A, C) float32, channels as loaded
    valid: np.ndarray  # (E, T, A) bool
    agents: _Agents | None
    maps: _Maps | None


def _load_agents(sel: Selection, s: int, ids: np.ndarray, pred: Expr | None) -> _Agents:
    path = sel.shards[s].paths["agents"]
    sel.check_unchanged(path)
    cols = ["episode_id", "agent_id", "role", "alpha", "outcome", "outcome_step", "present"]
    df = _read(path, cols, pred)
    E = len(ids)
    e = _codes(df["episode_id"], ids, path=path)
    a = _np(df, "agent_id").astype(np.int64)
    A = int(a.max()) + 1 if len(a) else 1
    present = np.zeros((E, A), bool)
    present[e, a] = _np(df, "present")
    alpha = np.full((E, A), np.nan, np.float32)
    alpha[e, a] = pc.fill_null(df["alpha"], np.nan).to_numpy()
    role = np.full((E, A), -1, np.int64)
    role[e, a] = _codes(df["role"], ROLES, -1)
    outcome = np.full((E, A), -1, np.int64)
    outcome[e, a] = _codes(df["outcome"], OUTCOMES, -1)
    ostep = np.full((E, A), -1, np.int64)
    ostep[e, a] = pc.fill_null(df["outcome_step"], -1).to_numpy()
    return _Agents(present, alpha, role, outcome, ostep)


def _slots(group: np.ndarray) -> np.ndarray:
    """(n,) the rank of each item within its group (items of a group in order)."""
    order = np.argsort(group, kind="stable")
    g = group[order]
    first = np.searchsorted(g, g, side="left")
    out = np.empty(len(group), np.int64)
    out[order] = np.arange(len(group)) - first
    return out


def feature_points(df: pa.Table, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The points of a maps table's features, all rows end to end, (sum n, 2) float32, and
    each row's count n (rows,) int64; ``path`` names the file in the error of a row whose xs
    and ys differ in length."""
    xs, ys = df["xs"].combine_chunks(), df["ys"].combine_chunks()
    n = pc.list_value_length(xs).to_numpy(zero_copy_only=False).astype(np.int64)
    if not np.array_equal(n, pc.list_value_length(ys).to_numpy(zero_copy_only=False)):
        raise DatasetError(path, "xs and ys of a map feature differ in length")
    flat = np.stack([pc.list_flatten(xs).to_numpy(), pc.list_flatten(ys).to_numpy()], -1)
    flat = flat.astype(np.float32, copy=False)
    return flat, n


def _load_maps(sel: Selection, s: int, ids: np.ndarray, pred: Expr | None,
               kinds: Sequence[str], points: int) -> _Maps:  # fmt: skip
    """Road polylines cut into pieces of ``points`` points that share their end points
    (Q pieces per episode, padded) and obstacle boxes (K per episode), all vectorized."""
    path = sel.shards[s].paths["maps"]
    sel.check_unchanged(path)
    want = _isin("kind", [*kinds, "obstacle"])
    df = _read(path, ["episode_id", "kind", "xs", "ys"], want if pred is None else pred & want)
    E = len(ids)
    e = _codes(df["episode_id"], ids, path=path)
    flat, n = feature_points(df, path)
    start = np.cumsum(n) - n
    is_box = _np(df, "kind") == "obstacle"
    if np.any(n[is_box] != 4):
        raise DatasetError(path, "an obstacle without exactly 4 corners")
    # obstacles: (rows, 4, 2), slot = rank within the episode
    be, bstart = e[is_box], start[is_box]
    bslot = _slots(be)
    K = max(1, int(bslot.max()) + 1 if len(bslot) else 1)
    boxes = flat[bstart[:, None] + np.arange(4)[None, :]] if len(bstart) else np.zeros((0, 4, 2))
    # polylines: each row of n points -> ceil((n - 1) / (points - 1)) pieces
    line = ~is_box & (n > 0)
    le, lstart, ln = e[line], start[line], n[line]
    step = points - 1
    pieces = np.maximum(1, -(-(ln - 1) // step))
    row = np.repeat(np.arange(len(ln)), pieces)
    j = np.arange(len(row)) - np.repeat(np.cumsum(pieces) - pieces, pieces)
    first = lstart[row] + j * step
    idx = first[:, None] + np.arange(points)[None, :]  # (pieces, P)
    ok = idx < (lstart + ln)[row][:, None]
    pts = flat[np.minimum(idx, (lstart + ln - 1)[row][:, None])] * ok[..., None]
    pe = le[row]
    pslot = _slots(pe)
    Q = max(1, int(pslot.max()) + 1 if len(pslot) else 1)
    out = _Maps(
        lines=np.zeros((E, Q, points, 2), np.float32),
        lines_valid=np.zeros((E, Q, points), bool),
        line_centre=np.zeros((E, Q, 2), np.float32),
        line_ok=np.zeros((E, Q), bool),
        obstacles=np.zeros((E, K, 4, 2), np.float32),
        obstacle_ok=np.zeros((E, K), bool),
        obstacle_centre=np.zeros((E, K, 2), np.float32),
        obstacle_corner_ok=np.zeros((E, K, 4), bool),
    )
    out.lines[pe, pslot] = pts
    out.lines_valid[pe, pslot] = ok
    out.line_centre[pe, pslot] = pts.sum(1) / ok.sum(1, keepdims=True)
    out.line_ok[pe, pslot] = True
    out.obstacles[be, bslot] = boxes
    out.obstacle_ok[be, bslot] = True
    out.obstacle_centre[be, bslot] = boxes.mean(1) if len(boxes) else 0.0
    out.obstacle_corner_ok[be, bslot] = True
    return out


def _load_shard(sel: Selection, s: int, channels: Sequence[str], agents: bool = True,
                maps: tuple[Sequence[str], int] | None = None) -> _Shard:  # fmt: skip
    """Decode the kept episodes of shard ``s``: steps channels (and, if asked, agent labels
    and map features with (kinds, points per polyline piece))."""
    sl = sel.shard_episodes(s)
    ids = np.asarray(sel.episode_ids[sl], object)
    num_steps = sel.num_steps[sl]
    pred = None if sel.complete[s] else _isin("episode_id", ids.tolist())
    path = sel.shards[s].paths["steps"]
    sel.check_unchanged(path)
    df = _read(path, ["episode_id", "step", "agent_id", "valid", *channels], pred)
    E, T = len(ids), max(1, int(num_steps.max()) if len(num_steps) else 1)
    e = _codes(df["episode_id"], ids, path=path)
    t = _np(df, "step").astype(np.int64)
    a = _np(df, "agent_id").astype(np.int64)
    lab = _load_agents(sel, s, ids, pred) if agents else None
    A = max(int(a.max()) + 1 if len(a) else 1, lab.present.shape[1] if lab else 1)
    if len(t) and (t.min() < 0 or np.any(t >= num_steps[e]) or a.min() < 0):
        raise DatasetError(path, "a step row lies outside its episode's num_steps")
    state = np.zeros((E, T, A, len(channels)), np.float32)
    for i, c in enumerate(channels):
        state[e, t, a, i] = _np(df, c)
    valid = np.zeros((E, T, A), bool)
    valid[e, t, a] = _np(df, "valid")
    if lab is not None and lab.present.shape[1] < A:
        pad = A - lab.present.shape[1]
        lab = _Agents(
            np.pad(lab.present, ((0, 0), (0, pad))),
            np.pad(lab.alpha, ((0, 0), (0, pad)), constant_values=np.nan),
            *(np.pad(x, ((0, 0), (0, pad)), constant_values=-1)
              for x in (lab.role, lab.outcome, lab.outcome_step)),
        )  # fmt: skip
    m = _load_maps(sel, s, ids, pred, maps[0], maps[1]) if maps is not None else None
    return _Shard(
        ids=ids,
        episode=np.arange(sl.start, sl.stop, dtype=np.int64),
        level=sel.level[sl],
        num_steps=num_steps,
        state=state,
        valid=valid,
        agents=lab,
        maps=m,
    )


class _ShardCache:
    """At most ``size`` decoded shards, least recently used first out; per process (a
    DataLoader worker starts empty: the cache is not pickled)."""

    def __init__(self, size: int):
        if size < 1:
            raise ValueError(f"cache_shards: must be >= 1, got {size}")
        self.size = size
        self._items: OrderedDict[int, _Shard] = OrderedDict()
        self.loads = 0

    def get(self, s: int, load) -> _Shard:
        hit = self._items.get(s)
        if hit is not None:
            self._items.move_to_end(s)
            return hit
        while len(self._items) >= self.size:
            self._items.popitem(last=False)
        self.loads += 1
        self._items[s] = out = load(s)
        return out

    def clear(self) -> None:
        self._items.clear()

    def __getstate__(self) -> dict:
        return {"size": self.size, "_items": OrderedDict(), "loads": 0}


def _check_features(features: Sequence[str]) -> tuple[str, ...]:
    feats = tuple(features)
    bad = [f for f in feats if f not in STEP_FEATURES]
    if bad or not feats:
        raise ValueError(f"features: unknown {bad or 'empty'}; choose from {list(STEP_FEATURES)}")
    if len(set(feats)) != len(feats):
        raise ValueError(f"features: repeated names in {list(feats)}")
    return feats
