"""Ego training against the dataset's background traffic, and the Table 1 evaluation, on a
smoke dataset built once for the module."""

from __future__ import annotations

import csv
import json
import re
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
from typer.testing import CliRunner

from pemn_datagen import ego as G
from pemn_datagen.cli import app
from pemn_datagen.config import Spec, SpecError
from pemn_datagen.pipeline.build import build
from pemn_datagen.rl.checkpoints import load_policy
from pemn_datagen.rl.ppo import Policy
from pemn_datagen.sim import codes

BUDGET = 300  # ego agent-steps: a few PPO iterations of the smoke spec


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, smoke: Spec) -> Path:
    root = tmp_path_factory.mktemp("ego") / "smoke"
    gen = smoke.generation.model_copy(update={"rule": True})  # rule traffic to replay too
    build(smoke.model_copy(update={"generation": gen}), root, workers=1, report=False)
    return root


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


# ------------------------------------------------------------------ training traffic
def test_train_logs_of_each_training_traffic(dataset, smoke):
    """Replay logs come from the traffic asked for, train split only."""
    want = {"grid": "-train-pemn-", "0.0": "-train-pemn-0.0-0.0-", "rule": "-train-rule-",
            "mfpo": "-train-mfpo"}  # fmt: skip
    for traffic, part in want.items():
        logs = G.train_logs(dataset, smoke, 1, None, traffic=traffic)
        assert logs and all(part in lg.episode_id for lg in logs), traffic
    assert len(G.train_logs(dataset, smoke, 1, 1, traffic="rule")) == 1
    with pytest.raises(G.EgoError, match=r"unknown training traffic '0\.5'.*grid, 0\.0, 1\.0"):
        G.train_logs(dataset, smoke, 1, None, traffic="0.5")


def test_reactive_rule_traffic_is_the_rule_driver(dataset, smoke):
    """Against ``rule`` traffic every background car drives as the rule driver with the
    personality prior and the alpha of its episode's traffic."""
    from pemn_datagen.sim.rule import RuleDriver, prior_config

    traffic = G.reactive_traffic(dataset, smoke, 1, "rule")
    assert [t.name for t in traffic] == ["rule 0.0", "rule 1.0"]
    tr = G.EgoTrainer(smoke, 1, "reactive", traffic, seed=2, num_envs=6)
    env, eng = tr.env, tr.env.eng
    acts = np.full((eng.num_envs, eng.num_agents, 2), 0.5, np.float32)
    for _ in range(20):
        env.step(acts)
    got = env.background_actions(acts)
    bg = ~env.ego & (eng.status == codes.IN_PLAY)
    assert bg.any() and (got[env.ego] == 0.5).all()
    want = RuleDriver(prior_config(smoke.training.bc_prior, 1))(eng)
    np.testing.assert_array_equal(got[bg], want[bg])
    assert set(eng.alpha[bg].tolist()) <= {0.0, 1.0}


def test_an_ego_per_training_traffic(dataset):
    """Each training traffic is its own job (the grid's keeps its old name and key)."""
    grid = G.ego_dir(dataset, None, 1, "replay", BUDGET)
    rule = G.ego_dir(dataset, None, 1, "replay", BUDGET, traffic="rule")
    assert grid.name.startswith("ours-replay-") and rule.name.startswith("ego-rule-replay-")
    assert grid.name.rsplit("-", 1)[1] != rule.name.rsplit("-", 1)[1]
    with pytest.raises(G.EgoError, match="unknown training traffic 'nope'"):
        G.ego_dir(dataset, None, 1, "replay", BUDGET, traffic="nope")


# ------------------------------------------------------------------ the study
STUDY = {"levels": [1], "modes": ("replay", "reactive"),
         "traffics": ["grid", "0.0", "rule", "mfpo"], "seeds": (0, 1), "budget": BUDGET,
         "episodes": 3, "jobs": 1}  # fmt: skip
# the other-seed population's group on a smaller study of the same jobs (it trains a
# population; its partners add cells to every run)
OTHER_STUDY = {**STUDY, "modes": ("reactive",), "traffics": ["grid"], "seeds": (0,),
               "held_out": ("other-seed",)}  # fmt: skip


