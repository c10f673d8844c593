"""Ego training against the dataset's background traffic, and the Table 1 evaluation, on a
smoke dataset built once for the module."""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
from typer.testing import CliRunner

from pemn_datagen import ego as G
from pemn_datagen.cli import app
from pemn_datagen.config import Spec
from pemn_datagen.pipeline.build import build
from pemn_datagen.rl.checkpoints import load_policy
from pemn_datagen.rl.ppo import Policy
from pemn_datagen.sim import codes

BUDGET = 300  # ego agent-steps: a few PPO iterations of the smoke spec


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, smoke: Spec) -> Path:
    root = tmp_path_factory.mktemp("ego") / "smoke"
    build(smoke, root, workers=1, report=False)
    return root


@pytest.fixture(scope="module")
def ours(dataset: Path, smoke: Spec) -> dict[int, Path]:
    """The replay ego (the default) of every smoke level, on a tiny budget."""
    return {lv.level: G.train_ego(dataset, None, lv.level, "replay", BUDGET) for lv in smoke.levels}


def _levels(spec: Spec) -> list[int]:
    return [lv.level for lv in spec.levels]


# ------------------------------------------------------------------ training
@pytest.mark.parametrize("mode", G.MODES)
def test_train_ego_writes_a_loadable_checkpoint(dataset, mode):
    d = G.train_ego(dataset, None, 1, mode, BUDGET)
    assert d.parent == dataset / "ego" / "level=1" and d.name.startswith(f"ours-{mode}-")
    assert not list(d.parent.glob("*.tmp"))
    meta = json.loads((d / "job.json").read_text())
    assert meta["job"]["mode"] == mode and meta["agent_steps"] >= BUDGET
    assert meta["policy"]["conditioned"] is False  # no personality input
    state = torch.load(d / "policy.pt", map_location="cpu", weights_only=True)
    assert any(k.startswith("actor.") for k in state)
    pol = load_policy(d)
    obs = np.zeros((3, meta["policy"]["obs_dim"]), np.float32)
    assert pol.act(obs, np.ones(3)).shape == (3, 2)
    curve = pl.read_parquet(d / "curve.parquet")
    assert curve.height >= 1 and curve["agent_steps"][-1] == meta["agent_steps"]
    if mode == "replay":
        ids = meta["background"]["episode_ids"]
        assert ids and all("-train-pemn-" in i for i in ids)
    else:
        names = [t["name"] for t in meta["background"]["traffic"]]
        assert names == ["0.0", "1.0"]
    # a finished job is reused, not retrained
    mtime = (d / "job.json").stat().st_mtime_ns
    assert G.train_ego(dataset, None, 1, mode, BUDGET) == d
    assert (d / "job.json").stat().st_mtime_ns == mtime


def test_train_ego_is_deterministic(dataset, tmp_path):
    a = G.train_ego(dataset, None, 3, "replay", 200, seed=3, out_dir=tmp_path / "a")
    b = G.train_ego(dataset, None, 3, "replay", 200, seed=3, out_dir=tmp_path / "b")
    sa, sb = (torch.load(d / "policy.pt", weights_only=True) for d in (a, b))
    assert sa.keys() == sb.keys()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_only_the_ego_trains(dataset, smoke):
    tr = G.EgoTrainer(smoke, 1, "reactive", G.load_traffic(dataset, smoke, 1, [0.0, 1.0]),
                      seed=0, num_envs=4)  # fmt: skip
    buf = tr.collect()
    assert buf["valid"].sum(-1).max() == 1  # one car per env, the ego
    assert buf["valid"].any()
    assert buf["rew"].shape[-1] == 1


def test_replayed_background_follows_its_log(dataset, smoke):
    logs = G.train_logs(dataset, smoke, 1, None)
    assert logs and all(log.split == "train" for log in logs)
    tr = G.EgoTrainer(smoke, 1, "replay", logs=logs, seed=0, num_envs=4)
    env, eng = tr.env, tr.env.eng
    assert (eng.replay == ~env.ego).all()  # every car but the ego follows a log
    rng = np.random.default_rng(0)
    first = np.ones(eng.num_envs, bool)  # still in the first episode
    compared = 0
    for _ in range(120):
        out = env.step(rng.uniform(-1, 1, (eng.num_envs, eng.num_agents, 2)))
        first &= ~out.env_done
        for e in np.flatnonzero(first):
            log = logs[env.kind[e]]
            bg = int(np.flatnonzero(~env.ego[e])[0])
            t = int(eng.t[e])
            if t < log.num_steps and log.valid[t, bg]:
                got = eng.poses()[e, bg, :2].astype(np.float32)
                assert np.array_equal(got, log.pose[t, bg, :2])
                compared += 1
        if not first.any():
            break
    assert compared > 20
    # the ego starts where its log's car started, on the log's map
    env.reset()
    for e in range(eng.num_envs):
        log = logs[env.kind[e]]
        ego = int(np.flatnonzero(env.ego[e])[0])
        assert np.allclose(eng.spawn[e, ego, :2], log.pose[0, ego, :2], atol=1e-3)
        assert eng.map_seeds[e] == log.map.seed


