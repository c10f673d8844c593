"""Map-style trajectory windows for prediction models, and their shard-aware batch sampler."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from functools import partial
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from .batches import WindowItems, collate_windows
from .kernels import _fill_nearest, _fill_windows, _flat2
from .selection import FRAMES, MAP_KINDS, STATE_FEATURES, Filter, select_episodes
from .shards import _check_features, _load_shard, _Shard, _ShardCache


class TrajectoryWindows(Dataset):
    """Map-style dataset of trajectory windows for prediction models.

    Windows: one per (episode, agent, current step t) with the agent valid (on the road)
    at t, t = first valid step of each valid run, then every ``stride``-th step; with
    ``full_future`` only those whose F future steps are all valid. History and future may
    reach outside the episode or over steps where the car is not on the road: those
    positions are masked (``history_valid``, ``future_valid``), never dropped.

    Args:
        root: dataset directory (with ``manifest.json``).
        history: H, steps up to and including t (>= 1).
        future: F, steps after t (>= 0).
        frame: ``"agent"`` (translate and rotate so the agent is at the origin facing +x at
            t: x, y, yaw, vx, vy and the map are transformed) or ``"world"`` (map frame).
        where: a :class:`Filter` or its mapping.
        neighbours: N, the other agents of the episode, nearest at t first (agents not on
            the road at t after them), padded with empty slots.
        features: the C channels, steps columns (:data:`STEP_FEATURES`).
        stride: keep every stride-th current step of each run.
        full_future: only windows whose whole future is valid.
        neighbour_future: the neighbours' tensors span H + F steps instead of H.
        map_polylines, map_points: M road-edge pieces of P points (about 2 m apart), the M
            nearest to the agent at t (by piece centre, within ``map_radius`` m).
        obstacles: K, the nearest obstacle boxes within ``map_radius``.
        map_kinds: polyline kinds: ``"road_edge"`` and/or ``"centerline"``.
        verify: check every file's size and sha256 against the manifest, and that it has
            not changed since, when a shard is decoded (schema versions are always checked).
        cache_shards: decoded shards kept per process (a shard of 256 episodes of 400 steps
            and 2 cars with the default channels is about 7 MB).

    Opening reads the manifest, the kept shards' ``episodes`` rows and, one shard at a time,
    their ``steps`` valid column, to index the windows as runs of valid steps (a few bytes
    per agent, not per window). Items are decoded lazily, a shard at a time, per process.

    Use :meth:`dataloader` (or ``DataLoader(ds, batch_sampler=ds.batch_sampler(256),
    collate_fn=collate_windows)``): batches come from ``__getitems__`` in one gather per
    shard, and :class:`ShardBatchSampler` keeps each worker's reads to a few shards at a
    time. A plain ``DataLoader(ds, batch_size=256, shuffle=True)`` works too (dict batches
    from torch's default collate), but random order over a large dataset reloads shards.
    For DDP, give each rank a ``torch.utils.data.DistributedSampler`` (or use
    :class:`.StepStream`).
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        history: int = 10,
        future: int = 30,
        frame: str = "agent",
        where: Filter | Mapping[str, Any] | None = None,
        *,
        neighbours: int = 4,
        features: Sequence[str] = STATE_FEATURES,
        stride: int = 1,
        full_future: bool = False,
        neighbour_future: bool = False,
        map_polylines: int = 8,
        map_points: int = 16,
        obstacles: int = 4,
        map_radius: float = 50.0,
        map_kinds: Sequence[str] = ("road_edge",),
        verify: bool = True,
        cache_shards: int = 4,
    ):
        if history < 1 or future < 0:
            raise ValueError(f"history must be >= 1 and future >= 0, got {history}, {future}")
        if frame not in FRAMES:
            raise ValueError(f"frame: {frame!r}; use one of {list(FRAMES)}")
        if stride < 1 or neighbours < 0 or map_polylines < 1 or obstacles < 1 or map_points < 2:
            raise ValueError("stride, map_polylines, obstacles must be >= 1, map_points >= 2, "
                             "neighbours >= 0")  # fmt: skip
        bad = [k for k in map_kinds if k not in MAP_KINDS]
        if bad or not map_kinds:
            raise ValueError(f"map_kinds: unknown {bad or 'empty'}; use {list(MAP_KINDS)}")
        self.history, self.future, self.frame = int(history), int(future), frame
        self.neighbours, self.stride = int(neighbours), int(stride)
        self.full_future, self.neighbour_future = bool(full_future), bool(neighbour_future)
        self.features = _check_features(features)
        self.map_polylines, self.map_points = int(map_polylines), int(map_points)
        self.obstacles, self.map_radius = int(obstacles), float(map_radius)
        self.map_kinds = tuple(map_kinds)
        extra = [c for c in ("x", "y", "yaw", "vx", "vy") if c not in self.features]
        self._channels = self.features + tuple(extra)
        ch = {c: i for i, c in enumerate(self._channels)}
        self._ix, self._iy, self._iyaw = ch["x"], ch["y"], ch["yaw"]
        self._ivx, self._ivy = ch["vx"], ch["vy"]
        self.selection = select_episodes(root, where, verify)
        self._cache = _ShardCache(cache_shards)
        self._build_index()
        if len(self):  # compile (or load) the kernels here, once, not in every worker
            self.__getitems__([0])
            self._cache.clear()

    # ------------------------------------------------------------------ index
    def _build_index(self) -> None:
        """Runs of consecutive valid current steps: (shard, episode, agent, first t) and a
        cumulative window count (windows = sum over runs, not stored one by one)."""
        sel = self.selection
        parts: list[np.ndarray] = []
        for s in range(len(sel.shards)):
            v = _load_shard(sel, s, (), agents=False).valid  # (E, T, A)
            v = np.transpose(v, (0, 2, 1))
            edge = np.diff(np.pad(v.astype(np.int8), ((0, 0), (0, 0), (1, 1))), axis=-1)
            e0, a0, t0 = np.nonzero(edge == 1)
            t1 = np.nonzero(edge == -1)[2]  # same (e, a, t) order: one end per start
            if self.full_future:
                t1 = t1 - self.future
            n = np.maximum(0, (t1 - t0 + self.stride - 1) // self.stride)
            keep = n > 0
            parts.append(np.stack([np.full(keep.sum(), s), e0[keep], a0[keep], t0[keep],
                                   n[keep]], 1))  # fmt: skip
        runs = np.concatenate(parts) if parts else np.zeros((0, 5), np.int64)
        self._run_shard = runs[:, 0].astype(np.int32)
        self._run_e = runs[:, 1].astype(np.int32)
        self._run_a = runs[:, 2].astype(np.int32)
        self._run_t0 = runs[:, 3].astype(np.int32)
        self._cum = np.concatenate([[0], np.cumsum(runs[:, 4])]).astype(np.int64)
        first = np.searchsorted(self._run_shard, np.arange(len(sel.shards) + 1), side="left")
        self._shard_windows = self._cum[first]  # (S + 1,): windows of shard s

    def __len__(self) -> int:
        return int(self._cum[-1])

    @property
    def episode_ids(self) -> list[str]:
        """(E,) the kept episodes; ``WindowBatch.episode`` indexes this list."""
        return self.selection.episode_ids

    @property
    def num_shards(self) -> int:
        return len(self.selection.shards)

    def shard_windows(self, s: int) -> range:
        """The window indices of shard s (contiguous)."""
        return range(int(self._shard_windows[s]), int(self._shard_windows[s + 1]))

    def locate(self, index: np.ndarray | Sequence[int]) -> tuple[np.ndarray, ...]:
        """(shard, episode within the shard, agent slot, current step) of windows, each (B,)."""
        idx = np.asarray(index, np.int64).reshape(-1)
        n = len(self)
        if len(idx) and (idx.min() < 0 or idx.max() >= n):
            raise IndexError(f"window index out of range for {n} windows")
        r = np.searchsorted(self._cum, idx, side="right") - 1
        t = self._run_t0[r].astype(np.int64) + (idx - self._cum[r]) * self.stride
        return (self._run_shard[r].astype(np.int64), self._run_e[r].astype(np.int64),
                self._run_a[r].astype(np.int64), t)  # fmt: skip

    def window_info(self, index: int) -> tuple[str, int, int]:
        """(episode id, agent id, current step) of window ``index``."""
        s, e, a, t = self.locate([index])
        return self.episode_ids[int(self.selection.offsets[s[0]] + e[0])], int(a[0]), int(t[0])

    # ------------------------------------------------------------------ fetch
    def _shard(self, s: int) -> _Shard:
        maps = (self.map_kinds, self.map_points)
        return self._cache.get(s, lambda k: _load_shard(self.selection, k, self._channels,
                                                        True, maps))  # fmt: skip

    def __getitem__(self, index: int) -> dict[str, Any]:
        """Window ``index`` as a dict of tensors (the :class:`WindowBatch` fields without the
        batch dimension) and its ``episode_id``."""
        if index < 0:
            index += len(self)
        return self.__getitems__([index])[0]

    def layout(self, batch: int) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """Shape and dtype of every :class:`WindowBatch` tensor for ``batch`` windows."""
        H, F, N, C = self.history, self.future, self.neighbours, len(self.features)
        Wn = H + F if self.neighbour_future else H
        M, P, K, B = self.map_polylines, self.map_points, self.obstacles, batch
        f, b, i = np.dtype(np.float32), np.dtype(bool), np.dtype(np.int64)
        return {
            "history": ((B, H, C), f), "history_valid": ((B, H), b),
            "future": ((B, F, C), f), "future_valid": ((B, F), b),
            "neighbours": ((B, N, Wn, C), f), "neighbours_valid": ((B, N, Wn), b),
            "neighbours_mask": ((B, N), b), "neighbours_agent_id": ((B, N), i),
            "map_polylines": ((B, M, P, 2), f), "map_polylines_valid": ((B, M, P), b),
            "obstacles": ((B, K, 4, 2), f), "obstacles_valid": ((B, K), b),
            "origin": ((B, 3), f), "alpha": ((B,), f), "neighbours_alpha": ((B, N), f),
            "role": ((B,), i), "neighbours_role": ((B, N), i), "outcome": ((B,), i),
            "neighbours_outcome": ((B, N), i), "level": ((B,), i), "episode": ((B,), i),
            "agent_id": ((B,), i), "step": ((B,), i),
        }  # fmt: skip

    def __getitems__(self, indices: Sequence[int]) -> WindowItems:
        """Windows ``indices`` gathered shard by shard into batched arrays (views of one
        zeroed buffer, so that :func:`collate_windows` needs no copy)."""
        s, e, a, t = self.locate(indices)
        if len(s) == 0:
            raise IndexError("__getitems__: no indices")
        items = WindowItems.empty(self.layout(len(s)))
        ids = np.empty(len(s), object)
        shards = np.unique(s)
        for sh in shards:
            rows = slice(None) if len(shards) == 1 else np.nonzero(s == sh)[0]
            d = self._shard(int(sh))
            ids[rows] = self._gather(d, e[rows], a[rows], t[rows], items.arrays, rows)
        items.episode_id = ids.tolist()
        return items

    def _gather(self, d: _Shard, e: np.ndarray, a: np.ndarray, t: np.ndarray,
                out: dict[str, np.ndarray], rows: slice | np.ndarray) -> np.ndarray:  # fmt: skip
        """Fill rows ``rows`` of the batch arrays ``out`` (zeroed) with the windows (e, a, t)
        of shard ``d``, each (b,); returns their episode ids (b,)."""
        ag, mp = d.agents, d.maps
        assert ag is not None and mp is not None
        r = np.arange(len(e)) if isinstance(rows, slice) else rows
        agent = self.frame == "agent"
        _fill_windows(
            d.state, d.valid, ag.present, ag.alpha, ag.role, ag.outcome, d.level, d.episode,
            e, a, t, r, self.history, self.future, agent, self._ix, self._iy, self._iyaw,
            self._ivx, self._ivy, len(self.features), out["history"], out["history_valid"],
            out["future"], out["future_valid"], _flat2(out["neighbours"]),
            _flat2(out["neighbours_valid"]), out["neighbours_mask"], out["neighbours_agent_id"],
            out["neighbours_alpha"], out["neighbours_role"], out["neighbours_outcome"],
            out["origin"], out["alpha"], out["role"], out["outcome"], out["level"],
            out["episode"], out["agent_id"], out["step"],
        )  # fmt: skip
        origin = out["origin"]
        B = len(out["origin"])
        _fill_nearest(mp.line_centre, mp.line_ok, mp.lines, mp.lines_valid, e, r, origin,
                      self.map_radius, agent, out["map_polylines"], out["map_polylines_valid"],
                      np.zeros((B, self.map_polylines), bool))  # fmt: skip
        _fill_nearest(mp.obstacle_centre, mp.obstacle_ok, mp.obstacles, mp.obstacle_corner_ok,
                      e, r, origin, self.map_radius, agent, out["obstacles"],
                      np.zeros((B, self.obstacles, 4), bool), out["obstacles_valid"])  # fmt: skip
        return d.ids[e]

    # ------------------------------------------------------------------ loading
    def batch_sampler(self, batch_size: int = 256, shuffle: bool = True, seed: int = 0,
                      drop_last: bool = False, shards_per_group: int | None = None,
                      num_workers: int = 1) -> ShardBatchSampler:  # fmt: skip
        """A :class:`ShardBatchSampler` over this dataset for a DataLoader of
        ``num_workers`` workers (groups of ``shards_per_group`` shards, by default half of
        ``cache_shards``, so that a batch straddling two groups finds both in the cache)."""
        group = shards_per_group or max(1, self._cache.size // 2)
        return ShardBatchSampler(self, batch_size, shuffle, seed, drop_last, group, num_workers)

    def dataloader(self, batch_size: int = 256, shuffle: bool = True, seed: int = 0,
                   drop_last: bool = False, num_workers: int = 0,
                   sharing: str | None = "file_system", **kwargs: Any) -> DataLoader:  # fmt: skip
        """A DataLoader of :class:`WindowBatch` with a :meth:`batch_sampler` (call
        ``loader.batch_sampler.set_epoch(epoch)`` each epoch); ``kwargs`` go to DataLoader.

        ``sharing``: the shared-memory strategy the workers send batches with (set in the
        workers only: the process that reads is unchanged). ``"file_system"`` (default)
        names each batch's segment, while torch's default ``"file_descriptor"`` passes a
        descriptor over a socket, a round trip to the worker for every batch (smoke data,
        2 workers: 91k vs 70k windows/s); None leaves the workers' setting alone."""
        if sharing is not None:
            known = sorted(torch.multiprocessing.get_all_sharing_strategies())
            if sharing not in known:
                raise ValueError(f"sharing: unknown strategy {sharing!r}; use one of {known}")
            if num_workers > 0:
                kwargs["worker_init_fn"] = partial(_init_worker, sharing,
                                                   kwargs.get("worker_init_fn"))  # fmt: skip
        return DataLoader(
            self,
            batch_sampler=self.batch_sampler(
                batch_size, shuffle, seed, drop_last, num_workers=num_workers
            ),
            collate_fn=collate_windows,
            num_workers=num_workers,
            **kwargs,
        )

    def __repr__(self) -> str:
        return (f"TrajectoryWindows({str(self.selection.root)!r}, {len(self)} windows, "
                f"{self.selection.num_episodes} episodes, {self.num_shards} shards, "
                f"history={self.history}, future={self.future}, frame={self.frame!r})")  # fmt: skip


def _init_worker(sharing: str, then: Callable[[int], None] | None, worker_id: int) -> None:
    torch.multiprocessing.set_sharing_strategy(sharing)
    if then is not None:
        then(worker_id)


class ShardBatchSampler(Sampler[list[int]]):
    """Batches of window indices that keep each DataLoader worker on few shards at a time.

    With ``shuffle``, each epoch (seeded by ``seed`` and the epoch of :meth:`set_epoch`)
    permutes the shards and deals them to ``num_workers`` streams (balanced by window
    count); each stream takes its shards ``shards_per_group`` at a time, shuffles the
    windows of a group and cuts them into batches; the streams' batches are interleaved
    (batch i goes to stream i mod num_workers, as a DataLoader deals batches to its
    workers), so each worker decodes about its share of the shards once per epoch. The
    short batches at the streams' ends are merged. Without ``shuffle``, batches follow the
    index order. Every window appears exactly once per epoch; ``drop_last`` drops only
    the final short batch. Batches are drawn lazily: memory holds one group's windows per
    stream, not a permutation of the whole dataset.
    """

    def __init__(self, dataset: TrajectoryWindows, batch_size: int, shuffle: bool = True,
                 seed: int = 0, drop_last: bool = False, shards_per_group: int = 2,
                 num_workers: int = 1):  # fmt: skip
        if batch_size < 1 or shards_per_group < 1:
            raise ValueError("batch_size and shards_per_group must be >= 1")
        self.dataset, self.batch_size = dataset, int(batch_size)
        self.shuffle, self.seed, self.drop_last = shuffle, int(seed), drop_last
        self.shards_per_group = int(shards_per_group)
        self.num_workers = max(1, int(num_workers))
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _streams(self) -> list[list[int]]:
        """This epoch's shards dealt to the worker streams (balanced by window count)."""
        ds = self.dataset
        rng = np.random.default_rng([self.seed, self.epoch])
        sizes = np.diff(ds._shard_windows)
        streams: list[list[int]] = [[] for _ in range(self.num_workers)]
        load = np.zeros(self.num_workers, np.int64)
        for sh in rng.permutation(ds.num_shards):
            w = int(np.argmin(load))
            streams[w].append(int(sh))
            load[w] += sizes[sh]
        return streams

    def _stream(self, w: int, shards: list[int], tails: list[np.ndarray]) -> Iterator[np.ndarray]:
        """Full batches of stream ``w``, a group of shards at a time (memory: one group's
        windows); its short remainder goes to ``tails``."""
        ds, B = self.dataset, self.batch_size
        rng = np.random.default_rng([self.seed, self.epoch, 1 + w])
        carry = np.zeros(0, np.int64)
        for g in range(0, len(shards), self.shards_per_group):
            idx = np.concatenate(
                [np.arange(ds._shard_windows[k], ds._shard_windows[k + 1])
                 for k in shards[g : g + self.shards_per_group]]
            )  # fmt: skip
            idx = np.concatenate([carry, rng.permutation(idx)])
            full = len(idx) - len(idx) % B
            for i in range(0, full, B):
                yield idx[i : i + B]
            carry = idx[full:]
        tails.append(carry)

    def __iter__(self) -> Iterator[list[int]]:
        B, n = self.batch_size, len(self.dataset)
        if not self.shuffle:
            stop = n - n % B if self.drop_last else n
            for i in range(0, stop, B):
                yield list(range(i, min(i + B, n)))
            return
        tails: list[np.ndarray] = []
        active = [self._stream(w, sh, tails) for w, sh in enumerate(self._streams())]
        while active:  # batch i from stream i mod (streams left), as workers take them
            for g in list(active):
                b = next(g, None)
                if b is None:
                    active.remove(g)
                else:
                    yield b.tolist()
        tail = np.concatenate(tails) if tails else np.zeros(0, np.int64)
        for i in range(0, len(tail), B):
            if len(tail) - i >= B or not self.drop_last:
                yield tail[i : i + B].tolist()

    def __len__(self) -> int:
        n = len(self.dataset)
        return n // self.batch_size if self.drop_last else -(-n // self.batch_size)