@pytest.fixture(scope="module")
def study(dataset):
    return G.ego_study(dataset, None, **STUDY)


@pytest.fixture(scope="module")
def other_study(dataset, study):
    return G.ego_study(dataset, None, **OTHER_STUDY)


HELD_OUT_NAMES = {"base 0.5", "base mixed", "rule timid", "rule pushy", "erratic"}
OTHER_SEED = {f"s{G.HELD_OUT_SEED} {t}" for t in ("0.0", "1.0", "ippo", "mappo", "mfpo")}


def test_study_has_every_row_at_one_budget(dataset, study):
    rows, record = study
    traffic = {"0.0", "1.0", "ippo", "mappo", "mfpo"} | HELD_OUT_NAMES
    methods = {("ippo", "self-play"), ("mappo", "self-play"), ("mfpo", "self-play"),
               ("clone", "warm-start")}  # fmt: skip
    methods |= {(m, mode) for mode in ("replay", "reactive")
                for m in ("ours", "ego-0.0", "ego-rule", "ego-mfpo")}  # fmt: skip
    cells = {(r["method"], r["mode"], r["traffic"]) for r in rows}
    assert len(rows) == len(cells) == len(methods) * len(traffic)
    assert cells == {(m, mode, t) for m, mode in methods for t in traffic}
    for r in rows:
        assert r["seeds"] == 2 and r["episodes"] == 6 and r["budget_agent_steps"] == BUDGET
        per_seed = [float(x) for x in r["success_by_seed"].split()]
        assert len(per_seed) == 2 and r["success"] == pytest.approx(np.mean(per_seed))
        assert r["success_lo"] <= r["success"] <= r["success_hi"]  # Wilson, pooled
        assert r["success_seed_lo"] <= r["success"] <= r["success_seed_hi"]  # t over seeds
        assert r["train_traffic"] == (
            {"self-play": "self-play", "warm-start": "none"}.get(r["mode"])
            or {"ours": "grid"}.get(r["method"], r["method"][4:])
        )
        n_s = round(r["success"] * 6)  # efficiency = (N_success - N_failure) / T [min]
        assert r["efficiency"] == pytest.approx((2 * n_s - 6) / r["ego_minutes"])
    # every run trained for the budget, from its seed's warm start, the control row's clone
    mse: dict[int, set] = {0: set(), 1: set()}
    for run in record["runs"]:
        if run["mode"] == "warm-start":
            bc = json.loads((dataset / run["dir"] / "bc.json").read_text())
            mse[run["seed"]].add(json.dumps(bc["mse"]))
            continue
        meta = json.loads((dataset / run["dir"] / "job.json").read_text())
        assert meta["agent_steps"] >= BUDGET
        mse[run["seed"]].add(json.dumps(meta["bc_mse"]))
        if run["mode"] == "replay":  # as many recorded episodes from every traffic
            assert meta["background"]["logs"] == record["max_logs"] == 2
    assert len(mse[0]) == len(mse[1]) == 1 and mse[0] != mse[1]


def test_study_reuses_its_jobs_and_is_deterministic(dataset, study):
    rows, record = study
    jobs = [dataset / r["dir"] / ("bc.json" if r["mode"] == "warm-start" else "job.json")
            for r in record["runs"]]  # fmt: skip
    mtimes = [p.stat().st_mtime_ns for p in jobs]
    again, record2 = G.ego_study(dataset, None, **STUDY)
    assert again == rows and record2["runs"] == record["runs"]
    assert [p.stat().st_mtime_ns for p in jobs] == mtimes  # every job reused, none retrained
    assert record2["seconds"]["egos"] < record["seconds"]["egos"]


