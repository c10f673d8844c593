"""The PyTorch views of a built dataset: windows, episodes, the step stream, filters and
errors, checked against the tables read back independently with polars."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
import torch
from torch.utils.data import DataLoader

from pemn_datagen.data.loaders import (
    STATE_FEATURES,
    EpisodeDataset,
    Episodes,
    StepStream,
    TrajectoryWindows,
    WindowBatch,
    collate_episodes,
    collate_windows,
    selection,
    shards,
)
from pemn_datagen.data.schema import OUTCOMES, VERSION_KEY, DatasetError
from pemn_datagen.io import sha256_file

X, Y, YAW, SPEED, VX, VY = (STATE_FEATURES.index(c) for c in ("x", "y", "yaw", "speed", "vx", "vy"))


@pytest.fixture(scope="module")
def root(loaders_root: Path) -> Path:
    return loaders_root


@pytest.fixture(scope="module")
def tables(root: Path) -> dict[str, pl.DataFrame]:
    """Every table of the dataset, read whole (fine for a test-sized dataset)."""
    out = {}
    for t in ("steps", "agents", "episodes", "maps"):
        df = pl.scan_parquet(str(root / t / "**" / "*.parquet"), hive_partitioning=True)
        out[t] = df.collect()
    return out


def _row(steps: pl.DataFrame, eid: str, step: int, agent: int) -> dict | None:
    r = steps.filter(
        (pl.col("episode_id") == eid) & (pl.col("step") == step) & (pl.col("agent_id") == agent)
    )
    return r.row(0, named=True) if len(r) else None


def _batch(ds: TrajectoryWindows, idx) -> WindowBatch:
    return collate_windows(ds.__getitems__(list(idx)))


# ----------------------------------------------------------------------------- windows
def test_window_batch_shapes_and_types(root: Path):
    ds = TrajectoryWindows(root, history=10, future=30, neighbours=4)
    b = next(iter(ds.dataloader(batch_size=64, shuffle=True, seed=1)))
    assert isinstance(b, WindowBatch) and b.batch_size == 64
    C = len(STATE_FEATURES)
    shapes = {
        "history": (64, 10, C), "history_valid": (64, 10), "future": (64, 30, C),
        "future_valid": (64, 30), "neighbours": (64, 4, 10, C), "neighbours_valid": (64, 4, 10),
        "neighbours_mask": (64, 4), "neighbours_agent_id": (64, 4),
        "map_polylines": (64, 8, 16, 2), "map_polylines_valid": (64, 8, 16),
        "obstacles": (64, 4, 4, 2), "obstacles_valid": (64, 4), "origin": (64, 3),
        "alpha": (64,), "neighbours_alpha": (64, 4), "role": (64,), "outcome": (64,),
        "neighbours_outcome": (64, 4), "level": (64,), "episode": (64,), "agent_id": (64,),
        "step": (64,),
    }  # fmt: skip
    for name, shape in shapes.items():
        assert tuple(getattr(b, name).shape) == shape, name
    assert b.history.dtype == torch.float32 and b.history_valid.dtype == torch.bool
    assert b.step.dtype == torch.int64 and len(b.episode_id) == 64
    # the current step (last history step) is valid, and in the agent frame it is the origin
    assert b.history_valid[:, -1].all()
    assert torch.allclose(b.history[:, -1, [X, Y, YAW]], torch.zeros(64, 3), atol=1e-5)
    assert b.to("cpu").history.device.type == "cpu"
    assert [ds.episode_ids[i] for i in b.episode.tolist()] == b.episode_id


def test_windows_enumerate_every_valid_step(root: Path, tables):
    steps = tables["steps"]
    n_valid = steps["valid"].sum()
    ds = TrajectoryWindows(root, history=10, future=30)
    assert len(ds) == n_valid
    # stride 3: every third step of each run of valid steps, counted independently
    runs = (
        steps.sort("episode_id", "agent_id", "step")
        .with_columns(
            run=(pl.col("valid") != pl.col("valid").shift(1).fill_null(False))
            .cum_sum()
            .over("episode_id", "agent_id")
        )  # fmt: skip
        .filter(pl.col("valid"))
        .group_by("episode_id", "agent_id", "run")
        .len()
    )
    ds3 = TrajectoryWindows(root, history=10, future=30, stride=3)
    assert len(ds3) == int(((runs["len"] + 2) // 3).sum())
    full = TrajectoryWindows(root, history=5, future=8, full_future=True)
    b = _batch(full, range(len(full)))
    assert b.future_valid.all() and 0 < len(full) < n_valid


def test_window_values_match_the_table(root: Path, tables):
    steps = tables["steps"]
    world = TrajectoryWindows(root, history=6, future=12, frame="world")
    agent = TrajectoryWindows(root, history=6, future=12, frame="agent")
    rng = np.random.default_rng(0)
    idx = rng.choice(len(world), 40, replace=False)
    bw, ba = _batch(world, idx), _batch(agent, idx)
    for j, i in enumerate(idx):
        eid, a, t = world.window_info(int(i))
        assert (bw.episode_id[j], int(bw.agent_id[j]), int(bw.step[j])) == (eid, a, t)
        for k, dt in enumerate(range(-5, 13)):
            r = _row(steps, eid, t + dt, a)
            hist = k < 6
            val = (bw.history if hist else bw.future)[j, k if hist else k - 6]
            ok = (bw.history_valid if hist else bw.future_valid)[j, k if hist else k - 6]
            if r is None or not r["valid"]:
                assert not ok and torch.all(val == 0)  # masked, zeroed, not dropped
            else:
                assert ok
                want = torch.tensor([r[c] for c in STATE_FEATURES])
                assert torch.allclose(val, want, atol=1e-5)
    # agent frame = world frame translated and rotated by the origin pose
    x0, y0, yaw0 = bw.origin[:, 0, None], bw.origin[:, 1, None], bw.origin[:, 2, None]
    c, s = torch.cos(yaw0), torch.sin(yaw0)
    dx, dy = bw.future[..., X] - x0, bw.future[..., Y] - y0
    ok = bw.future_valid
    assert torch.allclose((c * dx + s * dy)[ok], ba.future[..., X][ok], atol=1e-3)
    assert torch.allclose((-s * dx + c * dy)[ok], ba.future[..., Y][ok], atol=1e-3)
    assert torch.allclose(ba.future[..., SPEED], bw.future[..., SPEED])
    v_w = torch.hypot(bw.future[..., VX], bw.future[..., VY])
    assert torch.allclose(v_w, torch.hypot(ba.future[..., VX], ba.future[..., VY]), atol=1e-4)
    dyaw = torch.remainder(bw.future[..., YAW] - yaw0 - ba.future[..., YAW] + np.pi, 2 * np.pi)
    assert torch.allclose(dyaw[ok], torch.full_like(dyaw[ok], np.pi), atol=1e-4)


def test_history_before_the_episode_is_masked(root: Path):
    ds = TrajectoryWindows(root, history=10, future=5)
    b = _batch(ds, range(len(ds)))
    early = b.step < 9
    assert early.any()
    for j in torch.nonzero(early).flatten().tolist():
        t = int(b.step[j])
        assert not b.history_valid[j, : 9 - t].any()
        assert torch.all(b.history[j, : 9 - t] == 0)


def test_neighbours_labels_and_order(root: Path, tables):
    ds = TrajectoryWindows(root, history=4, future=4, neighbours=4, frame="world")
    b = _batch(ds, range(len(ds)))
    agents, steps = tables["agents"], tables["steps"]
    n_agents = dict(agents.filter("present").group_by("episode_id").len().iter_rows())
    want = torch.tensor([n_agents[e] - 1 for e in b.episode_id])
    assert torch.equal(b.neighbours_mask.sum(1), want)
    assert {1, 3} <= set(want.tolist())  # level 3: 1 neighbour, level 1: 3
    empty = ~b.neighbours_mask
    assert torch.all(b.neighbours_agent_id[empty] == -1)
    assert torch.isnan(b.neighbours_alpha[empty]).all()
    assert torch.all(b.neighbours[empty] == 0) and not b.neighbours_valid[empty].any()
    alpha = {(e, a): v for e, a, v in agents.select("episode_id", "agent_id", "alpha").iter_rows()}
    outcome = {(e, a): v for e, a, v in agents.select("episode_id", "agent_id", "outcome").rows()}
    rng = np.random.default_rng(1)
    for j in rng.choice(len(ds), 60, replace=False).tolist():
        eid, a, t = b.episode_id[j], int(b.agent_id[j]), int(b.step[j])
        want_alpha = alpha[(eid, a)]
        got = float(b.alpha[j])
        assert (np.isnan(got) and want_alpha is None) or np.isclose(got, want_alpha)
        assert OUTCOMES[int(b.outcome[j])] == outcome[(eid, a)]
        # nearest first among the cars on the road at t, then the others
        now = steps.filter((pl.col("episode_id") == eid) & (pl.col("step") == t))
        me = now.filter(pl.col("agent_id") == a).row(0, named=True)
        others = now.filter(pl.col("agent_id") != a).with_columns(
            d=((pl.col("x") - me["x"]) ** 2 + (pl.col("y") - me["y"]) ** 2).sqrt()
        )
        key = others.with_columns(k=pl.when("valid").then("d").otherwise(1e6 + pl.col("agent_id")))
        order = key.sort("k", "agent_id")["agent_id"].to_list()
        got_ids = b.neighbours_agent_id[j][b.neighbours_mask[j]].tolist()
        assert got_ids == order[:4]
        for k, o in enumerate(got_ids):
            na = alpha[(eid, o)]
            assert (na is None and torch.isnan(b.neighbours_alpha[j, k])) or np.isclose(
                float(b.neighbours_alpha[j, k]), na
            )
            assert OUTCOMES[int(b.neighbours_outcome[j, k])] == outcome[(eid, o)]
            cur = b.neighbours_valid[j, k, -1]
            r = others.filter(pl.col("agent_id") == o).row(0, named=True)
            assert bool(cur) == r["valid"]
            if cur:
                assert np.isclose(float(b.neighbours[j, k, -1, X]), r["x"], atol=1e-5)


def test_map_features_are_the_nearest_and_in_frame(root: Path, tables):
    world = TrajectoryWindows(root, history=2, future=2, frame="world", map_radius=40.0)
    agent = TrajectoryWindows(root, history=2, future=2, frame="agent", map_radius=40.0)
    idx = np.arange(0, len(world), 97)
    bw, ba = _batch(world, idx), _batch(agent, idx)
    assert bw.obstacles_valid.any() and bw.map_polylines_valid.any()
    maps = tables["maps"]
    for j in range(len(idx)):
        eid = bw.episode_id[j]
        boxes = maps.filter((pl.col("episode_id") == eid) & (pl.col("kind") == "obstacle"))
        corners = [np.stack([xs, ys], 1) for xs, ys in boxes.select("xs", "ys").rows()]
        x0, y0 = bw.origin[j, :2].numpy()
        near = [c for c in corners if np.hypot(*(c.mean(0) - (x0, y0))) <= 40.0]
        got = bw.obstacles[j][bw.obstacles_valid[j]].numpy()
        assert len(got) == min(len(near), 4)
        for g in got:
            assert any(np.allclose(g, c, atol=1e-5) for c in near)
        edges = maps.filter((pl.col("episode_id") == eid) & (pl.col("kind") == "road_edge"))
        edge_pts = np.concatenate([np.stack([xs, ys], 1) for xs, ys in edges["xs", "ys"].rows()])
        pts = bw.map_polylines[j][bw.map_polylines_valid[j]].numpy()
        gap = np.hypot(*(pts[:, None, :] - edge_pts[None, :, :]).transpose(2, 0, 1)).min(1)
        assert len(pts) and gap.max() < 1e-4  # every valid point is a road-edge point
    # the agent-frame map is the world-frame map in the agent's frame
    x0, y0, yaw0 = (bw.origin[:, i, None, None] for i in range(3))
    c, s = torch.cos(yaw0), torch.sin(yaw0)
    dx, dy = bw.obstacles[..., 0] - x0, bw.obstacles[..., 1] - y0
    ok = bw.obstacles_valid[..., None].expand_as(dx)
    assert torch.equal(bw.obstacles_valid, ba.obstacles_valid)
    assert torch.allclose((c * dx + s * dy)[ok], ba.obstacles[..., 0][ok], atol=1e-3)
    assert torch.allclose((c * dy - s * dx)[ok], ba.obstacles[..., 1][ok], atol=1e-3)


def test_dataloader_two_workers_reads_each_window_once(root: Path):
    ds = TrajectoryWindows(root, history=10, future=30, cache_shards=2)
    loader = ds.dataloader(batch_size=256, shuffle=True, seed=3, num_workers=2)
    loader.batch_sampler.set_epoch(1)
    seen = []
    for b in loader:
        seen += list(zip(b.episode_id, b.agent_id.tolist(), b.step.tolist(), strict=True))
        # batches come through shared memory: whatever is masked is zero all the same
        for x, ok in ((b.history, b.history_valid), (b.future, b.future_valid),
                      (b.neighbours, b.neighbours_valid), (b.obstacles, b.obstacles_valid),
                      (b.map_polylines, b.map_polylines_valid)):  # fmt: skip
            assert torch.all(x[~ok] == 0)
        assert torch.all(b.neighbours_agent_id[~b.neighbours_mask] == -1)
    assert len(seen) == len(ds) == len(set(seen))
    # torch's default collate works too (dicts), via the same batched fetch
    d = next(iter(DataLoader(ds, batch_size=8)))
    assert d["history"].shape == (8, 10, len(STATE_FEATURES)) and len(d["episode_id"]) == 8
    assert len(ds._cache._items) <= 2  # bounded per process


def test_worker_sharing_strategy_is_the_workers_only(root: Path):
    """The default ``sharing="file_system"`` is set in the workers (the batches are the same
    as with torch's default), never in the reading process; a user's worker_init_fn still
    runs; an unknown strategy is refused."""
    ds = TrajectoryWindows(root, history=10, future=30)
    before = torch.multiprocessing.get_sharing_strategy()
    called = torch.multiprocessing.Manager().list()

    def batches(**kw):
        loader = ds.dataloader(batch_size=128, shuffle=True, seed=5, num_workers=2, **kw)
        return [(b.episode_id, b.history.clone(), b.neighbours.clone()) for b in loader]

    a = batches(worker_init_fn=called.append)
    b = batches(sharing=None)
    assert sorted(called) == [0, 1]
    assert torch.multiprocessing.get_sharing_strategy() == before
    assert len(a) == len(b) > 1
    for (ia, ha, na), (ib, hb, nb) in zip(a, b, strict=True):
        assert ia == ib and torch.equal(ha, hb) and torch.equal(na, nb)
    with pytest.raises(ValueError, match="sharing: unknown strategy 'nope'"):
        ds.dataloader(num_workers=2, sharing="nope")


def test_batch_sampler_is_seeded_and_complete(root: Path):
    ds = TrajectoryWindows(root, history=2, future=2)
    a, b = ds.batch_sampler(100, seed=5), ds.batch_sampler(100, seed=5)
    assert list(a) == list(b)
    a.set_epoch(1)
    first = list(a)
    assert first != list(b)
    flat = np.concatenate(first)
    assert np.array_equal(np.sort(flat), np.arange(len(ds)))
    assert len(first) == len(a) == -(-len(ds) // 100)
    # dealt to 3 worker streams, each on its own shards; complete; drop_last drops one
    three = list(ds.batch_sampler(100, seed=5, num_workers=3, drop_last=True))
    assert len(three) == len(ds) // 100 and all(len(b) == 100 for b in three)
    rest = np.setdiff1d(np.arange(len(ds)), np.concatenate(three))
    assert len(rest) == len(ds) % 100
    s, *_ = ds.locate(np.concatenate(three[:30]))
    shards_of = [set(s[i * 100 : (i + 1) * 100].tolist()) for i in range(30)]
    assert all(not (shards_of[i] & shards_of[i + 1]) for i in range(29))  # other streams
    ordered = list(ds.batch_sampler(100, shuffle=False))
    assert np.array_equal(np.concatenate(ordered), np.arange(len(ds)))


def test_window_batches_pickle_as_one_buffer(root: Path):
    ds = TrajectoryWindows(root, history=3, future=3)
    b = _batch(ds, range(0, 40))
    blob = pickle.dumps(b)
    back = pickle.loads(blob)
    assert back.episode_id == b.episode_id and torch.equal(back.future, b.future)
    assert len(blob) < 2 * b.history.untyped_storage().nbytes()  # the buffer, once
    b.history = b.history + 1  # a field replaced: pickled as it now is
    assert torch.equal(pickle.loads(pickle.dumps(b)).history, b.history)
    moved = b.to("cpu")
    assert isinstance(moved, WindowBatch) and torch.equal(moved.step, b.step)


# ----------------------------------------------------------------------------- filters
def _episodes_where(tables, expr) -> set[str]:
    return set(tables["episodes"].filter(expr)["episode_id"].to_list())


@pytest.mark.parametrize(
    "where, expr",
    [
        ({"level": 3}, pl.col("level") == 3),
        ({"split": ["test", "val"]}, pl.col("split").is_in(["test", "val"])),
        ({"alpha_left": (0.0, 0.5)}, pl.col("alpha_left") <= 0.5),
        ({"alpha_right": (0.5, None)}, pl.col("alpha_right") >= 0.5),
        ({"alpha": (0.9, 1.0)}, (pl.col("alpha_left") == 1.0) & (pl.col("alpha_right") == 1.0)),
        ({"level": [1], "split": "train", "alpha": 0.0},
         (pl.col("level") == 1) & (pl.col("split") == "train") & (pl.col("alpha_left") == 0.0)
         & (pl.col("alpha_right") == 0.0)),
    ],
)  # fmt: skip
def test_episode_filters(root: Path, tables, where, expr):
    ds = EpisodeDataset(root, where=where)
    want = _episodes_where(tables, expr)
    assert want and set(ds.episode_ids) == want


def test_agent_filters(root: Path, tables):
    ag = tables["agents"].filter("present")
    rarest = ag.drop_nulls("outcome").group_by("outcome").len().sort("len")["outcome"][0]
    for key, col, value in (("outcome", "outcome", rarest), ("policy", "policy", "ippo")):
        want = set(ag.filter(pl.col(col) == value)["episode_id"].to_list())
        ds = TrajectoryWindows(root, history=2, future=2, where={key: value})
        assert want and set(ds.episode_ids) == want
        assert set(_batch(ds, range(len(ds))).episode_id) <= want


def test_filters_prune_files_before_reading(root: Path, monkeypatch):
    opened: list[Path] = []
    real = selection._read

    def spy(path, columns, predicate=None):
        opened.append(Path(path))
        return real(path, columns, predicate)

    for module in (selection, shards):  # every Parquet read goes through _read
        monkeypatch.setattr(module, "_read", spy)
    ds = TrajectoryWindows(root, history=2, future=2, where={"level": 1, "split": "test"})
    _batch(ds, range(len(ds)))
    assert opened and all("level-1" in p.parts and "-test-" in p.name for p in opened)


def test_bad_filters_are_refused(root: Path):
    with pytest.raises(ValueError, match="unknown keys"):
        EpisodeDataset(root, where={"lvl": 1})
    with pytest.raises(ValueError, match="unknown outcomes"):
        EpisodeDataset(root, where={"outcome": "crash"})
    with pytest.raises(ValueError, match="low"):
        EpisodeDataset(root, where={"alpha": (0.8, 0.2)})


# ----------------------------------------------------------------------------- episodes
def test_episode_dataset_items_and_collate(root: Path, tables):
    ds = EpisodeDataset(root)
    manifest = json.loads((root / "manifest.json").read_text())
    assert len(ds) == manifest["counts"]["episodes"] == len(tables["episodes"])
    ep = ds[5]
    row = tables["episodes"].filter(pl.col("episode_id") == ep.episode_id).row(0, named=True)
    assert ep.num_steps == row["num_steps"] and ep.level == row["level"]
    assert int(ep.present.sum()) == row["num_agents"]
    steps = tables["steps"].filter(pl.col("episode_id") == ep.episode_id)
    for r in steps.sample(20, seed=0).iter_rows(named=True):
        want = torch.tensor([r[c] for c in STATE_FEATURES])
        assert torch.allclose(ep.states[r["step"], r["agent_id"]], want)
        assert bool(ep.valid[r["step"], r["agent_id"]]) == r["valid"]
    loader = DataLoader(ds, batch_size=7, shuffle=True, collate_fn=collate_episodes)
    total = 0
    for b in loader:
        assert isinstance(b, Episodes)
        B, T, A, C = b.states.shape
        assert T == int(b.num_steps.max()) and C == len(STATE_FEATURES)
        for i in range(B):
            assert not b.valid[i, int(b.num_steps[i]) :].any()
        total += B
    assert total == len(ds)


# ----------------------------------------------------------------------------- stream
def _manifest_totals(root: Path) -> tuple[set[str], int]:
    doc = json.loads((root / "manifest.json").read_text())
    ids: set[str] = set()
    rows = 0
    for e in doc["files"]:
        if e["path"].startswith("episodes/"):
            ids |= set(pq.read_table(root / e["path"], columns=["episode_id"])[0].to_pylist())
            assert e["episodes"] == e["rows"]
        if e["path"].startswith("steps/"):
            rows += e["rows"]
    assert len(ids) == doc["counts"]["episodes"]
    return ids, rows


def test_step_stream_2_workers_x_2_ranks_read_every_episode_once(root: Path):
    want_ids, want_rows = _manifest_totals(root)
    for epoch in (0, 3):
        owner: dict[str, set[tuple[int, int]]] = {}
        rows: list[tuple[str, int, int]] = []
        for rank in (0, 1):
            stream = StepStream(root, batch_size=500, rank=rank, world_size=2, seed=11)
            stream.set_epoch(epoch)
            loader = DataLoader(stream, batch_size=None, num_workers=2)
            for b in loader:
                assert b.states.shape[1] == len(stream.features) and b.batch_size <= 500
                rows += list(zip(b.episode_id, b.step.tolist(), b.agent_id.tolist(),
                                 strict=True))  # fmt: skip
            for w in (0, 1):
                for _, eps in stream.plan(rank, 2, w, 2):
                    for e in eps:
                        owner.setdefault(stream.episode_ids[e], set()).add((rank, w))
        assert len(rows) == len(set(rows)) == want_rows
        assert {r[0] for r in rows} == want_ids
        assert set(owner) == want_ids and all(len(v) == 1 for v in owner.values())
        assert {c for v in owner.values() for c in v} == {(0, 0), (0, 1), (1, 0), (1, 1)}


def test_step_stream_shuffle_is_seeded_by_epoch(root: Path, tables):
    s = StepStream(root, seed=2, batch_size=10_000)
    p0 = [k for k, _ in s.plan(0, 1)]
    s.set_epoch(1)
    p1 = [k for k, _ in s.plan(0, 1)]
    assert p0 != p1 and sorted(p0) == sorted(p1)
    s2 = StepStream(root, seed=2)
    s2.set_epoch(1)
    assert [k for k, _ in s2.plan(0, 1)] == p1
    only = StepStream(root, valid_only=True, shuffle=False, batch_size=100_000)
    n = sum(b.batch_size for b in only)
    assert n == tables["steps"]["valid"].sum()
    first = next(iter(only))
    assert first.valid.all() and first.states.dtype == torch.float32


# ----------------------------------------------------------------------------- errors
@pytest.fixture()
def clone(root: Path, tmp_path: Path) -> Path:
    out = tmp_path / "copy"
    shutil.copytree(root, out, ignore=shutil.ignore_patterns("population", "mcap"))
    return out


def test_missing_directory_file_and_manifest(tmp_path: Path, clone: Path):
    with pytest.raises(DatasetError, match="no such dataset directory") as err:
        TrajectoryWindows(tmp_path / "nope")
    assert err.value.path == str(tmp_path / "nope")
    gone = clone / "maps" / "level-1" / "part-test-ippo-000.parquet"
    gone.unlink()
    with pytest.raises(DatasetError, match="missing") as err:
        TrajectoryWindows(clone)
    assert err.value.path == str(gone)
    (clone / "manifest.json").unlink()
    with pytest.raises(DatasetError, match="manifest.json: missing"):
        EpisodeDataset(clone)


def test_a_shard_that_fails_its_checksum_is_named(clone: Path):
    bad = clone / "steps" / "level-3" / "part-train-pemn-1.0-0.0-000.parquet"
    data = bytearray(bad.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, other bytes
    bad.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="checksum") as err:
        TrajectoryWindows(clone)
    assert err.value.path == str(bad) and str(bad) in str(err.value)
    # a filter that never reads the shard does not trip on it
    assert len(TrajectoryWindows(clone, where={"level": 1}))


def test_an_unknown_schema_version_is_named(clone: Path):
    path = clone / "agents" / "level-1" / "part-val-ippo-000.parquet"
    table = pq.read_table(path)
    meta = dict(table.schema.metadata) | {VERSION_KEY: b"999"}
    pq.write_table(table.replace_schema_metadata(meta), path)
    doc = json.loads((clone / "manifest.json").read_text())
    for e in doc["files"]:
        if e["path"] == path.relative_to(clone).as_posix():
            e["sha256"], e["bytes"] = sha256_file(path), path.stat().st_size
    (clone / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(DatasetError, match="schema version 999 is not supported") as err:
        StepStream(clone)
    assert err.value.path == str(path)
    doc["schema_version"] = 999
    (clone / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(DatasetError, match="schema version 999") as err:
        EpisodeDataset(clone)
    assert err.value.path.endswith("manifest.json")


def test_a_file_changed_after_opening_is_named(clone: Path):
    ds = TrajectoryWindows(clone, history=2, future=2, where={"level": 3, "split": "test"})
    victim = ds.selection.shards[0].paths["maps"]
    victim.write_bytes(victim.read_bytes() + b"\0")
    with pytest.raises(DatasetError, match="changed on disk") as err:
        ds[0]
    assert err.value.path == str(victim)
