"""One item per episode (map-style), and the step rows as a worker- and rank-split stream."""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import pyarrow.compute as pc
import torch
from torch.utils.data import Dataset, IterableDataset, Sampler, get_worker_info

from ..schema import DatasetError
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
            scene_id=_scene(self.selection.scene_id[index]),
        )

    def scenes(self) -> dict[str, list[int]]:
        """The kept episodes of each counterfactual scene: scene id -> item indices (every
        pair's run of the scene that the filter keeps)."""
        return self.selection.scenes()


def _scene(value: object) -> str | None:
    return None if value is None else str(value)


class SceneBatchSampler(Sampler[list[int]]):
    """Batches that each hold one counterfactual scene: every kept episode of the scene,
    one per policy pair, so that a batch compares pairs with the map and start held fixed.
    ``DataLoader(ds, batch_sampler=SceneBatchSampler(ds), collate_fn=collate_episodes)``.

    Scenes come in scene-id order, or shuffled by ``seed`` and the epoch
    (:meth:`set_epoch`) when ``shuffle``; ordinary episodes are left out."""

    def __init__(self, dataset: EpisodeDataset, shuffle: bool = False, seed: int = 0):
        self.groups = list(dataset.scenes().values())
        if not self.groups:
            raise ValueError(
                f"{dataset.selection.root}: no counterfactual scene among the kept episodes "
                "(build with generation.counterfactual.scenes > 0, or widen where=)"
            )
        self.shuffle, self.seed, self.epoch = bool(shuffle), int(seed), 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.groups)

    def __iter__(self) -> Iterator[list[int]]:
        order = np.arange(len(self.groups))
        if self.shuffle:
            order = np.random.default_rng((self.seed, self.epoch)).permutation(order)
        for g in order:
            yield list(self.groups[g])


