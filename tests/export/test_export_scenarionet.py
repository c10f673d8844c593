"""The ScenarioNet export, read back from the pickles this test session just wrote, checked
against MetaDrive's documented schema (and MetaDrive's own sanity check where it is
installed) and held to the dataset's tables."""

from __future__ import annotations

import copy
import pickle
from pathlib import Path

import numpy as np
import polars as pl

from pemn_datagen.export.scenarionet import ScenarioNetFormat, scenario
from pemn_datagen.export.scenarionet_check import index_problems, scenario_problems

try:  # MetaDrive is optional; where it is installed, its own check must pass too
    from metadrive.scenario.scenario_description import ScenarioDescription
except ImportError:
    ScenarioDescription = None


def _load(path: Path):
    with open(path, "rb") as f:  # written by this test session's export
        return pickle.load(f)


def _scenarios(out: Path) -> dict[str, dict]:
    return {p.name: _load(p) for p in sorted(out.glob("*/sd_*.pkl"))}


def test_every_scenario_conforms_and_holds_the_recorded_states(scenarionet_export, tables):
    sds = _scenarios(scenarionet_export)
    episodes = tables["episodes"]
    assert len(sds) == len(episodes) > 20
    steps = tables["steps"].sort("episode_id", "agent_id", "step")
    by_car = steps.partition_by(["episode_id", "agent_id"], as_dict=True)
    num_steps = dict(episodes.select("episode_id", "num_steps").iter_rows())
    scene_of = dict(episodes.select("episode_id", "scene_id").iter_rows())
    for name, sd in sds.items():
        assert scenario_problems(sd) == [], name
        if ScenarioDescription is not None:
            ScenarioDescription.sanity_check(sd, check_self_type=True, valid_check=True)
        eid = sd["id"]
        assert name == f"sd_pemn_v{sd['version'][1:]}_{eid}.pkl"
        T = sd["length"]
        assert T == num_steps[eid] == len(sd["metadata"]["ts"])
        assert sd["metadata"]["scene_id"] == scene_of[eid]  # None for an ordinary episode
        cars = [tid for tid, tr in sd["tracks"].items() if tr["type"] == "VEHICLE"]
        assert sd["metadata"]["sdc_id"] in cars
        assert set(sd["metadata"]["tracks_to_predict"]) == set(cars)
        for tid in cars:
            df = by_car[(eid, int(tid))]
            st = sd["tracks"][tid]["state"]
            valid = df["valid"].to_numpy()
            assert np.array_equal(st["valid"], valid)
            for key, col in (("position", "x"), ("position", "y"), ("heading", "yaw"),
                             ("velocity", "vx"), ("velocity", "vy")):  # fmt: skip
                a = st[key]
                if key != "heading":
                    a = a[:, {"x": 0, "y": 1, "vx": 0, "vy": 1}[col]]
                assert np.array_equal(a[valid], df[col].to_numpy()[valid]), (name, tid, col)
                assert not a[~valid].any()
        assert np.array_equal(sd["metadata"]["ts"], by_car[(eid, int(cars[0]))]["t"].to_numpy())
    scenes = [sd["metadata"]["scene_id"] for sd in sds.values()]
    assert None in scenes and {"L1-test-s000000", "L3-test-s000000"} <= set(scenes)


def test_the_tracks_carry_the_personality(scenarionet_export, tables):
    present = tables["agents"].filter(pl.col("present"))
    agents = {(r["episode_id"], str(r["agent_id"])): r for r in present.iter_rows(named=True)}
    side = pl.read_parquet(scenarionet_export / "tracks.parquet")
    seen = 0
    for sd in _scenarios(scenarionet_export).values():
        for tid, tr in sd["tracks"].items():
            md = tr["metadata"]
            if tr["type"] != "VEHICLE":
                assert md["obstacle_id"] == int(tid.split("-")[1])
                continue
            a = agents[(sd["id"], tid)]
            want = None if a["alpha"] is None else float(str(np.float32(a["alpha"])))
            assert md["alpha"] == want and md["policy"] == a["policy"]
            assert md["role"] == a["role"] and md["outcome"] == a["outcome"]
            row = side.filter((pl.col("scenario_id") == sd["id"]) & (pl.col("track_id") == tid))
            assert row["focal"][0] == (tid == sd["metadata"]["sdc_id"])
            assert row["scene_id"][0] == sd["metadata"]["scene_id"]
            seen += md["alpha"] is not None
    assert seen > 0