def test_study_tables(study, tmp_path):
    rows, record = study
    csv_path, md = G.write_table(rows, tmp_path / "t1" / "table.csv", record)
    with csv_path.open() as f:
        reader = csv.DictReader(f)
        assert list(reader.fieldnames or []) == list(G.CSV_COLUMNS)
        assert len(list(reader)) == len(rows)
    assert json.loads(csv_path.with_suffix(".json").read_text())["seeds"] == [0, 1]
    text = md.read_text()
    assert "| method | 0.0 | 1.0 | mean | ippo | mappo | mfpo |" in text
    assert "| ours (replay) |" in text and "| mfpo (self-play) |" in text
    assert "| paper: ours | 0.85 | 0.68 | 0.85 | 0.58 | 0.83 | 0.97 |" in text
    assert "## Ablation: what the ego trained against" in text
    assert "| rule | reactive |" in text
    # ours minus an ablation row, seed by seed: from the rows' per-seed success
    [line] = [ln for ln in text.splitlines() if ln.startswith("| rule | replay |")]

    def per_seed(method: str, mode: str) -> np.ndarray:
        got = [r for r in rows if r["method"] == method and r["mode"] == mode
               and r["level"] == 1 and r["traffic"] not in G.BASELINES]  # fmt: skip
        return np.mean([[float(x) for x in r["success_by_seed"].split()] for r in got], 0)

    want = float(np.mean(per_seed("ours", "replay") - per_seed("ego-rule", "replay")))
    assert line.split(" | ")[3].split(" ")[0] == f"{want:+.2f}"
    assert "| grid | replay |" in text and "ours minus it, paired by seed" in text


# ------------------------------------------------------------------ held-out partners
def _runs(record: dict) -> list:
    """The study's runs, from its record."""
    return [G.Run(r["level"], r["mode"], r["traffic"], r["seed"],
                  r["method"] if r["mode"] == "self-play" else "mappo")
            for r in record["runs"]]  # fmt: skip


def test_held_out_partners_drive_and_no_run_trained_against_them(dataset, study, smoke):
    """Every held-out group drives every run of the study, and none of its partners is a
    training partner of any run (the check has teeth: the grid's partners are)."""
    rows, record = study
    pop = G.population_spec(dataset)
    for group in G.DEFAULT_HELD_OUT:
        got = [r for r in rows if r["group"] == group]
        assert got and {(r["method"], r["mode"]) for r in got} == {
            (r["method"], r["mode"]) for r in rows
        }, group
        for r in got:
            outcomes = ("collision", "offroad", "deadlock", "timeout")
            assert r["success"] + sum(r[k] for k in outcomes) == pytest.approx(1.0)
            assert r["ego_minutes"] > 0  # the ego drove
    held = {pid for group in record["held_out"]["1"].values() for pid in group}
    assert len(held) == len(HELD_OUT_NAMES)  # a partner, an id
    trained: set[str] = set()
    for run, meta in zip(_runs(record), record["runs"], strict=True):
        trained |= G.training_partner_ids(dataset, pop, run, dataset / meta["dir"])
    assert not held & trained, held & trained
    grid = {G.partner_id(t) for g, t in G.eval_partners(dataset, 1, ()) if g == "grid"}
    assert grid and grid <= trained
    # the driver moved off the grid is not on it
    assert G.off_grid_alphas(smoke.personality.alphas) == [0.5]
    assert G.off_grid_alphas([0.0, 0.2, 0.4, 0.6, 0.8, 1.0]) == [0.1, 0.3, 0.5, 0.7, 0.9]


def test_other_seed_population_is_held_out_and_reused(dataset, study, other_study):
    """The population of another seed drives every run, none of its partners is a training
    partner of any run of either study, and a rerun trains none of it again."""
    rows, record = other_study
    got = {r["traffic"] for r in rows if r["group"] == "other-seed"}
    assert got == OTHER_SEED and {r["group"] for r in rows} == {"grid", "baselines",
                                                                "other-seed"}  # fmt: skip
    assert {(r["method"], r["mode"]) for r in rows if r["group"] == "other-seed"} == {
        (r["method"], r["mode"]) for r in rows}  # fmt: skip
    pop = G.population_spec(dataset)
    held = set(record["held_out"]["1"]["other-seed"])
    assert len(held) == len(OTHER_SEED)
    for rec in (study[1], record):
        for run, meta in zip(_runs(rec), rec["runs"], strict=True):
            trained = G.training_partner_ids(dataset, pop, run, dataset / meta["dir"])
            assert not held & trained, (meta, held & trained)
    dirs = record["held_out_population"]
    assert len(dirs) == 6  # its base, the 2 pairs, 3 baselines
    jobs = [dataset / d / "job.json" for d in dirs]
    jobs += [dataset / r["dir"] / ("bc.json" if r["mode"] == "warm-start" else "job.json")
             for r in record["runs"]]  # fmt: skip
    mtimes = [p.stat().st_mtime_ns for p in jobs]
    again, record2 = G.ego_study(dataset, None, **OTHER_STUDY)
    assert again == rows and record2["held_out_population"] == dirs
    assert [p.stat().st_mtime_ns for p in jobs] == mtimes
    with pytest.raises(G.EgoError, match="1000 is the held-out population's training seed"):
        G.ego_study(dataset, None, **{**OTHER_STUDY, "seeds": (0, G.HELD_OUT_SEED)})


