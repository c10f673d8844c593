"""StepStream under torch.distributed: rank processes started with
``torch.multiprocessing.spawn`` (gloo), whose DataLoader workers are spawn-started in turn
(the start method a spawned process inherits), so that the workers have no process group.
Every rank writes the (episode_id, step, agent_id) keys it read; the parent counts them
against the steps table read back with polars."""

from __future__ import annotations

import json
import pickle
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch.distributed as dist
import torch.multiprocessing as mp
from torch.utils.data import DataLoader

from pemn_datagen.data.loaders import StepStream, episodes

WHERE = {"split": "train"}  # 20 episodes of 104 to 476 rows
BATCH = 64
# what the ranks run, one spawn per world size: name -> (DataLoader num_workers,
# equal_batches, world sizes); each spawn-started process costs 2-3 s of CPU here
CONFIGS = {"workers2": (2, False, (2, 3)), "workers0": (0, False, (2, 3)),
           "equal2": (2, True, (2,)), "equal0": (0, True, (2, 3))}  # fmt: skip
Key = tuple[str, int, int]


@pytest.fixture(scope="module")
def root(loaders_root: Path) -> Path:
    return loaders_root  # the dataset of tests/data/test_loaders.py


def _split_rows(root: Path, valid_only: bool = False) -> Counter[Key]:
    """The keys of the split's step rows (its valid ones), read back with polars."""
    import polars as pl  # here, not at the top, to keep it out of the spawned ranks

    def scan(table: str) -> pl.LazyFrame:
        return pl.scan_parquet(str(root / table / "**" / "*.parquet"), hive_partitioning=True)

    ids = scan("episodes").filter(pl.col("split") == WHERE["split"]).select("episode_id")
    steps = scan("steps").join(ids, on="episode_id")
    if valid_only:
        steps = steps.filter(pl.col("valid"))
    return Counter(steps.select("episode_id", "step", "agent_id").collect().iter_rows())


@pytest.fixture(scope="module")
def want(root: Path) -> Counter[Key]:
    got = _split_rows(root)
    assert len(got) == sum(got.values()) == 4686
    return got


def _keys(batch) -> list[Key]:
    return list(zip(batch.episode_id, batch.step.tolist(), batch.agent_id.tolist(), strict=True))


def _read(stream: StepStream, num_workers: int) -> dict:
    keys: list[Key] = []
    sizes: list[int] = []
    for b in DataLoader(stream, batch_size=None, num_workers=num_workers):
        sizes.append(b.batch_size)
        keys += _keys(b)
    return {"keys": keys, "sizes": sizes, "rank_world": [stream.rank, stream.world_size]}


def _rank_main(rank: int, world: int, init: str, root: str, out: str) -> None:
    """One rank: every config of CONFIGS for this world size, one epoch each."""
    early = StepStream(root, where=WHERE, batch_size=BATCH)  # made too early
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    result: dict = {}
    try:
        for name, (num_workers, equal, worlds) in CONFIGS.items():
            if world not in worlds:
                continue
            try:  # a config that fails is reported by the parent, with the others' counts
                kw = {"equal_batches": True} if equal else {}
                stream = StepStream(root, where=WHERE, batch_size=BATCH, seed=5, **kw)
                stream.set_epoch(1)
                result[name] = _read(stream, num_workers)
            except Exception as exc:  # noqa: BLE001
                result[name] = {"error": repr(exc)}
        try:
            next(iter(early))
            result["early"] = "read without error"
        except RuntimeError as exc:
            result["early"] = str(exc)
    finally:
        dist.destroy_process_group()
    Path(out, f"{rank}.json").write_text(json.dumps(result))


@pytest.fixture(scope="module")
def spawned(root: Path, tmp_path_factory: pytest.TempPathFactory) -> Callable[[int], list]:
    """world size -> each rank's results, spawned once per world size."""
    done: dict[int, list] = {}

    def get(world: int) -> list:
        if world not in done:
            out = tmp_path_factory.mktemp(f"world{world}")
            init = f"file://{out / 'init'}"
            mp.spawn(_rank_main, args=(world, init, str(root), str(out)), nprocs=world)
            done[world] = [json.loads((out / f"{r}.json").read_text()) for r in range(world)]
        return done[world]

    return get


def _cases(*names: str) -> list:
    return [pytest.param(w, n, id=f"world{w}-{n}") for n in names for w in CONFIGS[n][2]]


def _runs(spawned, world: int, name: str) -> list[dict]:
    runs = [r[name] for r in spawned(world)]
    errors = [r["error"] for r in runs if "error" in r]
    assert not errors, errors
    return runs


def _counts(runs: list[dict]) -> Counter[Key]:
    return Counter(tuple(k) for r in runs for k in r["keys"])


@pytest.mark.parametrize("world, name", _cases("workers2", "workers0"))
def test_ranks_together_read_every_row_once(spawned, want: Counter[Key], world, name):
    runs = _runs(spawned, world, name)
    got = _counts(runs)
    rows = [len(r["keys"]) for r in runs]
    twice = sum(c > 1 for c in got.values())
    assert sum(rows) == sum(want.values()), f"rows per rank {rows}, {twice} keys read twice"
    assert got == want
    assert [r["rank_world"] for r in runs] == [[r, world] for r in range(world)]