def test_reactive_background_is_the_traffic_policy(dataset, smoke):
    traffic = G.load_traffic(dataset, smoke, 1, [0.0, 1.0])
    tr = G.EgoTrainer(smoke, 1, "reactive", traffic, seed=1, num_envs=6)
    env, eng = tr.env, tr.env.eng
    acts = np.full((eng.num_envs, eng.num_agents, 2), 0.5, np.float32)
    got = env.background_actions(acts)
    assert (got[env.ego] == 0.5).all()
    for _ in range(20):  # until the delayed starters are in play too
        env.step(acts)
    got = env.background_actions(acts)
    assert (~env.ego & (eng.status == codes.IN_PLAY)).any()
    for e in range(eng.num_envs):
        t = traffic[env.kind[e]]
        assert (eng.alpha[e, ~env.ego[e]] == t.alpha).all()
        bg = ~env.ego[e] & (eng.status[e] == codes.IN_PLAY)
        want = t.policy.act(eng.obs[e, bg], eng.alpha[e, bg])
        np.testing.assert_allclose(got[e, bg], want, rtol=0, atol=1e-6)


def test_ego_critic_sees_the_other_car_and_loads_as_mappo():
    torch.manual_seed(0)
    pol = G.EgoPolicy(obs_dim=5, n_agents=2, hidden=[8, 8], init_log_std=-1.0)
    ref = Policy("mappo", 5, 2, [8, 8], False, -1.0)
    assert {k: v.shape for k, v in pol.state_dict().items()} == {
        k: v.shape for k, v in ref.state_dict().items()
    }
    obs = torch.randn(3, 2, 5)
    valid = torch.tensor([[True, False]] * 3)  # the ego alone trains
    act, alpha = torch.zeros(3, 2, 2), torch.ones(3, 2)
    v = pol.critic(obs, valid, act, alpha)
    assert v.shape == (3, 2, 1) and (v[:, 1] == 0).all()
    other = obs.clone()
    other[:, 1] += 1.0  # only the background car's observation changes
    assert not torch.allclose(pol.critic(other, valid, act, alpha)[:, 0], v[:, 0])


# ------------------------------------------------------------------ evaluation
def test_ego_table_has_every_cell(dataset, ours, smoke, tmp_path):
    levels = _levels(smoke)
    rows = G.ego_table(dataset, None, levels, episodes=5, seed=0, budget=BUDGET)
    traffic = ["0.0", "1.0", "ippo", "mappo", "mfpo"]
    methods = ["ippo", "mappo", "mfpo", "ours"]
    cells = {(r["level"], r["traffic"], r["method"]) for r in rows}
    assert len(rows) == len(cells) == len(levels) * len(traffic) * len(methods)
    assert cells == {(lv, t, m) for lv in levels for t in traffic for m in methods}
    for r in rows:
        assert r["episodes"] == 5
        for k in ("success", "success_lo", "success_hi", "safety", "collision", "timeout"):
            assert 0.0 <= r[k] <= 1.0, (k, r)
        assert r["success_lo"] <= r["success"] <= r["success_hi"]
        assert math.isfinite(r["efficiency"]) and r["ego_minutes"] > 0
        # efficiency = (N_success - N_failure) / T [min]
        n_s = round(r["success"] * 5)
        assert r["efficiency"] == pytest.approx((2 * n_s - 5) / r["ego_minutes"])
    ours_rows = [r for r in rows if r["method"] == "ours"]
    assert {r["method_checkpoint"] for r in ours_rows} == {d.name for d in ours.values()}
    csv_path, md = G.write_table(rows, tmp_path / "t1" / "table.csv")
    with csv_path.open() as f:
        reader = csv.DictReader(f)
        assert set(G.CSV_COLUMNS[:9]) <= set(reader.fieldnames or [])
        assert len(list(reader)) == len(rows)
    text = md.read_text()
    assert "| method | 0.0 | 1.0 | mean | ippo | mappo | mfpo |" in text
    assert all(f"Level {lv}:" in text for lv in levels)


