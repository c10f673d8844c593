"""The dataset tables: contract columns and types, units, rows, order, Parquet files."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pemn_datagen.data import tables as T
from pemn_datagen.data.record import EpisodeBatch, record
from pemn_datagen.data.schema import PARTITION_COLUMNS, SCHEMA_VERSION, TABLES, DatasetError
from pemn_datagen.data.tables import batch_tables, read_table, write_parquet
from pemn_datagen.sim import codes
from pemn_datagen.sim.rollout import held_out_maps, solo
from pemn_datagen.sim.rule import RuleDriver

S, I32, I64, F32, B = pa.string(), pa.int32(), pa.int64(), pa.float32(), pa.bool_()
# the public column contract of DESIGN.md ("Datasets"), written out independently
CONTRACT = {
    "steps": {
        "episode_id": S, "level": I32, "split": S, "step": I32, "agent_id": I32, "policy": S,
        "t": F32,
        "x": F32, "y": F32, "yaw": F32, "speed": F32, "vx": F32, "vy": F32, "accel": F32,
        "yaw_rate": F32, "length": F32, "width": F32, "accel_cmd": F32, "steer_cmd": F32,
        "s": F32, "d": F32, "collided": B, "offroad": B, "valid": B,
    },
    "agents": {
        "episode_id": S, "level": I32, "agent_id": I32, "role": S, "alpha": F32, "beta": F32,
        "policy": S,
        "outcome": S, "outcome_step": I32,
        "checkpoint": S, "present": B, "collision_with": S, "split": S,
    },
    "episodes": {
        "episode_id": S, "level": I32, "split": S, "map_seed": I64, "num_agents": I32,
        "num_steps": I32, "collision": B, "first_collision_step": I32,
        "policy_left": S, "policy_right": S, "alpha_left": F32, "alpha_right": F32,
        "outcome_left": S, "outcome_right": S, "min_distance_m": F32, "min_ttc_s": F32,
        "pass_step": I32, "time_to_pass_s": F32, "yielder": I32, "yield_step": I32,
        "yield_s": F32, "yield_x": F32, "yield_y": F32, "geometry": S,
    },
    "maps": {
        "episode_id": S, "level": I32, "split": S, "kind": S, "feature_id": I32,
        "xs": pa.list_(F32), "ys": pa.list_(F32),
    },
}  # fmt: skip
UNITS = {
    "steps": {
        "t": "s", "x": "m", "y": "m", "yaw": "rad", "speed": "m/s", "vx": "m/s", "vy": "m/s",
        "accel": "m/s^2", "yaw_rate": "rad/s", "length": "m", "width": "m",
        "accel_cmd": "m/s^2", "steer_cmd": "rad", "s": "m", "d": "m",
    },
    "episodes": {"min_distance_m": "m", "min_ttc_s": "s", "time_to_pass_s": "s", "yield_s": "m"},
    "maps": {"xs": "m", "ys": "m"},
}  # fmt: skip
OUTCOME_STRINGS = {"goal", "collision", "offroad", "deadlock", "timeout"}


def _ids(prefix: str, n: int) -> list[str]:
    return [f"{prefix}-{i:07d}" for i in range(n)]


@pytest.fixture(scope="module")
def batch(smoke) -> EpisodeBatch:
    """Rule drivers on 6 level-1 maps, the last two solo (left car absent); the left
    slot has a personality, the right none."""
    maps = held_out_maps(smoke, 1, 6, split="train")
    maps = maps[:4] + solo(maps[4:], "right")
    alphas = np.array([[0.25, np.nan]], np.float32)
    return record(
        smoke, 1, "train", maps, RuleDriver(), alphas, ["rule", "rule"], ["ck-7", ""],
        _ids("L1-train", 6), threads=1,
    )  # fmt: skip


@pytest.fixture(scope="module")
def crash(smoke) -> EpisodeBatch:
    """Both cars on the centreline driving flat out at each other, obstacles moved away."""

    def head_on(m):
        spawn = m.spawn.copy()
        spawn[:, 1] = 0.0
        obstacles = m.obstacles.copy()
        obstacles[:, 1] += 500.0
        return dataclasses.replace(m, spawn=spawn, obstacles=obstacles)

    maps = [head_on(m) for m in held_out_maps(smoke, 1, 2, split="train")]

    def full_ahead(eng):
        return np.zeros((eng.num_envs, eng.num_agents, 2), np.float32) + [[1.0, 0.0]]

    return record(
        smoke, 1, "train", maps, full_ahead, np.nan, ["replay"] * 2, [""] * 2,
        _ids("L1-crash", 2), threads=1,
    )  # fmt: skip


@pytest.fixture(scope="module")
def tabs(batch) -> dict[str, pa.Table]:
    return batch_tables(batch)


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_contract_columns_and_types(tabs):
    for name, cols in CONTRACT.items():
        schema = TABLES[name]
        for col, typ in cols.items():
            assert col in schema.names, f"{name}.{col} missing"
            assert schema.field(col).type == typ, f"{name}.{col}: {schema.field(col).type}"
        assert tabs[name].schema.equals(schema, check_metadata=True)
    for name, keys in PARTITION_COLUMNS.items():  # in the files, one type in every table
        assert {TABLES[name].field(k).type for k in keys} <= {I32, S}, name
        assert TABLES[name].field("level").type == I32 and TABLES[name].field("split").type == S
    pair = TABLES["episodes"].field("collision_pairs").type
    assert pa.types.is_list(pair) and pair.value_type.names == ["a", "b", "step"]


def test_partition_keys_on_every_row(tabs, batch):
    """level, split and each car's policy are stored on every row, with the batch's values."""
    for name, table in tabs.items():
        assert set(table["level"].to_pylist()) == {batch.level}, name
        assert set(table["split"].to_pylist()) == {batch.split}, name
    for name in ("steps", "agents"):
        t = tabs[name]
        want = [batch.policy[a] for a in t["agent_id"].to_pylist()]
        assert t["policy"].to_pylist() == want, name


def test_units_and_version_metadata():
    for name, schema in TABLES.items():
        meta = schema.metadata
        assert meta[b"pemn_datagen.schema_version"] == str(SCHEMA_VERSION).encode()
        assert meta[b"pemn_datagen.table"] == name.encode()
        for f in schema:
            assert f.metadata is not None and b"unit" in f.metadata, f"{name}.{f.name}"
            assert f.metadata[b"description"].strip(), f"{name}.{f.name}"
        for col, unit in UNITS.get(name, {}).items():
            assert schema.field(col).metadata[b"unit"] == unit.encode(), f"{name}.{col}"


def test_row_counts(batch, tabs):
    E, A = batch.present.shape
    assert batch.present[4:].sum() == 2 and batch.present[:4].all()
    assert tabs["steps"].num_rows == int((batch.num_steps[:, None] * batch.present).sum())
    assert tabs["agents"].num_rows == E * A
    assert tabs["episodes"].num_rows == E
    n_obs = sum(len(m.obstacles) for m in batch.maps)
    assert tabs["maps"].num_rows == 3 * E + n_obs
    steps = tabs["steps"]
    # absent agents have no step rows; every (episode, step < num_steps, present agent) does
    for e, eid in enumerate(batch.episode_id):
        mine = steps.filter(pa.compute.equal(steps["episode_id"], eid))
        agents = set(mine["agent_id"].to_pylist())
        assert agents == set(np.flatnonzero(batch.present[e]).tolist())
        assert mine.num_rows == batch.num_steps[e] * len(agents)
    assert int(np.sum(steps["valid"].to_numpy())) == batch.agent_steps()


def test_steps_ordered_and_values(batch, tabs):
    st = tabs["steps"]
    e = np.array([batch.episode_id.index(i) for i in st["episode_id"].to_pylist()])
    t, a = st["step"].to_numpy(), st["agent_id"].to_numpy()
    key = (e * 10_000 + t) * 100 + a
    assert np.all(np.diff(key) > 0)  # strictly increasing: ordered, no duplicates
    for c in ("x", "y", "yaw", "speed", "accel_cmd", "s", "d"):
        np.testing.assert_array_equal(st[c].to_numpy(), batch.steps[c][e, t, a])
    np.testing.assert_array_equal(st["valid"].to_numpy(), batch.steps["valid"][e, t, a])
    np.testing.assert_allclose(st["t"].to_numpy(), t * batch.dt, rtol=1e-6)


def test_agent_and_episode_labels(batch, tabs):
    ag = tabs["agents"].to_pylist()
    left = [r for r in ag if r["role"] == "left"]
    right = [r for r in ag if r["role"] == "right"]
    assert all(r["alpha"] == pytest.approx(0.25) and r["beta"] == pytest.approx(0.75) for r in left)
    assert all(r["alpha"] is None and r["beta"] is None for r in right)
    assert {r["checkpoint"] for r in left} == {"ck-7"} and {r["checkpoint"] for r in right} == {
        None
    }
    for r in ag:
        if r["present"]:
            assert r["outcome"] in OUTCOME_STRINGS and r["outcome_step"] >= 0
        else:
            assert r["outcome"] is None and r["outcome_step"] is None
    ep = tabs["episodes"].to_pylist()
    for e, r in enumerate(ep):
        assert r["num_steps"] == batch.num_steps[e] and r["map_seed"] == batch.map_seed[e]
        assert r["road_length_m"] == pytest.approx(batch.maps[e].params["length_m"])
        assert r["num_obstacles"] == batch.maps[e].params["num_obstacles"]
        assert r["collision"] is False and r["first_collision_step"] is None
        ps = int(batch.labels["pass_step"][e])
        if ps < 0:
            assert r["pass_step"] is None and r["time_to_pass_s"] is None
        else:
            assert r["time_to_pass_s"] == pytest.approx(ps * batch.dt)
        if batch.labels["yielder"][e] < 0:
            assert r["yielder"] is None and r["yield_step"] is None and r["yield_x"] is None
        else:
            assert r["yield_x"] == pytest.approx(float(batch.labels["yield_x"][e]))
    solo_rows = ep[4:]
    assert all(r["solo"] and r["num_agents"] == 1 for r in solo_rows)
    assert all(r["outcome_left"] is None and r["policy_left"] is None for r in solo_rows)
    assert all(r["min_distance_m"] is None and r["pass_step"] is None for r in solo_rows)
    assert all(r["alpha_left"] == pytest.approx(0.25) and r["alpha_right"] is None for r in ep[:4])


def test_maps_table(batch, tabs):
    m0 = batch.maps[0]
    rows = [r for r in tabs["maps"].to_pylist() if r["episode_id"] == batch.episode_id[0]]
    assert [r["kind"] for r in rows[:3]] == ["road_edge", "road_edge", "centerline"]
    np.testing.assert_allclose(rows[2]["xs"], m0.centerline[:, 0], rtol=1e-6)
    obs = [r for r in rows if r["kind"] == "obstacle"]
    assert len(obs) == len(m0.obstacles) and all(len(r["xs"]) == 4 for r in obs)
    np.testing.assert_allclose(obs[0]["ys"], m0.obstacle_corners()[0][:, 1], rtol=1e-6)


def test_collision_episode(crash):
    assert (crash.outcome == codes.COLLISION).all()
    tb = batch_tables(crash)
    for e, r in enumerate(tb["episodes"].to_pylist()):
        step = int(crash.outcome_step[e].min())
        assert r["collision"] is True and r["first_collision_step"] == step
        assert r["collision_pairs"] == [{"a": 0, "b": 1, "step": step}]
        assert r["outcome_left"] == "collision" and r["outcome_right"] == "collision"
    ag = tb["agents"].to_pylist()
    assert {r["collision_with"] for r in ag} == {"car"}
    assert {r["outcome"] for r in ag} == {"collision"}
    st = tb["steps"]
    hit = st.filter(st["collided"])
    assert hit.num_rows >= 2
    assert set(hit["step"].to_pylist()) <= {int(s) for s in crash.outcome_step.reshape(-1)}


def test_round_trip(tabs, tmp_path):
    for name, table in tabs.items():
        p = tmp_path / name / "level-1" / "part-0.parquet"
        p.parent.mkdir(parents=True)
        assert write_parquet(table, p) == p
        back = read_table(p, table=name)
        assert back.equals(table)
        assert back.schema.equals(TABLES[name], check_metadata=True)
        assert back.schema.field("level").type == I32  # the partition keys, in every table
        assert back.schema.field("split").type == S
        assert read_table(p, columns=["episode_id"]).num_rows == table.num_rows
    assert [q.name for q in tmp_path.rglob("*") if q.is_file()] == ["part-0.parquet"] * 4


def test_parquet_layout(tabs, tmp_path):
    p = tmp_path / "steps.parquet"
    write_parquet(tabs["steps"], p, row_group_rows=1000)
    md = pq.ParquetFile(p).metadata
    assert md.num_row_groups == -(-tabs["steps"].num_rows // 1000)
    cols = {md.row_group(0).column(i).path_in_schema: i for i in range(md.num_columns)}
    x = md.row_group(0).column(cols["x"])
    assert x.compression == "ZSTD" and x.statistics is not None and x.statistics.has_min_max
    eid = md.row_group(0).column(cols["episode_id"])
    assert any("DICTIONARY" in enc for enc in eid.encodings)
    # T.LAYOUT: float32 columns byte-stream-split, int32 columns delta-packed
    assert "BYTE_STREAM_SPLIT" in x.encodings
    assert "DELTA_BINARY_PACKED" in md.row_group(0).column(cols["step"]).encodings
    assert not any("DICTIONARY" in e for e in md.row_group(0).column(cols["step"]).encodings)
    assert pl.read_parquet(p).equals(pl.from_arrow(tabs["steps"]))  # polars decodes them


def test_deterministic_bytes(batch, tabs, tmp_path):
    for name, table in tabs.items():
        a, b = tmp_path / f"{name}-a.parquet", tmp_path / f"{name}-b.parquet"
        write_parquet(table, a)
        write_parquet(batch_tables(batch)[name], b)  # rebuilt from the batch
        assert _sha(a) == _sha(b), name
        write_parquet(table, a)  # overwriting gives the same bytes again
        assert _sha(a) == _sha(b), name


def test_write_refuses_foreign_table_and_cleans_up(tabs, tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="not a dataset table"):
        write_parquet(pa.table({"x": [1]}), tmp_path / "x.parquet")
    bad = tabs["agents"].drop_columns(["split"])
    with pytest.raises(ValueError, match="split"):
        write_parquet(bad, tmp_path / "agents.parquet")

    def dies(table, where, **kw):
        Path(where).write_bytes(b"PAR1 half a file")
        raise KeyboardInterrupt

    monkeypatch.setattr(T.pq, "write_table", dies)
    with pytest.raises(KeyboardInterrupt):
        write_parquet(tabs["agents"], tmp_path / "agents.parquet")
    assert list(tmp_path.iterdir()) == []  # neither the target nor a temp file


def test_read_table_refuses_unknown_version(tabs, tmp_path):
    table = tabs["episodes"]
    meta = dict(table.schema.metadata)
    meta[b"pemn_datagen.schema_version"] = b"99"
    p = tmp_path / "future-episodes.parquet"
    pq.write_table(table.replace_schema_metadata(meta), p)
    with pytest.raises(DatasetError, match="future-episodes.parquet") as err:
        read_table(p)
    assert "99" in str(err.value) and err.value.path == str(p)

    p2 = tmp_path / "plain.parquet"
    pq.write_table(pa.table({"x": [1]}), p2)
    with pytest.raises(DatasetError, match="plain.parquet.*schema_version"):
        read_table(p2)

    p3 = tmp_path / "short-agents.parquet"
    short = tabs["agents"].drop_columns(["policy"])
    pq.write_table(short.replace_schema_metadata(tabs["agents"].schema.metadata), p3)
    with pytest.raises(DatasetError, match=r"short-agents.parquet.*missing columns \['policy'\]"):
        read_table(p3)

    p4 = tmp_path / "ok.parquet"
    write_parquet(table, p4)
    with pytest.raises(DatasetError, match="holds the episodes table, expected steps"):
        read_table(p4, table="steps")
    p5 = tmp_path / "garbage.parquet"
    p5.write_bytes(b"not parquet at all")
    with pytest.raises(DatasetError, match="garbage.parquet.*unreadable"):
        read_table(p5)


def test_optional_lidar_column(smoke, tmp_path):
    """generation.lidar: the steps table gains a ``lidar`` column of engine.lidar_rays ranges
    [m] on valid rows (null elsewhere) that passes the schema check when read back."""
    maps = held_out_maps(smoke, 1, 4, split="train")
    b = record(smoke, 1, "train", maps, RuleDriver(), np.nan, ["rule"] * 2, [""] * 2,
               _ids("lidar", 4), threads=1, lidar=True)  # fmt: skip
    steps = batch_tables(b)["steps"]
    assert steps.schema.names[-1] == "lidar"
    valid = steps.column("valid").to_numpy(zero_copy_only=False)
    lidar = steps.column("lidar")
    assert lidar.null_count == int((~valid).sum())
    ranges = np.stack(lidar.filter(pa.array(valid)).to_numpy(zero_copy_only=False))
    assert ranges.shape == (int(valid.sum()), smoke.engine.lidar_rays)
    assert ranges.min() >= 0 and ranges.max() <= smoke.engine.lidar_range_m + 1e-4
    assert (ranges < smoke.engine.lidar_range_m).mean() > 0.3  # rays hit road edges
    path = write_parquet(steps, tmp_path / "steps.parquet")
    back = read_table(path)
    assert back.column("lidar").equals(lidar)