@pytest.mark.parametrize("world, name", _cases("equal2", "equal0"))
def test_equal_batches_give_every_rank_the_same_count(spawned, want: Counter[Key], world, name):
    runs = _runs(spawned, world, name)
    batches = [len(r["sizes"]) for r in runs]
    assert len(set(batches)) == 1 and batches[0] > 0, batches
    assert all(0 < s <= BATCH for r in runs for s in r["sizes"])
    got = _counts(runs)
    assert max(got.values()) == 1 and set(got) <= set(want)
    assert sum(got.values()) >= 0.8 * sum(want.values())  # see the exact count below


@pytest.mark.parametrize("world", [2, 3])
def test_a_stream_made_before_init_process_group_is_refused(spawned, world):
    for r in spawned(world):
        assert "init_process_group" in r["early"], r["early"]


# ------------------------------------------------------------------- in one process
def test_explicit_rank_and_world_win_and_survive_pickling(root: Path, want: Counter[Key]):
    with pytest.raises(ValueError, match="both or neither"):
        StepStream(root, where=WHERE, rank=1)
    with pytest.raises(ValueError, match="out of range"):
        StepStream(root, where=WHERE, rank=3, world_size=3)
    got: Counter[Key] = Counter()
    for rank in range(3):
        s = StepStream(root, where=WHERE, batch_size=BATCH, rank=rank, world_size=3)
        copy = pickle.loads(pickle.dumps(s))  # what a spawn-started worker gets
        assert (copy.rank, copy.world_size) == (rank, 3)
        assert type(copy.rank) is int and type(copy.world_size) is int
        got.update(_read(copy, 0)["keys"])
    assert got == want
    alone = StepStream(root, where=WHERE)
    assert (alone.rank, alone.world_size) == (0, 1)


def _best_smallest(rows: list[int], K: int) -> int:
    """The most rows the smallest of K contiguous, non-empty slices of ``rows`` can have
    (dynamic programme over the cuts)."""
    ends = [0]
    for r in rows:
        ends.append(ends[-1] + r)
    n, NONE = len(rows), -1
    best = [[NONE] * (n + 1) for _ in range(K + 1)]  # best[k][j]: rows[:j] in k slices
    best[0][0] = 1 << 62
    for k in range(1, K + 1):
        for j in range(k, n + 1):
            best[k][j] = max((min(best[k - 1][i], ends[j] - ends[i]) for i in range(k - 1, j)
                              if best[k - 1][i] != NONE), default=NONE)  # fmt: skip
    return best[K][n]


@pytest.mark.parametrize("valid_only", [False, True])
def test_equal_batches_for_any_world_and_workers(root: Path, valid_only: bool, monkeypatch):
    """Every (rank, worker) consumer run in turn here, as the DataLoader workers would;
    every consumer yields ceil(the best smallest slice / batch size) batches."""
    info: list = [None]  # None: the main process, as with num_workers 0
    monkeypatch.setattr(episodes, "get_worker_info", lambda: info[0])
    want = _split_rows(root, valid_only)
    rows_of = Counter(k[0] for k in want)
    unequal = 0
    for world in (2, 3, 5):
        for num_workers in (0, 3):
            workers = [SimpleNamespace(id=w, num_workers=num_workers)
                       for w in range(num_workers)] or [None]  # fmt: skip
            batches: dict[bool, list[int]] = {False: [], True: []}
            got: Counter[Key] = Counter()
            for rank in range(world):
                for equal in (False, True):
                    s = StepStream(root, where=WHERE, batch_size=BATCH, seed=2, rank=rank,
                                   world_size=world, valid_only=valid_only,
                                   equal_batches=equal)  # fmt: skip
                    s.set_epoch(3)
                    n = 0
                    for info[0] in workers:
                        for b in s:
                            assert not valid_only or bool(b.valid.all())
                            if equal:
                                got.update(_keys(b))
                            n += 1
                    batches[equal].append(n)
            info[0] = None
            case = (world, num_workers, batches)
            assert len(set(batches[True])) == 1, case
            assert max(got.values()) == 1 and set(got) <= set(want), case
            unequal += len(set(batches[False])) > 1
            # the episodes in this epoch's order, from the plan of every consumer in turn
            K = world * len(workers)
            order = [s.episode_ids[e] for k in range(K)
                     for _, eps in s.plan(k // len(workers), world, k % len(workers),
                                          len(workers)) for e in eps]  # fmt: skip
            assert sorted(order) == sorted(rows_of)
            smallest = _best_smallest([rows_of[e] for e in order], K)
            assert batches[True][0] == len(workers) * -(-smallest // BATCH), case
    assert unequal  # without equal_batches, the counts differ


def test_equal_batches_refuses_more_consumers_than_episodes(root: Path):
    s = StepStream(root, where=WHERE, batch_size=BATCH, rank=0, world_size=21,
                   equal_batches=True)  # fmt: skip
    with pytest.raises(ValueError, match="consumers"):
        next(iter(s))
