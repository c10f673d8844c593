"""The prediction benchmark: its metrics against av2's own and hand-computed cases, the
clustered interval, constant velocity exact on constant-velocity motion, the learned model
beating constant velocity on held-out maps, and the command's output and errors."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from av2.datasets.motion_forecasting.eval import metrics as av2

from pemn_datagen.predict import Task, benchmark, clustered_mean, forecast_metrics, write_table
from pemn_datagen.predict.bench import PredictError
from pemn_datagen.predict.models import ConstantVelocity, MultiModalMLP, Windows
from tests.conftest import build_rule_only

ROOT = Path(__file__).resolve().parents[2]


def test_metrics_are_av2s_on_random_forecasts():
    rng = np.random.default_rng(0)
    B, K, F = 200, 6, 30
    pred = rng.normal(0, 3, (B, K, F, 2))
    truth = rng.normal(0, 3, (B, F, 2))
    prob = rng.random((B, K))
    for k in (1, 6):
        got = forecast_metrics(pred, prob, truth, k)
        for b in range(B):
            top = np.argsort(-prob[b], kind="stable")[:k]
            fde = av2.compute_fde(pred[b, top], truth[b])
            best = int(np.argmin(fde))
            ade = av2.compute_ade(pred[b, top], truth[b])
            brier = av2.compute_brier_fde(pred[b, top], truth[b], prob[b, top], normalize=True)
            missed = av2.compute_is_missed_prediction(pred[b, top], truth[b])
            assert got["min_fde"][b] == pytest.approx(fde[best])
            assert got["min_ade"][b] == pytest.approx(ade[best])
            assert got["brier_min_fde"][b] == pytest.approx(brier[best])
            assert got["miss_rate"][b] == float(missed[best])


def test_metrics_by_hand():
    truth = np.zeros((1, 2, 2))
    truth[0, :, 0] = [1.0, 2.0]  # along +x
    pred = np.zeros((1, 2, 2, 2))
    pred[0, 0, :, 0] = [1.0, 2.0]  # exact, probability 0.25
    pred[0, 1, :, 1] = [3.0, 4.0]  # off by (1, 3) then (2, 4)
    prob = np.array([[0.25, 0.75]])
    k1 = forecast_metrics(pred, prob, truth, 1)  # only the more probable, wrong mode
    assert k1["min_fde"][0] == pytest.approx(np.hypot(2, 4))
    assert k1["min_ade"][0] == pytest.approx((np.hypot(1, 3) + np.hypot(2, 4)) / 2)
    assert k1["miss_rate"][0] == 1.0 and k1["brier_min_fde"][0] == pytest.approx(np.hypot(2, 4))
    k2 = forecast_metrics(pred, prob, truth, 2)
    assert k2["min_fde"][0] == 0.0 and k2["miss_rate"][0] == 0.0
    assert k2["brier_min_fde"][0] == pytest.approx(0.75**2)


def test_clustered_mean_counts_an_episode_once():
    v = np.array([1.0, 1.0, 1.0, 3.0])
    iv = clustered_mean(v, np.array([0, 0, 0, 1]))
    assert iv.mean == pytest.approx(1.5) and iv.clusters == 2 and iv.n == 4
    # residual sums per cluster: -1.5 and +1.5; se = sqrt(2 * 4.5) / 4
    assert iv.se == pytest.approx(np.sqrt(2 * 4.5) / 4)
    assert iv.lo < iv.mean < iv.hi
    # the same values as four independent clusters: a narrower interval
    assert clustered_mean(v, np.arange(4)).se < iv.se
    assert np.isnan(clustered_mean(v, np.zeros(4)).se)


def _straight(B: int = 5, H: int = 20, F: int = 30, dt: float = 0.1) -> Windows:
    v = np.linspace(1.0, 9.0, B)
    t_hist = np.arange(-H + 1, 1) * dt
    hist = np.zeros((B, H, 6), np.float32)
    hist[:, :, 0] = v[:, None] * t_hist  # x
    hist[:, :, 3] = hist[:, :, 4] = v[:, None]  # speed, vx
    fut = np.zeros((B, F, 2), np.float32)
    fut[:, :, 0] = v[:, None] * np.arange(1, F + 1) * dt
    z = np.zeros
    return Windows(hist, np.ones((B, H), bool), fut, z((B, 1, H, 6), np.float32),
                   z((B, 1, H), bool), z((B, 1, 2, 2), np.float32), z((B, 1, 2), bool),
                   z((B, 1, 4, 2), np.float32), z((B, 1), bool), np.full(B, np.nan),
                   np.full((B, 1), np.nan), np.ones(B, np.int64), np.arange(B),
                   np.full(B, H - 1), np.zeros(B, np.int64), np.full(B, np.nan), dt)  # fmt: skip


def test_constant_velocity_is_exact_on_constant_velocity_motion():
    w = _straight()
    pred, prob = ConstantVelocity(1).predict(w)
    m = forecast_metrics(pred, prob, w.future, 1)
    assert m["min_fde"] == pytest.approx(np.zeros(len(w)), abs=1e-5)
    cvk = ConstantVelocity(6)
    cvk.fit(w)  # the unscaled mode is best on every window: the most probable
    assert int(np.argmax(cvk.prob)) == 0 and cvk.prob.sum() == pytest.approx(1.0)


@pytest.fixture(scope="module")
def drives(tmp_path_factory) -> Path:
    """Rule drivers of both alphas, enough episodes for a forecaster to learn from, and 3
    counterfactual scenes a level for the probe."""
    return build_rule_only(tmp_path_factory, "{train: 24, val: 0, test: 6}", report=False,
                           overrides=["generation.counterfactual.scenes=3"])  # fmt: skip


@pytest.fixture(scope="module")
def bench(drives):
    return benchmark(drives, ["cv", "mlp", "mlp+alpha", "mlp+infer"], seeds=(0,), epochs=10)


def _cell(rows, model, metric, k=1, cut="all"):
    (r,) = [r for r in rows if (r["model"], r["metric"], r["k"], r["slice"]) ==
            (model, metric, k, cut)]  # fmt: skip
    return r


def test_the_learned_model_beats_constant_velocity_on_held_out_maps(bench):
    rows, record = bench
    assert record["test_windows"] > 100 and record["train_windows"] > 100
    mlp, cv = _cell(rows, "mlp", "min_fde"), _cell(rows, "cv", "min_fde")
    assert mlp["hi"] < cv["lo"], (mlp, cv)  # its whole interval below constant velocity's
    # K = 6 modes reach closer than one
    assert _cell(rows, "mlp", "min_fde", 6)["mean"] < mlp["mean"]
    paired = _cell(rows, "mlp+alpha - mlp", "min_fde")
    assert paired["lo"] <= paired["mean"] <= paired["hi"] and paired["mde"] > 0
    cuts = {r["slice"] for r in rows}
    assert cuts >= {
        "all",
        "level 1",
        "level 3",
        "free",
        "give-way fork (+-2 s)",
        "away from a fork",
        "alpha 0",
        "alpha 1",
        "other alpha 1",
    }, cuts
    # a slice and its complement share the windows out
    fork, away = (_cell(rows, "cv", "min_fde", 1, c) for c in ("give-way fork (+-2 s)",
                                                               "away from a fork"))  # fmt: skip
    assert fork["windows"] + away["windows"] == record["test_windows"] and fork["windows"] > 0


def _cached(drives: Path, name: str):
    """The ``name`` network the ``bench`` fixture trained (the first kept of that name)."""
    from pemn_datagen.predict.models import MODELS

    jobs = sorted((drives / "predict" / "models").glob(f"{name}-s0-all-*"),
                  key=lambda p: p.stat().st_mtime_ns)  # fmt: skip
    model = MODELS[name](6)
    model.load(jobs[0])
    return model


def test_the_example_windows_follow_their_rule_and_hold_each_models_forecast(drives, bench):
    from pemn_datagen.predict.examples import KINDS
    from pemn_datagen.predict.task import GIVE_WAY_S, interacting, load_windows, where_of

    rows, record = bench
    test = load_windows(drives, Task(), where_of("test", None, None), 20_000, 1)  # the bench's
    assert len(test) == record["test_windows"]
    fork = np.abs(test.step - test.yield_step) * test.dt <= GIVE_WAY_S
    near = interacting(test, 20.0)
    assert (fork & near).any() and (~fork & ~near).any() and (~fork & near).any()
    examples = record["examples"]
    assert [e["chosen_as"] for e in examples] == list(KINDS)
    assert len({e["episode_id"] for e in examples}) == 3  # three episodes shown
    first = examples[0]
    assert first["fork"] and first["interacting"] and first["yield_step"] is not None
    assert abs(first["step"] - first["yield_step"]) * test.dt <= GIVE_WAY_S
    assert first["from_yield_s"] == pytest.approx((first["step"] - first["yield_step"]) * test.dt)
    assert [(e["fork"], e["interacting"]) for e in examples[1:]] == [(False, False), (False, True)]
    # the reference: the MLP of the lower mean minFDE at K = 6
    fde = {m: _cell(rows, m, "min_fde", 6)["mean"] for m in ("mlp", "mlp+alpha", "mlp+infer")}
    assert first["reference"] == {"model": min(fde, key=fde.get), "seed": 0}
    models = {"cv": ConstantVelocity(1), "mlp": _cached(drives, "mlp"),
              "mlp+alpha": _cached(drives, "mlp+alpha"),
              "mlp+infer": _cached(drives, "mlp+infer")}  # fmt: skip
    pred, prob = models[first["reference"]["model"]].predict(test)
    p = prob / prob.sum(1, keepdims=True)
    end = pred[:, :, -1]
    mean = (p[..., None] * end).sum(1, keepdims=True)
    spread = np.sqrt((p * ((end - mean) ** 2).sum(-1)).sum(1))
    # the fork window: the largest spread of the interacting fork windows
    assert first["window"] == int(np.flatnonzero(fork & near)[np.argmax(spread[fork & near])])
    for e in examples:
        i = e["window"]
        assert (test.episode_ids[test.episode[i]], int(test.step[i]), int(test.level[i])) == (
            e["episode_id"], e["step"], e["level"])  # fmt: skip
        assert e["spread_m"] == pytest.approx(spread[i], abs=1e-3)
        for got_a, a in (
            (e["alpha"], test.alpha[i]),
            (e["other_alpha"], test.neighbours_alpha[i, 0]),
        ):
            assert got_a == pytest.approx(float(a)) if a == a else got_a is None
        assert np.allclose(e["future"], test.future[i], atol=0.005 + 1e-6)
        assert len(e["history"]) == test.history_valid[i].sum()
        assert len(e["neighbours"]) == test.neighbours_valid[i].any(axis=1).sum()
        assert len(e["obstacles"]) == test.obstacles_valid[i].sum()
        assert e["map_polylines"] and all(len(q) >= 2 for q in e["map_polylines"])
        got = {f["model"]: f for f in e["forecasts"]}
        assert sorted(got) == sorted(models) and {f["seed"] for f in e["forecasts"]} == {0}
        for name, model in models.items():
            own, own_p = model.predict(test.take(np.array([i])))
            modes, probs = np.asarray(got[name]["modes"]), np.asarray(got[name]["prob"])
            assert modes.shape == own[0].shape == ((6 if name != "cv" else 1), 30, 2)
            assert np.abs(modes - own[0]).max() <= 0.005 + 1e-4, name  # to the cm
            assert np.abs(probs - own_p[0]).max() <= 5e-5 + 1e-6, name
    json.dumps(examples, allow_nan=False)  # JSON as it stands


def test_the_report_draws_the_examples_and_does_without_them(bench, tmp_path):
    from pemn_datagen.pipeline.report.figures import png_size
    from pemn_datagen.pipeline.report.predict import predict_section

    rows, record = bench
    write_table(rows, record, tmp_path / "predict" / "table.csv")
    out, written = tmp_path / "report", set()
    out.mkdir()
    html = predict_section(tmp_path, out, written)
    names = [f"predict_example_{j}.png" for j in (1, 2, 3)]
    assert written == set(names) and sorted(p.name for p in out.iterdir()) == names
    for name in names:
        w, h = png_size(out / name)
        assert f'src="{name}"' in html and 400 < w < 2000 and 150 < h < 1000, (name, w, h)
    assert html.count("<figcaption>") == 3 and 'id="predict-examples"' in html
    ex = record["examples"][0]
    assert f"step {ex['step']} · give-way fork" in html and ex["episode_id"] in html
    assert html.index('id="predict-examples"') < html.index("</section>")
    # an older table.json, without examples: the section as before, no figure
    doc = json.loads((tmp_path / "predict" / "table.json").read_text())
    del doc["record"]["examples"]
    (tmp_path / "predict" / "table.json").write_text(json.dumps(doc))
    written.clear()
    older = predict_section(tmp_path, out, written)
    assert 'id="predict-all"' in older and "<img" not in older and not written
    assert older.endswith("</section>")
    # a damaged example: a note in its place, the others drawn
    doc["record"]["examples"] = [{**ex, "history": "x"}, ex]
    (tmp_path / "predict" / "table.json").write_text(json.dumps(doc))
    damaged = predict_section(tmp_path, out, written)
    assert "Example 1: unreadable" in damaged and damaged.count("<img") == 1
    assert written == {"predict_example_2.png"}


def test_a_rerun_loads_every_trained_model_and_gives_the_same_rows(drives, bench, monkeypatch):
    from pemn_datagen.predict import bench as bench_module
    from pemn_datagen.predict import task as task_module

    def no_shards(*a, **k):
        raise AssertionError("a rerun indexed the shards")

    def no_forecast(*a, **k):
        raise AssertionError("a rerun forecast again")

    # everything the fixture read and scored is kept: the rerun reads no shard, forecasts
    # nothing, and gives the same rows, probe, inferred alphas and example windows
    with monkeypatch.context() as m:
        m.setattr(task_module, "TrajectoryWindows", no_shards)
        m.setattr(bench_module, "_score", no_forecast)
        for cls in (ConstantVelocity, MultiModalMLP):
            m.setattr(cls, "predict", no_forecast)
        said: list[str] = []
        rows, record = benchmark(drives, ["cv", "mlp", "mlp+alpha", "mlp+infer"], seeds=(0,),
                                 epochs=10, progress=said.append)  # fmt: skip
    same = lambda a, b: json.dumps(a) == json.dumps(b)  # noqa: E731 (NaN rows compare equal)
    assert same(rows, bench[0]) and same(record["probe"], bench[1]["probe"])
    assert same(record["alpha_inference"], bench[1]["alpha_inference"])
    assert same(record["examples"], bench[1]["examples"])
    kept = drives / "predict" / "windows"
    assert {p.name.split("-")[0] for p in kept.iterdir()} == {
        "count", "windows", "scores", "probe", "alpha", "examples"}  # fmt: skip
    # a damaged entry is read as a miss: made again, the same rows
    for p in kept.glob("windows-*.npz"):
        p.write_bytes(p.read_bytes()[:1000])
    for p in kept.glob("scores-*.npz"):
        p.write_bytes(b"not a zip")
    again, _ = benchmark(drives, ["cv", "mlp", "mlp+alpha", "mlp+infer"], seeds=(0,), epochs=10)
    assert same(again, bench[0])
    trained = [t for t in said if t.startswith("mlp")]
    assert len(trained) == 3 and all("(trained before: loaded)" in t for t in trained), said
    jobs = sorted(p.name for p in (drives / "predict" / "models").iterdir())
    assert sorted(j.split("-s0-")[0] for j in jobs) == ["mlp", "mlp+alpha", "mlp+infer"], jobs
    # another budget is another model: trained, beside the first
    benchmark(drives, ["mlp"], seeds=(0,), epochs=1, max_train=2_000, max_test=500,
              progress=said.append)  # fmt: skip
    last = [t for t in said if t.startswith("mlp seed 0")][-1]
    assert "loaded" not in last and len(list((drives / "predict" / "models").iterdir())) == 4


def test_the_probe_and_the_report_section(bench, tmp_path):
    from pemn_datagen.pipeline.report.predict import predict_section

    rows, record = bench
    probe = record["probe"]
    assert {r["model"] for r in probe} == {"cv", "mlp", "mlp+alpha", "mlp+infer"}
    assert {r["metric"] for r in probe} == {"slope", "corr", "ordered"}
    assert {r["level"] for r in probe} == {"all", "1", "3"}
    slope = next(r for r in probe if (r["model"], r["metric"], r["level"]) == ("mlp", "slope",
                                                                                "all"))  # fmt: skip
    assert slope["scenes"] >= 1 and slope["windows"] > 0
    # the test windows are the ordinary episodes': no scene's run among them
    assert record["test_episodes"] == 2 * 4 * 6  # 2 levels x 4 pairs x 6 test episodes
    write_table(rows, record, tmp_path / "predict" / "table.csv")
    html = predict_section(tmp_path)
    assert 'id="predict-all"' in html and 'id="predict-probe-table"' in html
    assert 'id="predict-alpha"' in html and "mlp+alpha - mlp" in html
    assert 'id="predict-infer"' in html and "mlp+infer - mlp" in html
    assert "Counterfactual probe" in (tmp_path / "predict" / "table.md").read_text()
    (tmp_path / "predict" / "table.json").write_text("{not json")
    assert "unreadable" in predict_section(tmp_path)
    assert predict_section(tmp_path / "none") == ""


def test_the_command_writes_its_table_and_names_bad_input(drives, tmp_path):
    out = tmp_path / "p" / "table.csv"
    cmd = [sys.executable, "-m", "pemn_datagen.cli", "predict", str(drives), "-m", "cv",
           "-m", "cv-k", "-m", "nn", "--level", "1", "--out", str(out)]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    with out.open() as f:
        rows = list(csv.DictReader(f))
    assert {r["model"] for r in rows} == {"cv", "cv-k", "nn"}
    assert {r["k"] for r in rows} == {"1", "6"}
    cell = {(r["model"], r["k"]): float(r["mean"]) for r in rows
            if (r["metric"], r["slice"]) == ("min_fde", "all")}  # fmt: skip
    assert cell[("nn", "6")] < cell[("cv", "1")]  # six neighbours' futures reach closer
    assert out.with_suffix(".md").is_file()
    assert json.loads(out.with_suffix(".json").read_text())["record"]["levels"] == [1]
    for args, what in ((["-m", "gru"], "--model: unknown ['gru']"),
                       (["--level", "9"], "no windows"),
                       (["--train-traffic", "inner"], "grid of 3 alphas")):  # fmt: skip
        r = subprocess.run([*cmd[:5], *args, "--out", str(tmp_path / "x.csv")],
                           capture_output=True, text=True, cwd=ROOT, timeout=300)  # fmt: skip
        assert r.returncode == 2 and what in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_the_inferring_model_reads_alpha_from_the_driving(drives, bench):
    from pemn_datagen.predict.models import MultiModalMLP, _alpha_labels

    rows, record = bench
    (got,) = record["alpha_inference"]
    # the rule driver's alpha sets its margin, hold and cruise speed: 2 s of driving show it
    assert got["windows"] == record["test_windows"] and got["corr"] > 0.5, got
    assert got["mae"] < got["mae_mean_guess"], got  # better than guessing the mean
    paired = _cell(rows, "mlp+infer - mlp", "min_fde")
    assert paired["lo"] <= paired["mean"] <= paired["hi"] and paired["mde"] > 0
    # it is given no alpha: its forecast is the same with the labels removed
    from pemn_datagen.predict.task import Task, load_windows, where_of

    test = load_windows(drives, Task(), where_of("test", [1], None), 200, 1)
    model = MultiModalMLP(6, infer=True, epochs=1)
    model.fit(test, 0)
    blind = test.take(np.arange(len(test)))
    blind.alpha = np.full_like(test.alpha, np.nan)
    blind.neighbours_alpha = np.full_like(test.neighbours_alpha, np.nan)
    assert np.array_equal(model.predict(test)[0], model.predict(blind)[0])
    assert model.alpha_of(test).shape == _alpha_labels(test).shape
    # the same seed's forecaster starts from the same weights as mlp's: a paired comparison
    nets = []
    for infer in (False, True):
        torch.manual_seed(0)
        m = MultiModalMLP(6, infer=infer)
        m._make_net(model.shape["inputs"], model.shape["future"], 4)
        nets.append(list(m.net.parameters()))
    assert all(torch.equal(a, b) for a, b in zip(*nets, strict=True))
    with pytest.raises(ValueError, match="either given or inferred"):
        MultiModalMLP(6, personality=True, infer=True)


def test_cross_traffic_scores_every_model_on_every_test_set(drives):
    rows, record = benchmark(drives, ["cv", "mlp"], seeds=(0,), epochs=2, max_train=3_000,
                             max_test=800, traffics=("all", "rule"),
                             tests=("rule", "all"))  # fmt: skip
    assert set(record["tests"]) == {"rule", "all"}
    assert record["train_policy"] == {"all": None, "rule": ["rule"]}  # each traffic's cars
    assert {(r["model"], r["train"], r["test"]) for r in rows if r["slice"] == "all"} == {
        ("cv", "all", "rule"), ("cv", "all", "all"), ("mlp", "all", "rule"),
        ("mlp", "all", "all"), ("mlp", "rule", "rule"), ("mlp", "rule", "all"),
        ("mlp - mlp", "rule - all", "rule"), ("mlp - mlp", "rule - all", "all"),
    }  # fmt: skip
    # a rule-only dataset: every car is a rule driver, so the two traffics are one
    diff = _cell([r for r in rows if r["test"] == "all"], "mlp - mlp", "min_fde")
    assert diff["mean"] == 0.0, diff
    with pytest.raises(PredictError, match="no pemn cars .*training.algorithms"):
        benchmark(drives, ["cv"], traffics=("all", "pemn"))
    with pytest.raises(PredictError, match="test set baselines: .* no ippo/mappo/mfpo cars"):
        benchmark(drives, ["cv"], tests=("baselines",))
    with pytest.raises(PredictError, match=r"has no pemn cars \(its spec makes rule\)") as got:
        benchmark(drives, ["cv"], policy="pemn")  # the run's own policy, a string
    assert "build a dataset with train and test" not in str(got.value)  # said once
    with pytest.raises(PredictError, match=r"--test-policy: unknown \['pemm'\]"):
        benchmark(drives, ["cv"], tests=("pemm",))


def test_paired_differences_over_seeds_take_the_seed_as_the_unit():
    from pemn_datagen.predict.bench import OVER_SEEDS, over_seeds

    def row(model, seed, mean):
        return {"model": model, "train": "all", "test": "all", "seed": seed, "slice": "all",
                "k": 1, "metric": "min_fde", "mean": mean, "lo": mean - 0.01,
                "hi": mean + 0.01, "mde": 0.02, "windows": 100, "episodes": 10}  # fmt: skip

    rows = [row("mlp+alpha - mlp", s, m) for s, m in enumerate((-0.10, -0.04, -0.07))]
    rows += [row("mlp", 0, 0.6), row("mlp - mlp", 0, 0.05)]  # a model; one seed only
    (got,) = over_seeds(rows)
    assert got["seed"] == OVER_SEEDS and got["model"] == "mlp+alpha - mlp"
    assert got["mean"] == pytest.approx(-0.07)
    # by hand: sd 0.03, t_{0.975, 2} = 4.303: half-width 4.303 x 0.03 / sqrt(3) = 0.0745
    assert (got["lo"], got["hi"]) == pytest.approx((-0.07 - 0.0745, -0.07 + 0.0745), abs=1e-4)
    # (t_{0.975, 2} + t_{0.8, 2}) x 0.03 / sqrt(3) = (4.303 + 1.061) x 0.01732 = 0.0929
    assert got["mde"] == pytest.approx(0.0929, abs=1e-3)


def test_training_traffics_leave_out_what_they_say():
    from pemn_datagen.predict.bench import traffic_filter

    grid = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    assert traffic_filter("all", grid) == {}
    assert traffic_filter("inner", grid) == {"alpha": (0.2, 0.8)}
    assert traffic_filter("pair", grid) == {"alpha_left": (0.4, 0.4), "alpha_right": (0.4, 0.4)}
    assert traffic_filter("pair", [0.0, 0.5, 1.0])["alpha_left"] == (0.5, 0.5)
    assert traffic_filter("baselines", grid) == {"policy": ["ippo", "mappo", "mfpo"]}
    assert traffic_filter("rule", [0.0, 1.0]) == {"policy": ["rule"]}
    from pemn_datagen.predict.bench import test_filter

    assert test_filter("all") == {} and test_filter("pemn") == {"policy": ["pemn"]}
    assert test_filter("ippo") == {"policy": ["ippo"]}
    with pytest.raises(PredictError, match="needs a personality grid of 3 alphas"):
        traffic_filter("inner", [0.0, 1.0])
    with pytest.raises(PredictError, match="unknown 'grid'"):
        traffic_filter("grid", grid)


def test_the_extreme_alpha_slices_split_the_windows(bench):
    from pemn_datagen.predict.task import EXTREME, INNER

    rows, _ = bench
    assert not {r["slice"] for r in rows} & {EXTREME, INNER}  # a grid of two has no inner
    # with a grid of three, 0 and 1 are the extremes: every alpha-0 or alpha-1 window is one
    w = np.array([0.0, 0.5, 1.0, 0.5], np.float32)
    other = np.array([[0.5], [0.5], [0.5], [1.0]], np.float32)
    fake = type("W", (), {"__len__": lambda self: 4})()
    fake.alpha, fake.neighbours_alpha = w, other
    from pemn_datagen.predict.task import slices as cut

    fake.level = np.ones(4, np.int64)
    fake.neighbours = np.zeros((4, 1, 20, 6), np.float32)
    fake.neighbours_valid = np.zeros((4, 1, 20), bool)
    fake.step, fake.yield_step, fake.dt = np.zeros(4), np.full(4, np.nan), 0.1
    fake.outcome = np.zeros(4, np.int64)
    got = cut(fake, 20.0, [0.0, 0.5, 1.0])
    assert got[EXTREME].tolist() == [True, False, True, True]
    assert got[INNER].tolist() == [False, True, False, False]


def test_task_defaults_are_argoverse_like():
    t = Task()
    assert (t.history, t.future) == (20, 30)  # 2 s and 3 s at 10 Hz


def test_the_attention_forecaster_learns_round_trips_and_ignores_the_neighbours_order(
    drives, tmp_path
):
    from pemn_datagen.predict.models import AgentMapAttention
    from pemn_datagen.predict.task import load_windows, where_of

    train = load_windows(drives, Task(), where_of("train", None, None), 3_000, 0)
    test = load_windows(drives, Task(), where_of("test", None, None), 800, 1)
    attn = AgentMapAttention(6, epochs=8)
    attn.fit(train, 0)
    assert attn.windows_per_s > 0 and 0 < attn.parameters < 318_000
    pred, prob = attn.predict(test)
    assert pred.shape == (len(test), 6, 30, 2) and np.allclose(prob.sum(1), 1.0)
    cv = ConstantVelocity(1)
    fde = {n: forecast_metrics(*m.predict(test), test.future, k)["min_fde"].mean()
           for n, m, k in (("attn", attn, 6), ("cv", cv, 1))}  # fmt: skip
    assert fde["attn"] < fde["cv"], fde
    # saved and loaded: the same forecasts
    attn.save(tmp_path)
    again = AgentMapAttention(6)
    again.load(tmp_path)
    assert np.array_equal(again.predict(test)[0], pred)
    # the other cars are a set: their slots' order changes nothing
    order = [2, 0, 1]
    swapped = test.take(np.arange(len(test)))
    swapped.neighbours = test.neighbours[:, order]
    swapped.neighbours_valid = test.neighbours_valid[:, order]
    swapped.neighbours_alpha = test.neighbours_alpha[:, order]
    assert np.allclose(attn.predict(swapped)[0], pred, atol=1e-4)


@pytest.mark.parametrize("module", ["predict/metrics.py", "predict/bench.py", "predict/probe.py",
                                    "predict/examples.py", "data/loaders/windows.py",
                                    "data/schema.py"])  # fmt: skip
def test_the_kept_windows_and_scores_miss_when_their_code_changes(drives, monkeypatch, module):
    from pemn_datagen import io
    from pemn_datagen.predict.cache import windows_key

    before = windows_key(drives)
    real = io.sha256_file
    monkeypatch.setattr(io, "sha256_file", lambda p: "edited" if str(p).endswith(module)
                        else real(p))  # fmt: skip
    assert windows_key(drives) != before