def test_a_held_out_partner_that_a_run_trained_against_is_an_error(dataset, study, monkeypatch):
    _, record = study
    runs = _runs(record)
    dirs = {r: str(dataset / m["dir"]) for r, m in zip(runs, record["runs"], strict=True)}
    pop = G.population_spec(dataset)
    [(_, base)] = [(g, t) for g, t in G.held_out_traffic(dataset, pop, 1, ["off-grid"])]
    from pemn_datagen.ego import study as S

    real = S.training_partner_ids
    monkeypatch.setattr(S, "training_partner_ids",
                        lambda *a: real(*a) | {G.partner_id(base)})  # fmt: skip
    with pytest.raises(G.EgoError, match=r"held-out partner 'base 0.5' \(off-grid\)"):
        S.check_held_out(dataset, pop, runs, dirs)


def test_rule_variants_lie_beyond_the_prior(smoke):
    from pemn_datagen.sim.rule import prior_config

    prior = prior_config(smoke.training.bc_prior, 1)
    span = G.prior_range(prior)
    assert span["margin_s"] == (-4.0, 2.0) and span["commit_m"] == (0.0, 20.0)
    for name, (make, alpha) in G.RULE_VARIANTS.items():
        did = G.rule_behaviour(make(prior), alpha)
        outside = [k for k, (lo, hi) in span.items() if not lo <= did[k] <= hi]
        assert len(outside) >= 2, (name, did)


def test_erratic_driver_brakes_late_and_hesitates(smoke):
    from pemn_datagen.sim.engine import NarrowRoadEngine
    from pemn_datagen.sim.rule import RuleDriver, prior_config

    prior = prior_config(smoke.training.bc_prior, 1)
    erratic = G.ErraticDriver(prior, p_hesitate=0.2, seed=1)
    assert erratic.config.decel == 2 * prior.decel
    plain = RuleDriver(erratic.config)  # the same late braking, no hesitation
    from pemn_datagen.sim.rollout import held_out_maps

    def drive() -> tuple[int, list[np.ndarray]]:
        eng = NarrowRoadEngine(smoke, 1, 4, threads=1)
        eng.reset(maps=held_out_maps(smoke, 1, 4))
        held, seen = 0, []
        for _ in range(60):
            a, b = erratic(eng), plain(eng)
            moving = eng.status == codes.IN_PLAY
            differ = moving & (a != b).any(-1)
            assert (a[differ, 0] == -1.0).all() and (a[..., 1] == b[..., 1]).all()
            held += int(differ.sum())
            seen.append(a)
            eng.step(a)
        return held, seen

    held, first = drive()
    assert held > 10
    erratic.reset()  # as every cell does: the same hesitations for every ego
    _, again = drive()
    assert all(np.array_equal(x, y) for x, y in zip(first, again, strict=True))