def test_ego_table_is_deterministic_for_a_seed(dataset, ours):
    a = G.ego_table(dataset, None, [1], episodes=4, seed=2, budget=BUDGET)
    b = G.ego_table(dataset, None, [1], episodes=4, seed=2, budget=BUDGET)
    assert a == b


def test_missing_checkpoints_are_clear_errors(dataset, tmp_path):
    with pytest.raises(G.EgoError, match=r"ego/level=1/ours-replay-.*ego train"):
        G.ego_table(dataset, None, [1], episodes=2, budget=BUDGET + 1)
    bare = tmp_path / "bare"  # a dataset's manifest without its population
    bare.mkdir()
    shutil.copy(dataset / "manifest.json", bare / "manifest.json")
    with pytest.raises(G.EgoError, match=r"population/level=1/.*pemn-datagen"):
        G.train_ego(bare, None, 1, "reactive", BUDGET)
    with pytest.raises(G.EgoError, match="unknown level 6"):
        G.ego_table(dataset, None, [1, 6], episodes=2)


def test_cli_ego(dataset, ours, tmp_path):
    runner = CliRunner()

    def run(*args: str):
        r = runner.invoke(app, ["ego", *args])
        assert r.exception is None or isinstance(r.exception, SystemExit), r.exception
        assert "Traceback" not in r.output
        return r

    r = run("eval", str(tmp_path / "nope"))
    assert r.exit_code != 0 and "no such dataset directory" in r.output
    r = run("eval", str(dataset), "--level", "6")
    assert r.exit_code != 0 and "unknown level 6" in r.output
    r = run("eval", str(dataset), "--level", "1", "--episodes", "2")  # default budget: untrained
    assert r.exit_code != 0 and "ego train" in r.output and "ours-replay-" in r.output
    r = run("train", str(dataset), "--level", "4")
    assert r.exit_code != 0 and "unknown level 4" in r.output
    r = run("train", str(dataset), "--level", "3", "--mode", "replay", "--budget", "200")
    assert r.exit_code == 0 and "wrote" in r.output and "ours-replay-" in r.output
    r = run("train", str(dataset), "--level", "3", "--mode", "replay", "--budget", "200")
    assert r.exit_code == 0 and "finished already" in r.output
    out = tmp_path / "table.csv"
    r = run("eval", str(dataset), "--level", "1", "--episodes", "2", "--budget", str(BUDGET),
            "--out", str(out))  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "| ours |" in r.stdout and out.is_file() and out.with_suffix(".md").is_file()
    with out.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 5 * 4 and {r["level"] for r in rows} == {"1"}
    assert all(r["episodes"] == "2" for r in rows)


def test_default_table_goes_into_the_report(dataset, ours):
    """``ego eval`` without --out writes DATASET/ego/table.csv and re-renders the report with
    a Table 1 section: the figure, and per method the mean over the personality traffic."""
    r = CliRunner().invoke(app, ["ego", "eval", str(dataset), "--level", "1", "--episodes", "3",
                                 "--budget", str(BUDGET)])  # fmt: skip
    assert r.exit_code == 0, r.output
    with (dataset / "ego" / "table.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r["traffic"] in ("0.0", "1.0")]
    page = (dataset / "report" / "index.html").read_text()
    assert '<section id="ego">' in page and 'src="ego_table1.png"' in page
    assert (dataset / "report" / "ego_table1.png").stat().st_size > 1000
    ours_mean = np.mean([float(r["success"]) for r in rows if r["method"] == "ours"])
    section = page[page.index('<table id="ego-level-1"') :]
    start = section.index("<td>ours</td>")
    ours_row = section[start : section.index("</tr>", start)]
    assert f">{ours_mean:.2f}<" in ours_row


def test_ego_outcomes_are_the_ego_cars(dataset, smoke):
    """Every ego ends with a final status and the cell's counts add up."""
    from pemn_datagen.sim.rollout import held_out_maps

    traffic = G.load_traffic(dataset, smoke, 3, ["mfpo"])[0]
    maps = held_out_maps(smoke, 3, 6, seed=1)
    res = G.run_cell(smoke, 3, maps, traffic.policy, traffic)
    assert res.episodes == 6 and sum(res.counts.values()) == 6
    assert set(res.counts) == {codes.OUTCOME_NAMES[c] for c in codes.ENDED}
