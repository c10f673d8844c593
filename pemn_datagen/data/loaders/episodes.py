"""One item per episode (map-style), and the step rows as a worker- and rank-split stream."""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import pyarrow.compute as pc
import torch
from torch.utils.data import Dataset, IterableDataset, get_worker_info

from .batches import Episode, StepBatch
from .selection import MAP_KINDS, STATE_FEATURES, Filter, _isin, _np, _read, select_episodes
from .shards import _check_features, _codes, _load_agents, _load_shard, _ShardCache


# ============================================================================ episodes
class EpisodeDataset(Dataset):
    """Map-style dataset: item i is kept episode i (:class:`Episode`), all agents, full
    length, map frame. Batch with ``collate_fn=collate_episodes``.

    Args mirror :class:`TrajectoryWindows`: ``where``, ``features`` (C channels),
    ``map_points`` (P), ``map_kinds``, ``verify``, ``cache_shards``.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        where: Filter | Mapping[str, Any] | None = None,
        *,
        features: Sequence[str] = STATE_FEATURES,
        map_points: int = 16,
        map_kinds: Sequence[str] = ("road_edge",),
        verify: bool = True,
        cache_shards: int = 4,
    ):
        self.features = _check_features(features)
        if map_points < 2:
            raise ValueError(f"map_points: must be >= 2, got {map_points}")
        bad = [k for k in map_kinds if k not in MAP_KINDS]
        if bad or not map_kinds:
            raise ValueError(f"map_kinds: unknown {bad or 'empty'}; use {list(MAP_KINDS)}")
        self.map_points, self.map_kinds = int(map_points), tuple(map_kinds)
        self.selection = select_episodes(root, where, verify)
        self._cache = _ShardCache(cache_shards)
        self._shard_of = np.repeat(
            np.arange(len(self.selection.shards)), np.diff(self.selection.offsets)
        )

    def __len__(self) -> int:
        return self.selection.num_episodes

    @property
    def episode_ids(self) -> list[str]:
        return self.selection.episode_ids

    def __getitem__(self, index: int) -> Episode:
        n = len(self)
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f"episode index {index} out of range for {n} episodes")
        s = int(self._shard_of[index])
        d = self._cache.get(s, lambda k: _load_shard(
            self.selection, k, self.features, True, (self.map_kinds, self.map_points)))  # fmt: skip
        i = index - int(self.selection.offsets[s])
        T = int(d.num_steps[i])
        ag, m = d.agents, d.maps
        assert ag is not None and m is not None
        q = max(1, int(m.line_ok[i].sum()))
        k = max(1, int(m.obstacle_ok[i].sum()))
        t = torch.from_numpy
        return Episode(
            states=t(d.state[i, :T].copy()),
            valid=t(d.valid[i, :T].copy()),
            present=t(ag.present[i].copy()),
            alpha=t(ag.alpha[i].copy()),
            role=t(ag.role[i].copy()),
            outcome=t(ag.outcome[i].copy()),
            outcome_step=t(ag.outcome_step[i].copy()),
            map_polylines=t(m.lines[i, :q].copy()),
            map_polylines_valid=t(m.lines_valid[i, :q].copy()),
            obstacles=t(m.obstacles[i, :k].copy()),
            obstacles_valid=t(m.obstacle_ok[i, :k].copy()),
            episode=index,
            level=int(d.level[i]),
            episode_id=str(d.ids[i]),
            split=str(self.selection.split[index]),
        )


# ============================================================================ stream
class StepStream(IterableDataset):
    """The step rows of the kept episodes as :class:`StepBatch` es of ``batch_size`` rows
    (the last of each consumer may be shorter); use ``DataLoader(stream, batch_size=None,
    num_workers=...)``.

    Work is split by episode: the kept episodes, shard by shard in a shard order shuffled
    with (``seed``, epoch) when ``shuffle``, are cut into ``world_size x num_workers``
    contiguous, near-equal slices (sizes differ by at most one episode), and DataLoader
    worker w of rank r reads slice ``r * num_workers + w``, so the consumers together read
    every kept episode exactly once, each episode whole, in (episode, step, agent) order.
    Every rank must use the same ``num_workers`` and epoch. ``rank`` and ``world_size``
    default to ``torch.distributed`` when it is initialized, else 0 and 1. Call
    :meth:`set_epoch` before each epoch (before iterating a DataLoader, so that its
    workers see it). ``valid_only`` drops the rows where the car is not on the road.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        where: Filter | Mapping[str, Any] | None = None,
        *,
        batch_size: int = 4096,
        features: Sequence[str] = (*STATE_FEATURES, "accel_cmd", "steer_cmd"),
        shuffle: bool = True,
        seed: int = 0,
        valid_only: bool = False,
        rank: int | None = None,
        world_size: int | None = None,
        verify: bool = True,
    ):
        if batch_size < 1:
            raise ValueError(f"batch_size: must be >= 1, got {batch_size}")
        if (rank is None) != (world_size is None):
            raise ValueError("rank and world_size: give both or neither")
        if world_size is not None and not 0 <= rank < world_size:  # type: ignore[operator]
            raise ValueError(f"rank {rank} out of range for world_size {world_size}")
        self.features = _check_features(features)
        self.batch_size, self.shuffle, self.seed = int(batch_size), shuffle, int(seed)
        self.valid_only = valid_only
        self.rank, self.world_size = rank, world_size
        self.epoch = 0
        self.selection = select_episodes(root, where, verify)

    @property
    def episode_ids(self) -> list[str]:
        return self.selection.episode_ids

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _rank_world(self) -> tuple[int, int]:
        if self.world_size is not None:
            return int(self.rank), int(self.world_size)  # type: ignore[arg-type]
        dist = torch.distributed
        if dist.is_available() and dist.is_initialized():
            return dist.get_rank(), dist.get_world_size()
        return 0, 1

    def plan(self, rank: int, world_size: int, worker: int = 0,
             num_workers: int = 1) -> list[tuple[int, np.ndarray]]:  # fmt: skip
        """The (shard, global episode indices) that worker ``worker`` of ``num_workers`` on
        rank ``rank`` of ``world_size`` reads this epoch."""
        sel = self.selection
        S = len(sel.shards)
        order = np.arange(S)
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(S)
        eps = np.concatenate([np.arange(sel.offsets[s], sel.offsets[s + 1]) for s in order]
                             ) if S else np.zeros(0, np.int64)  # fmt: skip
        k, K, n = rank * num_workers + worker, world_size * num_workers, len(eps)
        mine = eps[(n * k) // K : (n * (k + 1)) // K]
        shard_of = np.searchsorted(sel.offsets, mine, side="right") - 1
        starts = np.concatenate([[0], np.nonzero(np.diff(shard_of))[0] + 1, [len(mine)]])
        bounds = zip(starts[:-1], starts[1:], strict=True)
        return [(int(shard_of[i]), mine[i:j]) for i, j in bounds if j > i]

    def _rows(self, s: int, eps: np.ndarray) -> dict[str, np.ndarray]:
        sel = self.selection
        ids = [sel.episode_ids[i] for i in eps]
        path = sel.shards[s].paths["steps"]
        sel.check_unchanged(path)
        full = sel.complete[s] and len(eps) == sel.offsets[s + 1] - sel.offsets[s]
        by_id = None if full else _isin("episode_id", ids)
        pred = by_id
        if self.valid_only:
            pred = pc.field("valid") if pred is None else pred & pc.field("valid")
        df = _read(path, ["episode_id", "step", "agent_id", "valid", *self.features], pred)
        e = _codes(df["episode_id"], ids, path=path)
        a = _np(df, "agent_id").astype(np.int64)
        lab = _load_agents(sel, s, np.asarray(ids, object), by_id)
        return {
            "states": np.stack([_np(df, c) for c in self.features], 1).astype(np.float32),
            "valid": _np(df, "valid"),
            "episode": eps[e].astype(np.int64),
            "step": _np(df, "step").astype(np.int64),
            "agent_id": a,
            "level": sel.level[eps[e]],
            "alpha": lab.alpha[e, a],
            "role": lab.role[e, a],
            "outcome": lab.outcome[e, a],
        }

    def _batch(self, arrays: dict[str, np.ndarray]) -> StepBatch:
        ids = self.selection.episode_ids
        return StepBatch.from_arrays(arrays, episode_id=[ids[i] for i in arrays["episode"]])

    def __iter__(self) -> Iterator[StepBatch]:
        info = get_worker_info()
        worker, num_workers = (info.id, info.num_workers) if info is not None else (0, 1)
        rank, world = self._rank_world()
        bs = self.batch_size
        rest: dict[str, np.ndarray] | None = None
        for s, eps in self.plan(rank, world, worker, num_workers):
            rows = self._rows(s, eps)
            if rest is not None:
                rows = {k: np.concatenate([rest[k], v]) for k, v in rows.items()}
            n = len(rows["step"])
            full = n - n % bs
            for b in range(0, full, bs):
                yield self._batch({k: v[b : b + bs] for k, v in rows.items()})
            rest = {k: v[full:] for k, v in rows.items()} if full < n else None
        if rest is not None:
            yield self._batch(rest)