def test_cross_play_table(study):
    """Rows: every (method, mode) of the level; columns: the held-out mean (the headline),
    its IQM, then each partner group; and ours against each row of its mode, the self-play
    baselines and the warm start."""
    rows, record = study
    [table] = G.cross_play_tables(rows)
    groups = ["grid", "baselines", *G.DEFAULT_HELD_OUT]
    assert table.headers == ("method", "trained against", "held-out mean", "held-out IQM",
                             *groups, "seeds")  # fmt: skip
    assert len(table.rows) == len({(r["method"], r["mode"]) for r in rows}) == 12
    ours = next(t for t in table.rows if t[0] == "ours (replay)")
    held = [r for r in rows if r["method"] == "ours" and r["mode"] == "replay"
            and r["group"] in G.HELD_OUT]  # fmt: skip
    per_group = [np.mean([np.mean([float(x) for x in r["success_by_seed"].split()])
                          for r in held if r["group"] == g])
                 for g in G.DEFAULT_HELD_OUT]  # fmt: skip
    assert ours[2].split(" ")[0] == f"{np.mean(per_group):.2f}"
    comps = record["comparisons"]
    # per mode: the 3 other egos of that mode, 3 self-play baselines, the warm start
    assert len(comps) == 2 * 7
    assert {c["other"] for c in comps if c["ours"] == "ours (replay)"} == {
        "ego-0.0 (replay)", "ego-rule (replay)", "ego-mfpo (replay)", "ippo (self-play)",
        "mappo (self-play)", "mfpo (self-play)", "clone (warm-start)"}  # fmt: skip
    for c in comps:
        assert c["p_holm"] >= c["p"] and c["seeds"] == 2 and 0 <= c["poi"] <= 1
    [ctable] = G.comparison_tables(rows, comps)
    assert len(ctable.rows) == len(comps)


# a harder evaluation of the study's seed-0 jobs: narrower free width, tighter gaps
HARDER = ["levels[0].obstacles.free_width_m=[2.8, 2.9]", "levels[0].obstacles.gap_m=[30, 32]"]
HARDER_STUDY = {**STUDY, "modes": ("reactive",), "traffics": ["grid"], "seeds": (0,),
                "held_out": ("erratic",), "eval_set": HARDER}  # fmt: skip


def test_harder_evaluation_changes_the_maps_not_the_egos(dataset, study, smoke):
    """``eval_set``: the same map seeds drawn from the changed level (every obstacle within
    the overrides), driven by the same jobs, none retrained; the table says which it is."""
    ordinary = G.evaluation_maps(smoke, 1, 3, 0, 1)
    harder = G.evaluation_maps(smoke, 1, 3, 0, 1, HARDER)
    assert [m.seed for m in harder] == [m.seed for m in ordinary]  # paired by map
    for a, b in zip(ordinary, harder, strict=True):
        assert ((b.free_width >= 2.8) & (b.free_width <= 2.9)).all()
        assert ((a.free_width >= 3.2) & (a.free_width <= 3.4)).all()
        gaps = b.obstacle_s[1:, 0] - b.obstacle_s[:-1, 1]
        assert ((gaps >= 30 - 1e-6) & (gaps <= 32 + 1e-6)).all()
    assert G.evaluation_spec(smoke, HARDER).spec_hash() != smoke.spec_hash()
    assert G.evaluation_spec(smoke, []) is smoke
    _, record = study
    jobs = {(r["method"], r["mode"], r["seed"]): r["dir"] for r in record["runs"]}
    files = [dataset / d / ("bc.json" if k[1] == "warm-start" else "job.json")
             for k, d in jobs.items()]  # fmt: skip
    mtimes = [p.stat().st_mtime_ns for p in files]
    rows, rec = G.ego_study(dataset, None, **HARDER_STUDY)
    assert [p.stat().st_mtime_ns for p in files] == mtimes  # reused, none retrained
    assert all(jobs[(r["method"], r["mode"], r["seed"])] == r["dir"] for r in rec["runs"])
    assert {r["method"] for r in rows} == {"ippo", "mappo", "mfpo", "clone", "ours"}
    name = "eval-set " + "; ".join(HARDER)
    assert rec["evaluation"] == {"name": name, "overrides": HARDER}
    assert {r["evaluation"] for r in rows} == {name}
    assert {r["evaluation"] for r in study[0]} == {G.ORDINARY}
    md = G.table_markdown(rows, rec)
    assert md.splitlines()[0].endswith(f"(Table 1 protocol), evaluation {name}")
    assert "# Ego policies" in G.table_markdown(*study).splitlines()[0]
    assert "evaluation" not in G.table_markdown(*study).splitlines()[0]