# ============================================================================ stream
class StepStream(IterableDataset):
    """The step rows of the kept episodes as :class:`StepBatch` es of ``batch_size`` rows
    (the last of each consumer may be shorter); use ``DataLoader(stream, batch_size=None,
    num_workers=...)``.

    Work is split by episode: the kept episodes, shard by shard in a shard order shuffled
    with (``seed``, epoch) when ``shuffle``, are cut into ``world_size x num_workers``
    contiguous slices, near-equal (sizes differ by at most one episode; see
    ``equal_batches``), and DataLoader worker w of rank r reads slice
    ``r * num_workers + w``, so the consumers together read every kept episode exactly
    once, each episode whole, in (episode, step, agent) order. Every rank must use the same
    ``num_workers``, epoch and arguments. Call :meth:`set_epoch` before each epoch (before
    iterating a DataLoader, so that its workers see it). ``valid_only`` drops the rows
    where the car is not on the road.

    ``rank`` and ``world_size`` are fixed here, where the stream is made: the arguments
    when given (both or neither), else ``torch.distributed``'s when it is initialized,
    else 0 and 1. They are stored as plain ints, so that the copies that DataLoader
    workers get carry them: a spawn- or forkserver-started worker (spawn is the default in
    a process started by ``torch.multiprocessing.spawn``) has no process group of its own.
    So make the stream after ``init_process_group``; a stream made before it (with no
    ``rank`` / ``world_size``) raises when iterated in a process whose group says
    otherwise, rather than have every rank read everything.

    ``equal_batches`` gives every consumer, hence every rank (over its workers, which the
    DataLoader takes in turn), the same number of batches per epoch, as DDP needs (a rank
    with a batch more waits for ever in its all-reduce). The slices are then cut by rows
    rather than episodes: still contiguous, episodes whole, the cut whose smallest slice
    has the most rows. Each consumer yields the ``min`` over all consumers of
    ``ceil(rows / batch_size)`` batches: those with more rows stop there, dropping the
    tail of their slice for this epoch (the shuffle moves the cuts every epoch), so that
    no row is read twice, where padding by repeating rows would keep every row but weight
    some twice. What is dropped grows with an episode's rows against a consumer's: with
    20 episodes of 104 to 476 rows, 0-3% at 2 consumers, 5-10% at 3 or 4, 11-18% at 6
    (cut by episode count instead: 0-6%, 14-28%, 35-46%); little with many episodes per
    consumer. A consumer's last batch may still be shorter. The counts come from the plan
    alone, the same on every rank without communication: ``num_agents x num_steps`` of
    each episode (the ``episodes`` table), or with ``valid_only`` its valid rows, counted
    from the ``steps`` files' ``episode_id`` and ``valid`` columns (read once, here).
    Iterating raises :class:`ValueError` when a consumer would have no rows (say, more
    consumers than episodes), as no rank could then get a batch.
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
        equal_batches: bool = False,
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
        self.valid_only, self.equal_batches = valid_only, bool(equal_batches)
        self._rank_given = world_size is not None
        if self._rank_given:
            self.rank, self.world_size = int(rank), int(world_size)  # type: ignore[arg-type]
        else:
            self.rank, self.world_size = _dist_rank_world() or (0, 1)
        self.epoch = 0
        self.selection = select_episodes(root, where, verify)
        self._episode_rows = self._count_rows() if self.equal_batches else None

    @property
    def episode_ids(self) -> list[str]:
        return self.selection.episode_ids

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _count_rows(self) -> np.ndarray:
        """(E,) int64: the rows each kept episode yields (its valid rows with valid_only)."""
        sel = self.selection
        out = np.zeros(sel.num_episodes, np.int64)
        for s, shard in enumerate(sel.shards):
            part = sel.shard_episodes(s)
            ids = sel.episode_ids[part]
            by_id = None if sel.complete[s] else _isin("episode_id", ids)
            if self.valid_only:
                path = shard.paths["steps"]
                sel.check_unchanged(path)
                pred = pc.field("valid") if by_id is None else by_id & pc.field("valid")
                e = _codes(_read(path, ["episode_id"], pred)["episode_id"], ids, path=path)
                out[part] = np.bincount(e, minlength=len(ids))
            else:
                path = shard.paths["episodes"]
                sel.check_unchanged(path)
                df = _read(path, ["episode_id", "num_agents"], by_id)
                e = _codes(df["episode_id"], ids, path=path) + part.start
                out[e] = _np(df, "num_agents").astype(np.int64) * sel.num_steps[e]
        return out

    def _order(self) -> np.ndarray:
        """The kept episodes in this epoch's shard order."""
        sel = self.selection
        S = len(sel.shards)
        order = np.arange(S)
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(S)
        return np.concatenate([np.arange(sel.offsets[s], sel.offsets[s + 1]) for s in order]
                              ) if S else np.zeros(0, np.int64)  # fmt: skip

    def _cuts(self, eps: np.ndarray, K: int) -> np.ndarray:
        """(K + 1,) the slice bounds in ``eps``: near-equal episode counts, or with
        equal_batches the contiguous cut whose smallest slice has the most rows (binary
        search on that size, each try a greedy cut)."""
        n = len(eps)
        even = (n * np.arange(K + 1)) // K
        if self._episode_rows is None:
            return even
        ends = np.concatenate([[0], np.cumsum(self._episode_rows[eps])])

        def cut(least: int) -> np.ndarray | None:  # every slice >= least (>= 1) rows
            c = np.zeros(K + 1, np.int64)
            for k in range(1, K):
                c[k] = np.searchsorted(ends, ends[c[k - 1]] + least)
                if c[k] > n:
                    return None
            c[K] = n
            return c if ends[n] - ends[c[K - 1]] >= least else None

        lo, hi = 0, int(ends[-1]) // K
        while lo < hi:
            mid = (lo + hi + 1) // 2
            lo, hi = (mid, hi) if cut(mid) is not None else (lo, mid - 1)
        best = cut(lo) if lo else None
        return even if best is None else best

    def _quota(self, eps: np.ndarray, cuts: np.ndarray, K: int, num_workers: int) -> int:
        """The batches every consumer yields with equal_batches: the fewest any needs."""
        assert self._episode_rows is not None
        ends = np.concatenate([[0], np.cumsum(self._episode_rows[eps])])
        per = ends[cuts[1:]] - ends[cuts[:-1]]
        if ends[-1] and not per.min():
            k = int(np.argmin(per))
            raise ValueError(
                f"equal_batches: consumer {k} of {K} consumers (world_size "
                f"{self.world_size} x num_workers {num_workers}) has no rows to read "
                f"({len(eps)} kept episodes), so no rank would get a batch; use fewer "
                "ranks or workers, or a larger selection"
            )
        return int((-(-per // self.batch_size)).min())

    def plan(self, rank: int, world_size: int, worker: int = 0,
             num_workers: int = 1) -> list[tuple[int, np.ndarray]]:  # fmt: skip
        """The (shard, global episode indices) that worker ``worker`` of ``num_workers`` on
        rank ``rank`` of ``world_size`` reads this epoch (with equal_batches, it may stop
        before the end of the last)."""
        eps = self._order()
        K = world_size * num_workers
        return self._by_shard(eps, self._cuts(eps, K), rank * num_workers + worker)

    def _by_shard(self, eps: np.ndarray, cuts: np.ndarray,
                  k: int) -> list[tuple[int, np.ndarray]]:  # fmt: skip
        sel = self.selection
        mine = eps[cuts[k] : cuts[k + 1]]
        shard_of = np.searchsorted(sel.offsets, mine, side="right") - 1
        starts = np.concatenate([[0], np.nonzero(np.diff(shard_of))[0] + 1, [len(mine)]])
        bounds = zip(starts[:-1], starts[1:], strict=True)
        return [(int(shard_of[i]), mine[i:j]) for i, j in bounds if j > i]

    def _check_rank(self) -> None:
        """Refuse a rank and world size defaulted before torch.distributed was set up."""
        now = None if self._rank_given else _dist_rank_world()
        if now is not None and now != (self.rank, self.world_size):
            raise RuntimeError(
                f"StepStream was made for rank {self.rank} of {self.world_size}, but "
                f"torch.distributed is now rank {now[0]} of {now[1]}: make the stream after "
                "init_process_group (or pass rank and world_size)"
            )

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
        self._check_rank()
        eps, K = self._order(), self.world_size * num_workers
        cuts = self._cuts(eps, K)
        quota = self._quota(eps, cuts, K, num_workers) if self.equal_batches else None
        if quota == 0:
            return
        bs, done = self.batch_size, 0
        rest: dict[str, np.ndarray] | None = None
        for s, part in self._by_shard(eps, cuts, self.rank * num_workers + worker):
            rows = self._rows(s, part)
            if rest is not None:
                rows = {k: np.concatenate([rest[k], v]) for k, v in rows.items()}
            n = len(rows["step"])
            full = n - n % bs
            for b in range(0, full, bs):
                yield self._batch({k: v[b : b + bs] for k, v in rows.items()})
                done += 1
                if done == quota:
                    return
            rest = {k: v[full:] for k, v in rows.items()} if full < n else None
        if rest is not None:
            yield self._batch(rest)
            done += 1
        if quota is not None and done < quota:  # the counts disagree with the rows read
            raise DatasetError(
                self.selection.root, f"equal_batches: {done} batches read, {quota} counted "
                "(from num_agents x num_steps, or the valid rows): the tables disagree"
            )  # fmt: skip


def _dist_rank_world() -> tuple[int, int] | None:
    """torch.distributed's (rank, world size) when it is initialized, else None."""
    dist = torch.distributed
    if dist.is_available() and dist.is_initialized():
        return int(dist.get_rank()), int(dist.get_world_size())
    return None