def test_the_summaries_index_every_scenario(scenarionet_export):
    out = scenarionet_export
    splits = sorted(p.name for p in out.iterdir() if (p / "dataset_summary.pkl").is_file())
    assert splits == ["test", "train", "val"]
    total = 0
    for folder in [out, *(out / s for s in splits)]:
        summary = _load(folder / "dataset_summary.pkl")
        mapping = _load(folder / "dataset_mapping.pkl")
        assert index_problems(folder, summary, mapping) == []
        if folder != out:
            assert set(summary) == {p.name for p in folder.glob("sd_*.pkl")}
            total += len(summary)
            for name, md in summary.items():
                sd = _load(folder / name)
                assert md["scenario_id"] == sd["id"] and md["ts"] == sd["metadata"]["ts"].tolist()
                assert md["scene_id"] == sd["metadata"]["scene_id"]
                assert isinstance(md["number_summary"]["object_types"], tuple)
    assert total == len(_load(out / "dataset_summary.pkl"))


def test_the_check_finds_what_is_wrong(toy_scene):
    sd = scenario(toy_scene)
    assert scenario_problems(sd) == []
    if ScenarioDescription is not None:
        ScenarioDescription.sanity_check(copy.deepcopy(sd), check_self_type=True, valid_check=True)
    cases = {
        "missing keys": lambda d: d.pop("dynamic_map_states"),
        "non-zero where not valid": lambda d: d["tracks"]["1"]["state"]["position"].__setitem__(
            (0, 0), 3.0
        ),  # fmt: skip
        "shape": lambda d: d["tracks"]["0"]["state"].__setitem__("heading", np.zeros(3)),
        "not a native type": lambda d: d["metadata"].__setitem__("dt", np.float32(0.1)),
        "is not a track": lambda d: d["metadata"].__setitem__("sdc_id", "9"),
        "not a MetaDrive object type": lambda d: d["tracks"]["0"].__setitem__("type", "CAR"),
        "needs its centre polyline": lambda d: d["map_features"]["1"].pop("polyline"),
        "unknown feature": lambda d: d["map_features"]["1"]["left_boundaries"][0].__setitem__(
            "boundary_feature_id", "99"
        ),  # fmt: skip
    }
    for what, spoil in cases.items():
        bad = copy.deepcopy(sd)
        spoil(bad)
        problems = scenario_problems(bad)
        assert any(what in p for p in problems), (what, problems)


def test_a_scenario_of_the_toy_episode(toy_scene):
    (item,) = ScenarioNetFormat().items(toy_scene)
    sd = scenario(toy_scene)
    assert item.path == "train/sd_pemn_v{}_toy.pkl".format(sd["version"][1:])
    assert sd["metadata"]["sdc_id"] == "0" and sd["metadata"]["yielder"] == "1"
    lane = sd["map_features"]["1"]
    assert np.allclose(lane["polyline"][:, 1], -1.75) and np.allclose(lane["width"], 1.75)
    back = sd["map_features"]["2"]
    assert np.allclose(back["polyline"][:, 1], 1.75) and back["polyline"][0, 0] == 60
    box = sd["tracks"]["obstacle-0"]["state"]
    assert np.allclose(box["position"][0], [30, -1.5, 0]) and np.allclose(box["length"], 4)
    assert np.allclose(box["width"], 4) and np.allclose(box["heading"], 0)
    rows = {r["track_id"]: r for r in item.tracks}
    assert rows["1"]["yielded"] is True and rows["0"]["focal"] is True