@pytest.mark.parametrize(
    ("override", "path", "says"),
    [
        ("levels[0].obstacles.free_width_m=[2.9, 2.8]", "levels[0].obstacles.free_width_m",
         "low <= high"),
        ("levels[0].obstacles.free_width_m=[3.6, 3.7]", "levels[0].obstacles.free_width_m",
         "centre line open"),
        ("levels[0].obstacles.nope=1", "levels[0].obstacles.nope", "Extra inputs"),
        ("engine.dt_s=0.2", "engine.dt_s", "only a level's scenario"),
        ("levels[0].level=2", "levels[0].level", "only a level's scenario"),
        ("levels[1].horizon_steps=300", "levels[1].horizon_steps", "is level 3, which this"),
    ],
)  # fmt: skip
def test_a_bad_evaluation_override_is_a_one_line_error(dataset, override, path, says):
    with pytest.raises(SpecError, match=r"^--eval-set: " + re.escape(path) + ": .*" + says):
        G.ego_study(dataset, None, [1], episodes=2, eval_set=[override])
    r = CliRunner().invoke(app, ["ego", "eval", str(dataset), "--level", "1", "--eval-set",
                                 override])  # fmt: skip
    assert r.exit_code != 0 and "Traceback" not in r.output
    [line] = [x for x in r.output.splitlines() if x.strip()]
    assert line.startswith(f"--eval-set: {path}: ") and says in line


def test_missing_inputs_are_clear_errors(dataset, tmp_path):
    bare = tmp_path / "bare"  # a dataset's manifest without its population
    bare.mkdir()
    shutil.copy(dataset / "manifest.json", bare / "manifest.json")
    with pytest.raises(G.EgoError, match=r"population/level=1/.*pemn-datagen"):
        G.train_ego(bare, None, 1, "reactive", BUDGET)
    with pytest.raises(G.EgoError, match="unknown level 6"):
        G.ego_study(dataset, None, [1, 6], episodes=2)
    with pytest.raises(G.EgoError, match="unknown training traffic 'x'"):
        G.ego_study(dataset, None, [1], traffics=["x"], episodes=2)


def test_cli_ego(dataset, study, tmp_path, monkeypatch):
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
    r = run("eval", str(dataset), "--level", "1", "--traffic", "nope")
    assert r.exit_code != 0 and "unknown training traffic 'nope'" in r.output
    r = run("train", str(dataset), "--level", "4")
    assert r.exit_code != 0 and "unknown level 4" in r.output
    r = run("train", str(dataset), "--level", "3", "--budget", "200", "--traffic", "rule")
    assert r.exit_code == 0 and "wrote" in r.output and "ego-rule-replay-" in r.output
    r = run("train", str(dataset), "--level", "3", "--budget", "200", "--traffic", "rule")
    assert r.exit_code == 0 and "finished already" in r.output
    out = tmp_path / "table.csv"
    monkeypatch.chdir(dataset.parent)  # the dataset by a relative path, as the README writes it
    r = run("eval", dataset.name, "--level", "1", "--episodes", "2", "--budget", str(BUDGET),
            "--train-seed", "0", "--traffic", "grid", "--mode", "replay", "--held-out",
            "erratic", "--held-out", "mixed", "--out", str(out))  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "| ours (replay) |" in r.stdout and out.with_suffix(".md").is_file()
    assert "## Cross-play: training traffic against held-out partners" in r.stdout
    assert "NaN" not in out.with_suffix(".json").read_text()  # one seed: no spread, as null
    with out.open() as f:
        rows = list(csv.DictReader(f))
    # the three baselines, the warm start and ours, against 5 traffics and 2 held-out partners
    assert len(rows) == 5 * 7 and {r["level"] for r in rows} == {"1"}
    assert {r["group"] for r in rows} == {"grid", "baselines", "erratic", "mixed"}
    assert all(r["episodes"] == "2" and r["seeds"] == "1" for r in rows)
    assert {r["evaluation"] for r in rows} == {"ordinary"}
    r = run("eval", dataset.name, "--level", "1", "--full", "--mode", "replay")
    assert r.exit_code == 2 and "--full and --mode" in r.output
    # the same jobs on a harder evaluation: said in every row and in the title; with no
    # --mode, replay egos only (the default; --full adds the reactive ones)
    r = run("eval", dataset.name, "--level", "1", "--episodes", "2", "--budget", str(BUDGET),
            "--train-seed", "0", "--traffic", "grid", "--held-out", "none",
            "--eval-set", HARDER[0], "--out", str(tmp_path / "harder.csv"))  # fmt: skip
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "harder.json").read_text())["modes"] == ["replay"]
    assert f"(Table 1 protocol), evaluation eval-set {HARDER[0]}" in r.stdout
    with (tmp_path / "harder.csv").open() as f:
        assert {r["evaluation"] for r in csv.DictReader(f)} == {f"eval-set {HARDER[0]}"}
    r = run("eval", dataset.name, "--level", "1", "--held-out", "chaos")
    assert r.exit_code != 0 and "unknown partner group 'chaos'" in r.output


