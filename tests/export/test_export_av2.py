"""The AV2 export read back with the real Argoverse 2 readers and held to the dataset's own
tables (read independently, from the files the manifest lists)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from pemn_datagen.export import Window, export_dataset

av2_ser = pytest.importorskip("av2.datasets.motion_forecasting.scenario_serialization")
av2_map = pytest.importorskip("av2.map.map_api")
from av2.datasets.motion_forecasting.data_schema import ObjectType, TrackCategory  # noqa: E402


def _cars(tables) -> dict[tuple[str, int], dict[str, np.ndarray]]:
    """(episode, agent) -> per-step arrays of the steps table, by step."""
    out = {}
    for (eid, aid), df in tables["steps"].sort("step").partition_by(
        ["episode_id", "agent_id"], as_dict=True
    ).items():  # fmt: skip
        assert np.array_equal(df["step"].to_numpy(), np.arange(len(df)))
        out[(eid, aid)] = {c: df[c].to_numpy() for c in ("x", "y", "yaw", "vx", "vy", "valid")}
    return out


def _windows(valid: np.ndarray, w: Window) -> list[int]:
    """Window starts written out plainly: every start s (s = run start + k stride) whose
    L steps are all valid and lie in the valid run."""
    starts, t, T = [], 0, len(valid)
    while t < T:
        if not valid[t]:
            t += 1
            continue
        end = t
        while end < T and valid[end]:
            end += 1
        starts += [s for s in range(t, end, w.step) if s + w.length <= end]
        t = end
    return starts


def _scenario_dirs(out: Path) -> list[Path]:
    return sorted(p.parent for p in out.glob("*/*/scenario_*.parquet"))


def test_every_scenario_loads_and_holds_the_recorded_states(av2_export, tables, short):
    cars = _cars(tables)
    side = pl.read_parquet(av2_export / "tracks.parquet")
    expected = {f"{eid}-a{aid}-t{s}" for (eid, aid), c in cars.items()
                for s in _windows(c["valid"], short)}  # fmt: skip
    dirs = _scenario_dirs(av2_export)
    assert len(expected) > 50 and {d.name for d in dirs} == expected
    assert set(side["scenario_id"]) == expected
    split_of = dict(tables["episodes"].select("episode_id", "split").iter_rows())
    scene_of = dict(tables["episodes"].select("episode_id", "scene_id").iter_rows())
    corners = {(eid, fid): np.column_stack([xs, ys]) for eid, fid, xs, ys in tables["maps"]
               .filter(pl.col("kind") == "obstacle")
               .select("episode_id", "feature_id", "xs", "ys").iter_rows()}  # fmt: skip
    rows = {(r["scenario_id"], r["track_id"]): r for r in side.iter_rows(named=True)}
    L = short.length
    scenes = []
    for d in dirs:
        sid = d.name
        sc = av2_ser.load_argoverse_scenario_parquet(d / f"scenario_{sid}.parquet")
        assert sc.scenario_id == sid
        eid, agent, start = sid.rsplit("-", 2)
        start = int(start[1:])
        assert d.parent.name == split_of[eid]
        assert sc.slice_id == scene_of[eid]  # the counterfactual scene, None for the others
        scenes.append(sc.slice_id)
        assert sc.focal_track_id == agent[1:] and sc.city_name.startswith("pemn-level")
        want_ns = (start + np.arange(L)) * 100_000_000
        assert np.allclose(sc.timestamps_ns, want_ns, rtol=0, atol=1)
        ids = [t.track_id for t in sc.tracks]
        assert len(ids) == len(set(ids)) and {tid for s, tid in rows if s == sid} == set(ids)
        for tr in sc.tracks:
            row = rows[(sid, tr.track_id)]
            ts = np.array([s.timestep for s in tr.object_states])
            assert [s.observed for s in tr.object_states] == (ts < short.history).tolist()
            xy = np.array([s.position for s in tr.object_states])
            if tr.object_type == ObjectType.STATIC:
                assert tr.category == TrackCategory.UNSCORED_TRACK
                assert np.array_equal(ts, np.arange(L))
                box = corners[(eid, int(tr.track_id.split("-")[1]))]
                assert np.allclose(xy, box.mean(0), atol=1e-4)
                continue
            assert tr.object_type == ObjectType.VEHICLE
            c = cars[(eid, row["agent_id"])]
            steps = start + ts
            assert c["valid"][steps].all()
            on_road = np.flatnonzero(c["valid"][start : start + L])
            assert np.array_equal(ts, on_road)  # every step on the road, and only those
            assert np.array_equal(xy[:, 0], c["x"][steps].astype(np.float64))
            assert np.array_equal(xy[:, 1], c["y"][steps].astype(np.float64))
            heading = np.array([s.heading for s in tr.object_states])
            assert np.array_equal(heading, c["yaw"][steps].astype(np.float64))
            v = np.array([s.velocity for s in tr.object_states])
            assert np.array_equal(v[:, 0], c["vx"][steps].astype(np.float64))
            assert np.array_equal(v[:, 1], c["vy"][steps].astype(np.float64))
            if tr.track_id == sc.focal_track_id:
                assert tr.category == TrackCategory.FOCAL_TRACK and len(ts) == L
            else:
                full = len(ts) == L
                want = TrackCategory.SCORED_TRACK if full else TrackCategory.UNSCORED_TRACK
                assert tr.category == want
    assert None in scenes and {"L1-test-s000000", "L3-test-s000000"} <= set(scenes)


def test_an_oncoming_car_on_the_road_is_the_av(av2_export, tables, short):
    """Every scenario whose history has another car on the road names one of them AV,
    preferring one on the road at the current step."""
    cars = _cars(tables)
    side = pl.read_parquet(av2_export / "tracks.parquet").filter(pl.col("kind") == "car")
    n_av = 0
    for (sid,), df in side.partition_by("scenario_id", as_dict=True).items():
        focal = df.filter(pl.col("focal")).row(0, named=True)
        start, eid = focal["start_step"], focal["episode_id"]
        hist = slice(start, start + short.history)
        now = start + short.history - 1
        others = [r for r in df.iter_rows(named=True) if not r["focal"]]
        in_hist = [r for r in others if cars[(eid, r["agent_id"])]["valid"][hist].any()]
        named = [r for r in others if r["track_id"] == "AV"]
        assert len(named) == (1 if in_hist else 0), sid
        if named:
            n_av += 1
            if any(cars[(eid, r["agent_id"])]["valid"][now] for r in in_hist):
                assert cars[(eid, named[0]["agent_id"])]["valid"][now]
    assert n_av > 0


def _chain(lanes: dict, first: int) -> list:
    out, lid = [], first
    while True:
        out.append(lanes[lid])
        if not lanes[lid].successors:
            return out
        lid = lanes[lid].successors[0]


def _joined(polylines: list[np.ndarray]) -> np.ndarray:
    """Pieces that share their end points, joined into one polyline (x, y)."""
    return np.concatenate([polylines[0][:, :2], *(p[1:, :2] for p in polylines[1:])])


def test_the_map_has_a_lane_each_way_between_centre_line_and_edge(av2_export, tables):
    roads = {}
    for eid, kind, fid, xs, ys in tables["maps"].select(
        "episode_id", "kind", "feature_id", "xs", "ys").iter_rows():  # fmt: skip
        roads[(eid, kind, fid)] = np.column_stack([xs, ys]).astype(np.float32)
    seen = set()
    for d in _scenario_dirs(av2_export):
        eid = d.name.rsplit("-", 2)[0]
        if eid in seen:
            continue
        seen.add(eid)
        m = av2_map.ArgoverseStaticMap.from_json(d / f"log_map_archive_{d.name}.json")
        lanes = m.vector_lane_segments
        starts = [lid for lid, ls in lanes.items() if not ls.predecessors]
        assert len(starts) == 2
        centre = roads[(eid, "centerline", 0)]
        left, right = roads[(eid, "road_edge", 0)], roads[(eid, "road_edge", 1)]
        for first in starts:
            chain = _chain(lanes, first)
            assert len(chain) == len(lanes) // 2
            lb = _joined([ls.left_lane_boundary.xyz for ls in chain]).astype(np.float32)
            rb = _joined([ls.right_lane_boundary.xyz for ls in chain]).astype(np.float32)
            forward = np.array_equal(lb, centre)
            assert forward or np.array_equal(lb, centre[::-1])
            assert np.array_equal(rb, right if forward else left[::-1])
            for ls in chain:
                seg = np.diff(ls.left_lane_boundary.xyz[:, :2], axis=0)
                assert np.hypot(*seg.T).sum() <= 30.0 + np.hypot(*seg.T).max() + 1e-6
                mid = m.get_lane_segment_centerline(ls.id)[:, :2]
                gap = (ls.left_lane_boundary.xyz[0, :2] + ls.right_lane_boundary.xyz[0, :2]) / 2
                assert np.allclose(mid[0], gap, atol=1e-4)
        (area,) = m.get_scenario_vector_drivable_areas()
        ring = area.xyz[:-1, :2].astype(np.float32)  # the reader closes the ring
        assert np.array_equal(ring, np.concatenate([left, right[::-1]]))
    assert len(seen) > 10


def test_the_sidecar_carries_personality_outcome_and_the_yielder(av2_export, tables):
    side = pl.read_parquet(av2_export / "tracks.parquet")
    assert side.select("scenario_id", "track_id").is_unique().all()
    assert (side.group_by("scenario_id").agg(pl.col("focal").sum())["focal"] == 1).all()
    agents = {(r["episode_id"], r["agent_id"]): r for r in tables["agents"].iter_rows(named=True)}
    yielder = dict(tables["episodes"].select("episode_id", "yielder").iter_rows())
    scene_of = dict(tables["episodes"].select("episode_id", "scene_id").iter_rows())
    assert [scene_of[e] for e in side["episode_id"]] == side["scene_id"].to_list()
    assert 0 < side["scene_id"].null_count() < len(side)
    cars = side.filter(pl.col("kind") == "car")
    for r in cars.iter_rows(named=True):
        a = agents[(r["episode_id"], r["agent_id"])]
        for k in ("alpha", "beta", "policy", "role", "outcome", "outcome_step", "checkpoint"):
            assert r[k] == a[k], (k, r, a)
        y = yielder[r["episode_id"]]
        assert r["yielded"] == (None if y is None else r["agent_id"] == y)
    assert cars["alpha"].null_count() < len(cars)  # (the smoke cars never yield: see below)
    for d in _scenario_dirs(av2_export)[:40]:
        df = pl.read_parquet(d / f"scenario_{d.name}.parquet")
        focal = side.filter((pl.col("scenario_id") == d.name) & pl.col("focal"))
        assert df["focal_track_id"][0] == focal["track_id"][0]


def test_the_default_window_is_av2s(built, tmp_path, tables):
    w = Window()
    assert (w.history, w.future, w.length, w.step) == (50, 60, 110, 110)
    valid = np.r_[np.zeros(5, bool), np.ones(250, bool), np.zeros(3, bool), np.ones(120, bool)]
    assert w.starts(valid) == [5, 115, 258] == _windows(valid, w)
    assert Window(stride=50).starts(valid) == [5, 55, 105, 258]
    out = tmp_path / "av2"
    export_dataset(built, "av2", out)
    cars = _cars(tables)
    expected = {f"{e}-a{a}-t{s}" for (e, a), c in cars.items() for s in _windows(c["valid"], w)}
    assert {d.name for d in _scenario_dirs(out)} == expected
    for d in _scenario_dirs(out):
        df = pl.read_parquet(d / f"scenario_{d.name}.parquet")
        assert set(df["num_timestamps"]) == {110}
        focal = df.filter(pl.col("track_id") == pl.col("focal_track_id"))
        assert focal["timestep"].to_list() == list(range(110))
        assert focal["observed"].sum() == 50


def test_the_yielder_is_marked_and_every_car_is_focal_in_turn(toy_scene):
    from pemn_datagen.export import Av2Format

    items = Av2Format(Window(history=4, future=6)).items(toy_scene)
    # car 0 on the road for steps 0..29, car 1 from step 5 on: windows of 10 steps
    assert [i.scenario_id for i in items] == [
        f"toy-a0-t{s}" for s in (0, 10, 20)] + [f"toy-a1-t{s}" for s in (5, 15)]  # fmt: skip
    for it in items:
        cars = {r["agent_id"]: r for r in it.tracks if r["kind"] == "car"}
        assert cars[1]["yielded"] is True and cars[0]["yielded"] is False
        assert cars[0]["alpha"] == pytest.approx(0.2) and cars[1]["alpha"] is None
        focal = [r for r in it.tracks if r["focal"]]
        tail = f"a{focal[0]['agent_id']}-t{focal[0]['start_step']}"
        assert len(focal) == 1 and it.scenario_id.endswith(tail)


def test_a_counterfactual_scenario_carries_its_scene_as_the_slice_id(toy_scene, tmp_path):
    from pemn_datagen.export import Av2Format

    fmt = Av2Format(Window(history=4, future=6))
    ordinary = fmt.items(toy_scene)[0]
    scene = dataclasses.replace(toy_scene, scene_id="L1-test-s000003")
    (item, *_) = fmt.items(scene)
    assert {r["scene_id"] for r in item.tracks} == {"L1-test-s000003"}
    assert {r["scene_id"] for r in ordinary.tracks} == {None}
    for it, want in ((item, "L1-test-s000003"), (ordinary, None)):
        dest = tmp_path / it.scenario_id
        it.write(dest)
        path = dest / f"scenario_{it.scenario_id}.parquet"
        assert av2_ser.load_argoverse_scenario_parquet(path).slice_id == want
        # AV2's columns, with its optional slice_id only where there is a scene
        names = pl.read_parquet_schema(path)
        assert ("slice_id" in names) == (want is not None)
