"""The diversity measurement: its statistics on known inputs, and on a dataset of rule
drivers, whose alpha sets their cruise speed and give-way margin (so it must be told from
their driving far better than chance)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from pemn_datagen.data.diversity import (
    CAR_FEATURES,
    INTERACTION_FEATURES,
    SPEED_FEATURES,
    STEP_FEATURES,
    _others,
    car_features,
    diversity,
    js_divergence,
    learned_vs_rule,
    recoverability,
)
from tests.conftest import build_rule_only


@pytest.fixture(scope="module")
def rule_built(tmp_path_factory) -> Path:
    """The smoke levels with rule drivers only (no training), with the report."""
    return build_rule_only(tmp_path_factory, "{train: 12, val: 0, test: 6}")


def test_js_divergence_bounds():
    p = np.array([1, 2, 3, 0])
    assert js_divergence(p, p) == pytest.approx(0.0, abs=1e-12)
    assert js_divergence(np.array([1, 0]), np.array([0, 1])) == pytest.approx(1.0)
    q = np.array([0, 1, 1, 5])
    assert js_divergence(p, q) == pytest.approx(js_divergence(q, p))
    assert 0 < js_divergence(p, q) < 1
    assert np.isnan(js_divergence(np.zeros(3), p))


def _frame(x: np.ndarray, alpha: np.ndarray) -> pl.DataFrame:
    cols = {c: x[:, i % x.shape[1]] for i, c in enumerate(CAR_FEATURES)}
    return pl.DataFrame({**cols, "alpha": alpha})


def test_recoverability_separable_and_random():
    rng = np.random.default_rng(0)
    alphas = np.repeat([0.0, 0.5, 1.0], 200)
    signal = alphas[:, None] * 10 + rng.normal(0, 0.5, (600, 3))
    split = rng.permutation(600)
    tr, te = split[:400], split[400:]
    r = recoverability(_frame(signal[tr], alphas[tr]), _frame(signal[te], alphas[te]))
    assert r["accuracy"] > 0.98 and r["mae_alpha"] < 0.02
    assert r["chance"] == pytest.approx(1 / 3)
    assert np.asarray(r["confusion"]).sum() == 200
    noise = rng.normal(0, 1, (600, 3))
    r = recoverability(_frame(noise[tr], alphas[tr]), _frame(noise[te], alphas[te]))
    assert r["accuracy_lo"] < 1 / 3 + 0.05 and r["accuracy"] < 0.5


def test_car_features_one_row_per_labelled_car(rule_built):
    cars, _ = car_features(rule_built)
    agents = pl.read_parquet(rule_built / "agents", hive_partitioning=False)
    labelled = agents.filter(pl.col("present") & pl.col("alpha").is_not_null())
    test_train = labelled.join(
        pl.read_parquet(rule_built / "episodes", hive_partitioning=False)
        .filter(pl.col("split").is_in(["train", "test"]) & pl.col("scene_id").is_null())
        .select("episode_id"),
        on="episode_id",
    )
    # 2 levels, 4 pairs, 18 ordinary episodes (the counterfactual scene's are left out)
    assert len(cars) == len(test_train) == 2 * 2 * 4 * 18
    assert set(cars["policy"]) == {"rule"}
    feats = cars.select(CAR_FEATURES).to_numpy()
    assert np.isfinite(feats).all()
    # the cars drive; a car that gives way is one of the two of its episode
    assert cars["speed_mean"].median() > 2.0
    # each car's mean speed over every valid step of its own, alone at the step or not
    steps = pl.read_parquet(rule_built / "steps", hive_partitioning=False,
                            columns=["episode_id", "agent_id", "speed", "valid"])  # fmt: skip
    mean = steps.filter("valid").group_by("episode_id", "agent_id").agg(pl.col("speed").mean())
    both = cars.join(mean, on=["episode_id", "agent_id"])
    assert len(both) == len(cars)
    np.testing.assert_allclose(both["speed_mean"], both["speed"], rtol=1e-5)
    per_episode = cars.group_by("episode_id").agg(pl.col("gave_way").sum())
    assert per_episode["gave_way"].max() <= 1


def test_car_features_the_same_in_worker_processes(rule_built):
    """Two worker processes give what one process does, bit for bit (the files' parts are
    added up in the files' order)."""
    one, styles_one = car_features(rule_built, workers=1)
    two, styles_two = car_features(rule_built, workers=2)
    assert one.equals(two, null_equal=True)
    assert styles_one.sums == styles_two.sums
    assert styles_one.counts.keys() == styles_two.counts.keys()
    assert all(np.array_equal(h, styles_two.counts[k]) for k, h in styles_one.counts.items())


def test_each_car_meets_every_other_at_its_step():
    """Rows (episode, step, agent): three cars at one step, one alone, two at another."""
    ep, step, agent = np.array([0, 0, 0, 0, 1, 1]), np.zeros(6, int), np.array([0, 0, 1, 2, 0, 1])
    step[1] = 1
    count, first, pairs = _others(ep, step, agent)
    assert count.tolist() == [3, 1, 3, 3, 2, 2]
    assert first.tolist() == [2, -1, 0, 0, 5, 4]  # the lowest other agent id; -1: alone
    met = sorted((int(i), int(j)) for k in pairs for i, j in zip(*k, strict=True))
    assert len(pairs) == 2 and met == [(0, 2), (0, 3), (2, 3), (4, 5)]  # each two once


def _lone_files(tmp_path: Path) -> tuple[Path, Path, pl.DataFrame]:
    """A steps file, its maps file and its labelled cars, on a straight road (x along it, 7 m
    wide) with one obstacle 40 m ahead of car 0 in episode 0: in episode 0 car 1 finishes
    after 5 steps while car 0 drives 5 more, at 3 m/s instead of 1 (the two cars 6 m apart,
    nose to nose, 1 s from touching); in episode 1 car 1 enters after car 0 has finished."""
    rows = []
    for ep, (steps0, steps1) in enumerate([(range(10), range(5)), (range(5), range(5, 10))]):
        for t in range(10):
            for agent, steps in enumerate((steps0, steps1)):
                rows.append({
                    "episode_id": f"L1-test-rule-0.0-1.0-000{ep:03d}", "step": t,
                    "agent_id": agent, "x": 20.0 + 6.0 * agent, "y": 0.0,
                    "yaw": np.pi * agent, "speed": 1.0 + 2.0 * (t >= 5),
                    "vx": 1.0 - 2.0 * agent, "vy": 0.0, "accel": 0.0, "yaw_rate": 0.0,
                    "length": 4.0, "width": 2.0, "s": 20.0, "d": 0.0, "valid": t in steps,
                })  # fmt: skip
    steps = tmp_path / "steps.parquet"
    pl.DataFrame(rows).write_parquet(steps)
    line = np.linspace(0.0, 100.0, 51).tolist()
    maps = []
    for ep in range(2):
        eid = f"L1-test-rule-0.0-1.0-000{ep:03d}"
        maps += [{"episode_id": eid, "kind": "centerline", "side": None, "xs": line,
                  "ys": [0.0] * 51},
                 {"episode_id": eid, "kind": "road_edge", "side": 1, "xs": line,
                  "ys": [3.5] * 51}]  # fmt: skip
    maps.append({"episode_id": "L1-test-rule-0.0-1.0-000000", "kind": "obstacle", "side": -1,
                 "xs": [60.0, 65.0, 65.0, 60.0], "ys": [-1.0, -1.0, 1.0, 1.0]})  # fmt: skip
    map_file = tmp_path / "maps.parquet"
    pl.DataFrame(maps, schema_overrides={"side": pl.Int8}).write_parquet(map_file)
    cars = pl.DataFrame({
        "episode_id": [f"L1-test-rule-0.0-1.0-000{ep:03d}" for ep in (0, 0, 1, 1)],
        "agent_id": [0, 1, 0, 1], "role": ["left", "right"] * 2, "alpha": [0.0, 1.0] * 2,
        "policy": ["rule"] * 4, "outcome": ["goal"] * 4, "outcome_step": [9, 4, 4, 9],
        "present": [True] * 4, "level": [1] * 4, "split": ["test"] * 4, "dt": [0.1] * 4,
        "num_steps": [10] * 4, "road_length_m": [100.0] * 4, "yielder": [-1] * 4,
        "yield_s": [None] * 4, "time_to_pass_s": [None] * 4,
    }, schema_overrides={"yield_s": pl.Float32, "time_to_pass_s": pl.Float32})  # fmt: skip
    return steps, map_file, cars


def test_every_valid_step_counts_a_car_alone_included(tmp_path):
    """A car's features are of all its valid steps, those at which it drives alone included;
    a car never at a step with another still has its row."""
    from pemn_datagen.data.diversity import _file_features, _steps

    steps, maps, cars = _lone_files(tmp_path)
    st = _steps(steps, maps, cars, obstacles=True)
    assert len(st) == 10 + 5 + 5 + 5  # every valid step of every car
    feats, counted = _file_features(steps, maps, cars, styled=True)
    assert len(feats) == 4  # the two cars that never meet included
    got = {(int(r["episode_id"][-1]), r["agent_id"]): r for r in feats.iter_rows(named=True)}
    # car 0 of episode 0: five steps at 1 m/s beside car 1, five at 3 m/s alone
    lone = got[(0, 0)]
    assert lone["speed_mean"] == pytest.approx(2.0) and lone["speed_p90"] == pytest.approx(3.0)
    assert lone["ttc_below_3s"] == pytest.approx(0.5)  # 5 steps under 3 s of its 10
    assert lone["ttc_min"] == pytest.approx(1.0) and lone["other_distance_min"] == 6.0
    assert got[(0, 1)]["ttc_below_3s"] == pytest.approx(1.0)
    for agent in (0, 1):  # never beside another car: far from it, never on a collision course
        never = got[(1, agent)]
        assert never["speed_mean"] == pytest.approx(1.0 + 2.0 * agent)
        assert never["other_distance_min"] == never["other_distance_p10"] == 100.0
        assert never["ttc_min"] == 10.0 and never["ttc_below_3s"] == 0.0
    assert np.isfinite(feats.select(CAR_FEATURES).to_numpy()).all()
    # alone at its step: no other car's distance or time-to-collision (null), the nearest
    # object the obstacle (not another car's box), none at all (+inf) in episode 1
    ep0 = st.filter(pl.col("episode_id").str.ends_with("000") & (pl.col("agent_id") == 0))
    alone = ep0["step"] >= 5
    assert ep0.filter(alone)["ttc"].null_count() == ep0.filter(alone)["ttc_s"].null_count() == 5
    assert ep0.filter(alone)["other_distance"].null_count() == 5
    assert ep0.filter(alone)["nearest_object_m"].to_list() == pytest.approx([40.0] * 5)
    assert ep0.filter(~alone)["nearest_object_m"].to_list() == pytest.approx([4.0] * 5)
    ep1 = st.filter(pl.col("episode_id").str.ends_with("001"))
    assert np.isinf(ep1["nearest_object_m"].to_numpy()).all()
    # the styles count every valid step of a finite value: speed all 25, time-to-collision
    # the 10 beside another car, the nearest object the 15 of episode 0
    n = {}
    for (_level, _policy, _alpha, name), _half, h, _total, k in counted:
        assert h.sum() == k
        n[name] = n.get(name, 0) + k
    assert n["speed"] == 25 and n["ttc_s"] == 10 and n["nearest_object_m"] == 15


def test_rule_drivers_are_told_apart(rule_built):
    rep = diversity(rule_built)
    assert set(rep["levels"]) == {"1", "3"}
    for level in ("1", "3"):
        d = rep["levels"][level]["rule"]
        rc = d["recoverability"]
        assert rc["classes"] == [0.0, 1.0]
        assert rc["cars_test"] == 4 * 6 * 2
        # the rule's cruise speed is 25 % apart between alpha 0 and 1
        assert rc["accuracy_lo"] > 0.75, rc
        speed = d["styles"]["speed"]
        assert speed["mean"]["1"] > speed["mean"]["0"]
        assert speed["jsd_extremes"] > 2 * speed["jsd_noise_floor"]
        assert set(d["styles"]) == set(STEP_FEATURES)
        hist = np.asarray(speed["histograms"]["0"])
        assert hist.sum() > 0 and len(speed["edges"]) == len(hist) + 1
        assert d["rates"]["0"]["cars"] == d["rates"]["1"]["cars"] == 4 * 6  # half the cars
        # without the speed features: the rule's give-way margin still shows alpha
        ri = d["recoverability_interaction"]
        assert ri["cars_test"] == rc["cars_test"] and 0.0 <= ri["accuracy"] <= 1.0
    assert rep["learned_vs_rule"] == {}  # no learned cars in this dataset


def test_interaction_features_leave_out_what_speed_sets():
    assert set(SPEED_FEATURES) | set(INTERACTION_FEATURES) == set(CAR_FEATURES)
    assert not set(SPEED_FEATURES) & set(INTERACTION_FEATURES)
    assert "speed_mean" in SPEED_FEATURES and "time_to_finish_s" in SPEED_FEATURES
    assert "gave_way" in INTERACTION_FEATURES and "ttc_min" in INTERACTION_FEATURES


def _cars(rng, n: int, shift: dict[str, float], policy: str, split: str) -> pl.DataFrame:
    cols = {f: rng.normal(shift.get(f, 0.0), 1.0, n) for f in CAR_FEATURES}
    return pl.DataFrame({**cols, "alpha": rng.choice([0.0, 1.0], n), "policy": [policy] * n,
                         "split": [split] * n})  # fmt: skip


@pytest.mark.parametrize(("shift", "told"), [
    ({}, False),  # the same driving: chance
    ({"speed_mean": 3.0}, "all"),  # only speed differs: told apart by all features only
    ({"ttc_min": 3.0}, "both"),  # an interaction feature differs: told apart either way
])  # fmt: skip
def test_learned_vs_rule_tells_apart_what_differs(shift, told):
    rng = np.random.default_rng(0)
    cars = pl.concat([
        _cars(rng, 400, shift, "pemn", "train"), _cars(rng, 400, {}, "rule", "train"),
        _cars(rng, 400, shift, "pemn", "test"), _cars(rng, 400, {}, "rule", "test"),
    ])  # fmt: skip
    got = learned_vs_rule(cars)
    assert got["cars_test"] == 800
    a, i = got["all"]["balanced_accuracy"], got["interaction"]["balanced_accuracy"]
    assert got["all"]["lo"] <= a <= got["all"]["hi"]
    if not told:
        assert abs(a - 0.5) < 0.07 and abs(i - 0.5) < 0.07
    elif told == "all":
        assert a > 0.9 and abs(i - 0.5) < 0.07
    else:
        assert a > 0.9 and i > 0.9


def test_report_and_cli(rule_built, tmp_path):
    from typer.testing import CliRunner

    from pemn_datagen.cli import app

    report = json.loads((rule_built / "report" / "diversity.json").read_text())
    assert report["levels"]["1"]["rule"]["recoverability"]["accuracy"] > 0.75
    html = (rule_built / "report" / "index.html").read_text()
    assert 'id="diversity"' in html and "level1_rule_styles.png" in html
    assert (rule_built / "report" / "level3_rule_confusion.png").is_file()
    out = tmp_path / "d.json"
    res = CliRunner().invoke(app, ["diversity", str(rule_built), "--json", str(out), "-l", "3"])
    assert res.exit_code == 0, res.output
    assert "rule" in res.output and json.loads(out.read_text())["levels"].keys() == {"3"}
    # progress as it reads the steps files of level 3 (only those), up to the last of them
    n = len(list((rule_built / "steps" / "level-3").glob("*.parquet")))
    assert n < len(list((rule_built / "steps").rglob("*.parquet")))
    assert f"diversity {n}/{n} part-" in res.output, res.output
    assert "JSD ext / JSD nbr: Jensen-Shannon divergence" in res.output  # the headers explained
    res = CliRunner().invoke(app, ["diversity", str(tmp_path)])
    assert res.exit_code != 0
    res = CliRunner().invoke(app, ["report", str(rule_built)])
    assert res.exit_code == 0, res.output
    assert "report 2/2 level 3: tables, figures, episode pages" in res.output, res.output


def test_report_reuses_the_measurement_of_the_same_data(rule_built, monkeypatch):
    """Re-rendering the report (as ``ego eval`` does) reuses ``report/diversity.json``
    while its ``data_key`` matches the dataset's files, and measures again otherwise."""
    import pemn_datagen.data.diversity as div
    from pemn_datagen.pipeline.report import render_report

    path = rule_built / "report" / "diversity.json"
    kept = json.loads(path.read_text())
    assert kept["data_key"] == div.data_key(rule_built)
    assert div.data_key(rule_built, [3]) != kept["data_key"]
    calls = []

    def measure(root, levels=None, on_progress=None, workers=1):
        calls.append(root)
        return kept

    monkeypatch.setattr(div, "diversity", measure)
    render_report(rule_built)
    assert calls == [] and json.loads(path.read_text()) == kept
    path.write_text(json.dumps({**kept, "data_key": "other data"}))
    render_report(rule_built)
    assert len(calls) == 1 and json.loads(path.read_text()) == kept
    # other measuring code: not the same measurement
    monkeypatch.setattr(div, "sha256_file", lambda path: "other code")
    assert div.data_key(rule_built) != kept["data_key"]