def test_default_table_goes_into_the_report(dataset, study):
    """``ego eval`` without --out writes DATASET/ego/table.csv and re-renders the report with
    a Table 1 section: the figure, per method the mean over the personality traffic beside
    the paper's rows, and the ablation table."""
    r = CliRunner().invoke(app, ["ego", "eval", str(dataset), "--level", "1", "--episodes", "3",
                                 "--budget", str(BUDGET), "--train-seed", "0", "--traffic",
                                 "grid", "--mode", "replay"])  # fmt: skip
    assert r.exit_code == 0, r.output
    with (dataset / "ego" / "table.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r["traffic"] in ("0.0", "1.0")]
    page = (dataset / "report" / "index.html").read_text()
    assert '<section id="ego">' in page and 'src="ego_table1.png"' in page
    assert (dataset / "report" / "ego_table1.png").stat().st_size > 1000
    ours_mean = np.mean([float(r["success"]) for r in rows if r["method"] == "ours"])
    section = page[page.index('<table id="ego-level-1"') :]
    start = section.index("<td>ours (replay)</td>")
    ours_row = section[start : section.index("</tr>", start)]
    assert f">{ours_mean:.2f}<" in ours_row
    assert "<td>paper: ours</td>" in section  # the paper's rows beside ours
    ablation = page[page.index('<table id="ego-ablation-level-1"') :]
    assert "<td>grid</td><td>replay</td>" in ablation[: ablation.index("</table>")]
    cross = page[page.index('<table id="ego-crossplay-level-1"') :]
    assert "<th>held-out mean</th>" in cross[: cross.index("</table>")]
    assert '<table id="ego-comparisons-level-1"' in page


def test_ego_outcomes_are_the_ego_cars(dataset, smoke):
    """Every ego ends with a final status and the cell's counts add up."""
    from pemn_datagen.sim.rollout import held_out_maps

    traffic = G.load_traffic(dataset, smoke, 3, ["mfpo"])[0]
    maps = held_out_maps(smoke, 3, 6, seed=1)
    res = G.run_cell(smoke, 3, maps, traffic.policy, traffic)
    assert res.episodes == 6 and sum(res.counts.values()) == 6
    assert set(res.counts) == {codes.OUTCOME_NAMES[c] for c in codes.ENDED}


def test_traffic_filter_matches_float32_alphas():
    """The tables hold alphas as float32 (0.4 is 0.4000000059604645 there)."""
    df = pl.DataFrame(
        {"policy_left": ["pemn", "pemn", "rule", "ippo"],
         "policy_right": ["pemn", "pemn", "rule", "ippo"],
         "alpha_left": [0.4, 0.4, 0.4, 1.0], "alpha_right": [0.4, 0.6, 0.4, 1.0]},
        schema_overrides={"alpha_left": pl.Float32, "alpha_right": pl.Float32},
    )  # fmt: skip
    assert df.filter(G.traffic_filter("0.4")).height == 1
    assert df.filter(G.traffic_filter("grid")).height == 2
    assert df.filter(G.traffic_filter("rule")).height == 1
    assert df.filter(G.traffic_filter("ippo")).height == 1
