from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pemn_datagen.rl.checkpoints import load_policy
from pemn_datagen.rl.evaluate import evaluate
from pemn_datagen.rl.jobs import plan
from pemn_datagen.rl.nets import Critic
from pemn_datagen.rl.population import train_population
from pemn_datagen.rl.ppo import Trainer, gae
from pemn_datagen.sim.rule import prior_config
from pemn_datagen.spec import SelectSpec
from pemn_datagen.stats import alpha_trend, by_alpha

ROOT = Path(__file__).resolve().parents[2]


def test_gae_matches_a_plain_loop():
    rng = np.random.default_rng(0)
    T, gamma, lam = 7, 0.9, 0.8
    rew = rng.normal(size=T)
    val = rng.normal(size=T + 1)
    done = np.array([0, 0, 1, 0, 0, 0, 0], bool)
    valid = np.array([1, 1, 1, 0, 1, 1, 1], bool)  # absent at t=3 (between episodes)
    expect = np.zeros(T)
    nxt = 0.0
    for t in reversed(range(T)):
        if not valid[t]:
            nxt = 0.0
            continue
        nonterm = 0.0 if done[t] else 1.0
        delta = rew[t] + gamma * val[t + 1] * nonterm - val[t]
        nxt = delta + gamma * lam * nonterm * nxt
        expect[t] = nxt
    shape = (T, 1, 1, 1)
    got = gae(
        torch.tensor(rew, dtype=torch.float64).reshape(shape),
        torch.tensor(val, dtype=torch.float64).reshape(T + 1, 1, 1, 1),
        torch.tensor(done).reshape(T, 1, 1),
        torch.tensor(valid).reshape(T, 1, 1),
        gamma,
        lam,
    )
    assert got.reshape(T).numpy() == pytest.approx(expect)


@pytest.mark.parametrize("algo", ["pemn", "ippo", "mappo", "mfpo"])
def test_critics_see_only_valid_cars(algo):
    torch.manual_seed(0)
    crit = Critic(algo, obs_dim=5, n_agents=3, hidden=[8, 8], cond=algo == "pemn")
    obs = torch.randn(4, 3, 5)
    valid = torch.tensor([[1, 1, 0]] * 4, dtype=torch.bool)
    act = torch.randn(4, 3, 2)
    alpha = torch.rand(4, 3)
    v = crit(obs, valid, act, alpha)
    assert v.shape == (4, 3, 2 if algo == "pemn" else 1)
    assert (v[:, 2] == 0).all()
    obs2, act2 = obs.clone(), act.clone()
    obs2[:, 2] += 100.0  # an absent car's observation must not matter
    act2[:, 2] += 100.0
    assert torch.equal(crit(obs2, valid, act2, alpha), v)
    if algo != "ippo":  # the centralised / cooperative critics do read the others
        obs3 = obs.clone()
        obs3[:, 1] += 1.0
        assert not torch.allclose(crit(obs3, valid, act, alpha)[:, 0], v[:, 0])


def test_pemn_fits_two_streams(smoke):
    tr = Trainer(smoke, 1, "pemn", alphas=(0.2, 0.2), seed=0, num_envs=4)
    buf = tr.collect()
    assert buf["rew"].shape[-1] == 2
    stats = tr.update(buf)
    assert np.isfinite(list(stats.values())).all()


def test_training_is_deterministic(smoke, tmp_path):
    """Same spec, seed and threads: the same checkpoint bytes."""
    jobs = [j for j in plan(smoke, [1], [(0.2, 0.8)], ["pemn"])]
    a = train_population(smoke, tmp_path / "a", jobs)
    b = train_population(smoke, tmp_path / "b", jobs)
    for name in a:
        assert a[name].name == b[name].name  # same config hash
        pa, pb = (a[name] / "policy.pt").read_bytes(), (b[name] / "policy.pt").read_bytes()
        assert pa == pb, name


def test_train_cli_writes_resumable_jobs_and_safe_checkpoints(tmp_path):
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "pemn_datagen.cli", "train", "specs/smoke.yaml", "--level", "1",
           "--pair", "0.0,1.0", "--algo", "pemn", "--algo", "ippo", "--out", str(out)]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    dirs = sorted((out / "population" / "level=1").iterdir())
    names = [p.name.rsplit("-", 1)[0] for p in dirs]
    # the two warm starts (one per actor kind), then the jobs
    assert names == ["bc-conditioned", "bc-plain", "ippo", "pemn-0.0-1.0", "pemn-base"]
    for d in dirs[2:]:
        meta = json.loads((d / "job.json").read_text())
        assert meta["agent_steps"] >= meta["job"]["budget"]
        assert (d / "curve.parquet").is_file()
        pol = load_policy(d)
        assert pol.algo == meta["policy"]["algo"]
    r2 = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r2.returncode == 0 and r2.stdout.count("skipped (done)") == 3, r2.stdout
    bad = subprocess.run(cmd[:5] + ["--pair", "0.5,1.5"], capture_output=True, text=True,
                         cwd=ROOT, timeout=60)  # fmt: skip
    assert bad.returncode == 2 and "--pair: personality must lie in [0, 1]" in bad.stderr
    # the grid over the trained population: the fine-tuned pair drives (0, 1), the base the rest
    js = tmp_path / "grid" / "level1.json"
    g = subprocess.run([sys.executable, "-m", "pemn_datagen.cli", "grid", "specs/smoke.yaml",
                        "--level", "1", "--episodes", "3", "--out", str(out), "--json", str(js)],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)  # fmt: skip
    assert g.returncode == 0, g.stderr
    assert "1 of 4 pairs fine-tuned" in g.stdout and "trend:" in g.stdout, g.stdout
    lv = json.loads(js.read_text())["levels"]["1"]
    assert [s.rsplit("-", 1)[0] for s in lv["sources"]] == [
        "pemn-base", "pemn-0.0-1.0", "pemn-base", "pemn-base"]  # fmt: skip
    coll, se = np.array(lv["collision"]), np.array(lv["collision_se"])
    assert coll.shape == se.shape == (2, 2) and ((coll >= 0) & (coll <= 1)).all()
    assert lv["collision_by_alpha"] == pytest.approx(by_alpha(coll))
    assert lv["collision_slope"] == pytest.approx(alpha_trend([0.0, 1.0], coll, se)[0])
    bad = subprocess.run([sys.executable, "-m", "pemn_datagen.cli", "grid", "specs/smoke.yaml",
                          "--out", str(out), "--json", str(tmp_path)],
                         capture_output=True, text=True, cwd=ROOT, timeout=60)  # fmt: skip
    assert bad.returncode == 2 and "--json: " in bad.stderr and "Traceback" not in bad.stderr


def test_evaluate_rule_and_policies(smoke):
    out = evaluate(smoke, 1, ["rule", "rule"], [0.5, 0.5], episodes=6)
    assert out.episodes == 6 and out.agents == 12
    assert sum(out.counts.values()) == 12
    with pytest.raises(ValueError, match="drivers, alphas: need one per car"):
        evaluate(smoke, 1, ["rule"], [0.5], episodes=2)


def test_the_conditioned_clone_settings_key_pemn_jobs_only(spec):
    """Changing ``training.bc_prior`` or ``training.bc_samples_conditioned`` retrains the PeMN
    jobs of the levels it changes, not the baselines; unset, the count is bc_samples and the
    key is the one from before the setting existed."""
    from pemn_datagen.rl.jobs import baseline_job, job_key

    tr = spec.training
    n = tr.bc_samples
    prior = tr.bc_prior.model_copy(update={"strength": 0.0})

    def with_(**change):
        return spec.model_copy(update={"training": tr.model_copy(update=change)})

    def base_key(s, level):
        return job_key(s, plan(s, [level], algos=["pemn"])[0], None)

    unset, every, level3 = with_(bc_samples_conditioned=None), with_(
        bc_samples_conditioned=n + 1), with_(bc_samples_conditioned={3: n + 1})  # fmt: skip
    for other in (with_(bc_prior=prior), every, level3):
        for algo in ("ippo", "mappo", "mfpo"):
            job = baseline_job(spec, 3, algo)
            assert job_key(unset, job, None) == job_key(other, job, None)
        assert base_key(unset, 3) != base_key(other, 3)
    # a per-level count keys its own level only, as the same count for every level does
    assert base_key(level3, 3) == base_key(every, 3)
    assert base_key(level3, 1) == base_key(unset, 1) == base_key(with_(bc_samples_conditioned=n), 1)
    assert unset.training.clone_samples(True, 3) == unset.training.clone_samples(False, 3) == n
    assert level3.training.clone_samples(True, 3) == n + 1
    assert level3.training.clone_samples(True, 1) == level3.training.clone_samples(False, 3) == n


def test_car_rows_gathers_a_minibatchs_valid_cars_in_mask_order():
    """The update gathers each minibatch's cars from a table of valid cars built once; the rows
    must be the cars (and the order) that boolean-masking the minibatch gives."""
    from pemn_datagen.rl.ppo import car_rows

    g = torch.Generator().manual_seed(0)
    valid = torch.rand(50, 3, generator=g) < 0.6
    x = torch.randn(50, 3, 4, generator=g)  # a per-car quantity, env rows x cars
    table = x[valid]  # the valid cars, row-major
    rows_of = car_rows(valid)
    assert (rows_of[~valid] == -1).all()
    for idx in (torch.randperm(50, generator=g)[:17], torch.tensor([3, 3, 0]), torch.arange(50)):
        r = rows_of.index_select(0, idx).reshape(-1)
        r = r[r >= 0]
        assert torch.equal(table.index_select(0, r), x[idx][valid[idx]])
    assert (car_rows(torch.zeros(4, 2, dtype=torch.bool)) == -1).all()


@pytest.mark.parametrize("algo", ["pemn", "ippo", "mappo", "mfpo", "ego"])
def test_critic_heads_on_gathered_rows_equal_the_minibatch_forward(algo):
    """What the update computes (the heads on rows gathered from inputs built once for the
    rollout) is bit for bit what the critic gives the minibatch's env rows, for every critic
    the trainer is given (the ego's included)."""
    from pemn_datagen.ego import EgoCritic
    from pemn_datagen.rl.ppo import car_rows

    g = torch.Generator().manual_seed(1)
    n, cars, dim = 40, 3, 6
    obs, act = torch.randn(n, cars, dim, generator=g), torch.randn(n, cars, 2, generator=g)
    valid, alpha = torch.rand(n, cars, generator=g) < 0.7, torch.rand(n, cars, generator=g)
    if algo == "ego":
        critic = EgoCritic(dim, cars, [16, 16])
    else:
        critic = Critic(algo, dim, cars, [16, 16], cond=algo == "pemn")
    with torch.no_grad():
        table = critic.inputs(obs, valid, act, alpha, valid.reshape(-1).nonzero().squeeze(1))
        for idx in (torch.randperm(n, generator=g)[:13], torch.tensor([5])):
            r = car_rows(valid).index_select(0, idx).reshape(-1)
            got = critic.heads(*(x.index_select(0, r[r >= 0]) for x in table))
            m = valid[idx]
            want = critic(obs[idx], m, act[idx], alpha[idx])[m]
            assert got.shape == want.shape and torch.equal(got, want)


def test_a_diverged_policy_stops_the_update_with_a_clear_error(smoke):
    tr = Trainer(smoke, 1, "ippo", seed=0, num_envs=4)
    with torch.no_grad():
        tr.policy.critic.v[0].weight.fill_(float("nan"))
    with pytest.raises(FloatingPointError, match="iteration 0: the loss is nan.*diverged"):
        tr.train(1)


def test_pair_success_batches_pairs_as_one_rollout_each_would(smoke):
    """pair_success runs every pair in one batch; each pair's share equals the per-pair
    evaluation on the same maps (the rule driver with the personality prior)."""
    from pemn_datagen.rl.evaluate import pair_success, policy_fn
    from pemn_datagen.sim.rollout import held_out_maps, run_episodes

    pairs = [(0.0, 0.0), (1.0, 1.0), (0.0, 1.0)]
    got = pair_success(smoke, 1, "rule", pairs, episodes=12, seed=0, split="val")
    maps = held_out_maps(smoke, 1, 12, seed=0, split="val")
    drive = policy_fn(["rule", "rule"], prior_config(smoke.training.bc_prior, 1))
    for share, pair in zip(got, pairs, strict=True):
        o = run_episodes(smoke, 1, maps, drive, alphas=np.array(pair)[None])
        assert share == pytest.approx(o.episode_success), pair
    assert got.shape == (3,) and 0.0 < got.mean() <= 1.0


def test_checkpoint_selection_keeps_the_best_validation_checkpoint(smoke, tmp_path):
    """With training.select, the base and each pair keep the checkpoint with the best
    validation success; the saved policy is that checkpoint (its score, re-measured, is the
    chosen candidate's), and the job records every candidate."""
    from pemn_datagen.rl.evaluate import pair_success

    spec = smoke.model_copy(update={"training": smoke.training.model_copy(update={
        "select": SelectSpec(every_iters=1, episodes=4, pair_episodes=8,
                             pair_max_budget_agent_steps=6000)})})  # fmt: skip
    dirs = train_population(spec, tmp_path, plan(spec, [1], [(0.0, 1.0)], ["pemn"]))
    base = json.loads((dirs["level1/pemn-base"] / "job.json").read_text())["selection"]
    steps = [c["agent_steps"] for c in base["candidates"]]
    assert steps[0] == 0 and steps == sorted(steps) and len(steps) >= 3
    best = max(c["score"] for c in base["candidates"])
    chosen = [c for c in base["candidates"] if c["agent_steps"] == base["chosen_agent_steps"]]
    assert chosen and chosen[0]["score"] == best
    grid = spec.personality.alphas
    pol = load_policy(dirs["level1/pemn-base"])
    again = pair_success(spec, 1, pol, [(a, b) for a in grid for b in grid], 4).mean()
    assert again == pytest.approx(best)
    pair = json.loads((dirs["level1/pemn-0.0-1.0"] / "job.json").read_text())["selection"]
    scores = {c["agent_steps"]: c["score"] for c in pair["candidates"]}
    assert scores[pair["chosen_agent_steps"]] == max(scores.values())
    # it stops at the rule driver's success (less the tolerance), or at the longest budget
    last = pair["candidates"][-1]
    assert max(scores.values()) >= pair["rule_score"] - 0.02 or last["agent_steps"] >= 6000
    again = pair_success(spec, 1, load_policy(dirs["level1/pemn-0.0-1.0"]), [(0.0, 1.0)], 8)[0]
    assert again == pytest.approx(max(scores.values()))


def test_checkpoint_selection_keys_pemn_jobs_only_and_only_when_set(spec):
    from pemn_datagen.rl.jobs import baseline_job, job_key

    sel = spec.model_copy(update={"training": spec.training.model_copy(
        update={"select": SelectSpec()})})  # fmt: skip
    off = spec.model_copy(update={"training": spec.training.model_copy(update={"select": None})})
    for algo in ("ippo", "mappo", "mfpo"):
        job = baseline_job(spec, 1, algo)
        assert job_key(sel, job, None) == job_key(off, job, None)
    base, pair = plan(spec, [1], algos=["pemn"])[:2]
    assert job_key(sel, base, None) != job_key(off, base, None)
    # a pair-only setting retrains the pairs, not the base
    longer = spec.model_copy(update={"training": spec.training.model_copy(
        update={"select": SelectSpec(pair_max_budget_agent_steps=10**6)})})  # fmt: skip
    assert job_key(longer, base, None) == job_key(sel, base, None)
    assert job_key(longer, pair, "k") != job_key(sel, pair, "k")


def test_over_accel_weight_keys_the_clones_and_jobs_of_its_levels_only(spec, tmp_path):
    """``training.bc_over_accel_weight`` {1: w} retrains level 1's clones and jobs (PeMN and
    baselines) and nothing on other levels; a weight of 1 is the key from before it existed."""
    from pemn_datagen.rl.clone import clone_dir
    from pemn_datagen.rl.jobs import baseline_job, job_key
    from pemn_datagen.rl.ppo import Policy

    def with_(weight):
        return spec.model_copy(update={"training": spec.training.model_copy(
            update={"bc_over_accel_weight": weight})})  # fmt: skip

    unset, one, level1 = with_(1.0), with_({1: 1.0}), with_({1: 10.0})
    assert level1.training.over_accel_weight(1) == 10.0
    assert level1.training.over_accel_weight(3) == 1.0 == unset.training.over_accel_weight(1)
    for level, changed in ((1, True), (3, False)):
        jobs = plan(spec, [level], algos=["pemn"])[:1] + [
            baseline_job(spec, level, a) for a in ("ippo", "mappo", "mfpo")]  # fmt: skip
        for job in jobs:
            assert job_key(one, job, None) == job_key(unset, job, None)
            assert (job_key(level1, job, None) != job_key(unset, job, None)) is changed
        for cond in (True, False):
            pol = Policy("pemn" if cond else "ippo", 8, 2, [16], cond, -0.5)
            same = clone_dir(unset, level, pol, tmp_path)
            assert clone_dir(one, level, pol, tmp_path) == same
            assert (clone_dir(level1, level, pol, tmp_path) != same) is changed


def test_over_accel_weight_makes_the_clone_err_toward_braking(smoke):
    """Weighing the clone's over-acceleration moves its remaining acceleration error from
    accelerating harder than the rule driver toward braking harder, on states the rule
    driver visits (the same start, samples and passes for both fits)."""
    from pemn_datagen.rl.ppo import Policy, behaviour_clone
    from pemn_datagen.sim import kernels as K
    from pemn_datagen.sim.engine import NarrowRoadEngine
    from pemn_datagen.sim.rule import RuleDriver

    eng = NarrowRoadEngine(smoke, 1, 16, seed=7, threads=1)
    obs, rule = eng.reset(), RuleDriver()
    xs, ys = [], []
    for _ in range(150):
        valid = eng.status == K.IN_PLAY
        label = rule(eng)
        xs.append(obs[valid].copy())
        ys.append(label[valid, 0].copy())
        obs = eng.step(label).obs
    x, y = np.concatenate(xs), np.concatenate(ys)
    errors = {}
    for weight in (1.0, 10.0):
        torch.manual_seed(0)
        pol = Policy("ippo", eng.obs_dim, eng.num_agents, [16, 16], False, -0.5)
        behaviour_clone(smoke, 1, pol, 6000, 4, seed=0, num_envs=16, rounds=2,
                        over_accel_weight=weight)  # fmt: skip
        err = pol.act(x, np.zeros(len(x)))[:, 0] - y
        errors[weight] = (np.maximum(err, 0).mean(), np.maximum(-err, 0).mean())
    assert errors[10.0][0] < errors[1.0][0]  # less accelerating harder than the rule
    assert errors[10.0][1] > errors[1.0][1]  # at the price of braking harder


def test_oncoming_min_keys_the_conditioned_clone_and_pemn_jobs_of_its_levels_only(spec, tmp_path):
    """``training.bc_prior.oncoming_min_mps`` {1: v} changes the rule driver that level 1's
    conditioned clone imitates: it retrains that clone and level 1's PeMN jobs, not the
    baselines (their clone has no prior) and nothing on other levels; 0.5 is the key from
    before the setting existed."""
    from pemn_datagen.rl.clone import clone_dir
    from pemn_datagen.rl.jobs import baseline_job, job_key
    from pemn_datagen.rl.ppo import Policy

    def with_(value):
        prior = spec.training.bc_prior.model_copy(update={"oncoming_min_mps": value})
        return spec.model_copy(update={"training": spec.training.model_copy(
            update={"bc_prior": prior})})  # fmt: skip

    unset, default, level1 = with_(0.5), with_({1: 0.5}), with_({1: 8.0})
    assert prior_config(level1.training.bc_prior, 1).oncoming_min_mps == 8.0
    assert prior_config(level1.training.bc_prior, 3).oncoming_min_mps == 0.5
    for level in (1, 3):
        pemn = plan(spec, [level], algos=["pemn"])[:1]
        base = [baseline_job(spec, level, a) for a in ("ippo", "mappo", "mfpo")]
        for job in pemn + base:
            assert job_key(default, job, None) == job_key(unset, job, None)
            changed = level == 1 and job.algo == "pemn"
            assert (job_key(level1, job, None) != job_key(unset, job, None)) is changed
        for cond in (True, False):
            pol = Policy("pemn" if cond else "ippo", 8, 2, [16], cond, -0.5)
            same = clone_dir(unset, level, pol, tmp_path)
            assert clone_dir(default, level, pol, tmp_path) == same
            assert (clone_dir(level1, level, pol, tmp_path) != same) is (level == 1 and cond)


def test_bc_anchor_keys_every_job_of_its_levels_only(spec, tmp_path):
    """``training.bc_anchor`` {1: w} retrains level 1's jobs (PeMN and baselines: the anchor
    is part of the PPO core), not its clones (they are fitted before PPO) and nothing on
    other levels; 0 is the key from before the setting existed."""
    from pemn_datagen.rl.clone import clone_dir
    from pemn_datagen.rl.jobs import baseline_job, job_key
    from pemn_datagen.rl.ppo import Policy

    def with_(weight):
        return spec.model_copy(update={"training": spec.training.model_copy(
            update={"bc_anchor": weight})})  # fmt: skip

    unset, zero, level1 = with_(0.0), with_({1: 0.0}), with_({1: 10.0})
    assert level1.training.anchor_coef(1) == 10.0
    assert level1.training.anchor_coef(3) == 0.0 == unset.training.anchor_coef(1)
    for level, changed in ((1, True), (3, False)):
        jobs = plan(spec, [level], algos=["pemn"])[:2] + [
            baseline_job(spec, level, a) for a in ("ippo", "mappo", "mfpo")]  # fmt: skip
        for job in jobs:
            assert job_key(zero, job, None) == job_key(unset, job, None)
            assert (job_key(level1, job, None) != job_key(unset, job, None)) is changed
        for cond in (True, False):
            pol = Policy("pemn" if cond else "ippo", 8, 2, [16], cond, -0.5)
            assert clone_dir(level1, level, pol, tmp_path) == clone_dir(unset, level, pol, tmp_path)
    # from scratch a base or a baseline has no warm start to hold: the weight does nothing
    scratch = {"warm_start": "none"}
    unset_s, level1_s = (sp.model_copy(update={"training": sp.training.model_copy(
        update=scratch)}) for sp in (unset, level1))  # fmt: skip
    base, pair = plan(spec, [1], algos=["pemn"])[:2]
    assert job_key(level1_s, base, None) == job_key(unset_s, base, None)
    assert job_key(level1_s, pair, "parent") != job_key(unset_s, pair, "parent")


def test_bc_anchor_holds_the_actor_near_its_warm_start(smoke):
    """The same PPO updates (same seed, rollouts and learning rate) move the actor's mean
    action away from where it started; with a heavy anchor much less, the anchor itself stays
    put, and the update reports the squared distance it penalised (0 for an actor that does
    not move: each car is compared with its own anchored action)."""

    def drift(weight: float, lr: float = 0.01) -> tuple[float, float]:
        ppo = smoke.training.ppo.model_copy(
            update={"lr": lr, "lr_schedule": "constant", "value_warmup_iters": 0})  # fmt: skip
        tr_spec = smoke.training.model_copy(update={"bc_anchor": weight, "ppo": ppo})
        sp = smoke.model_copy(update={"training": tr_spec})
        trainer = Trainer(sp, 1, "pemn", alphas=(0.2, 0.8), seed=0, num_envs=8)
        with torch.no_grad():  # a warm start whose mean action is far from 0 and varies
            out = trainer.policy.actor.mean[-1]
            out.weight.mul_(30.0)
            out.bias.copy_(torch.tensor([0.3, -0.2]))
        start = {k: v.clone() for k, v in trainer.policy.state_dict().items()}
        trainer.set_anchor()
        buf = trainer.collect()
        anchored = 0.0
        for _ in range(3):
            anchored = trainer.update(buf)["anchor"]
        pol = trainer.policy
        obs = pol.norm(torch.from_numpy(buf["obs"][buf["valid"]]))
        alpha = torch.from_numpy(buf["alpha"][buf["valid"]])
        with torch.no_grad():
            now = pol.actor(obs, alpha)
            pol.load_state_dict(start)
            before = pol.actor(obs, alpha)
        if trainer.anchor is not None:  # the anchor itself never moves
            held = trainer.anchor.state_dict()
            assert all(torch.equal(v, start[f"actor.mean.{k}"]) for k, v in held.items())
        return float(((now - before) ** 2).sum(-1).mean()), anchored

    free, free_reported = drift(0.0)
    held, held_reported = drift(100.0)
    assert free > 0 and free_reported == 0.0
    assert held < 0.2 * free
    assert held_reported > 0.0
    # an actor that does not move is at distance 0 from its anchor, car by car
    assert drift(100.0, lr=1e-12)[1] < 1e-8


def test_bc_candidates_key_the_pemn_jobs_of_its_levels_only(spec, tmp_path):
    """``training.bc_candidates`` {1: k} retrains level 1's PeMN base (a pair through its
    parent's key), not the baselines (their clone is fitted once), not the clones themselves
    (each candidate is cached as the clone of its own seed) and nothing on other levels; 1 is
    the key from before the setting existed."""
    from pemn_datagen.rl.clone import clone_dir
    from pemn_datagen.rl.jobs import baseline_job, job_key
    from pemn_datagen.rl.ppo import Policy

    def with_(k, episodes=100):
        return spec.model_copy(update={"training": spec.training.model_copy(
            update={"bc_candidates": k, "bc_candidate_episodes": episodes})})  # fmt: skip

    unset, one, level1 = with_(1), with_({1: 1}, 50), with_({1: 3})
    assert level1.training.clone_candidates(1) == 3
    assert level1.training.clone_candidates(3) == 1 == unset.training.clone_candidates(1)
    for level, changed in ((1, True), (3, False)):
        base, pair = plan(spec, [level], algos=["pemn"])[:2]
        assert job_key(one, base, None) == job_key(unset, base, None)
        assert (job_key(level1, base, None) != job_key(unset, base, None)) is changed
        assert job_key(level1, pair, "parent") == job_key(unset, pair, "parent")
        for job in [baseline_job(spec, level, a) for a in ("ippo", "mappo", "mfpo")]:
            assert job_key(level1, job, None) == job_key(unset, job, None)
        if changed:  # the number of validation episodes is part of the choice
            assert job_key(with_({1: 3}, 50), base, None) != job_key(level1, base, None)
        for cond in (True, False):
            pol = Policy("pemn" if cond else "ippo", 8, 2, [16], cond, -0.5)
            assert clone_dir(level1, level, pol, tmp_path) == clone_dir(unset, level, pol, tmp_path)


def test_bc_candidates_keep_the_best_clone_on_validation_maps(smoke, tmp_path):
    """With k candidates the warm start fits the clones of seeds seed x k ... seed x k + k - 1
    (cached as those seeds' clones), scores each on validation maps, and loads the one with
    the highest success; the scores are cached beside each clone, so a changed score changes
    the choice and the policy then holds that other clone's weights."""
    from pemn_datagen.rl.clone import clone_dir, warm_start
    from pemn_datagen.rl.ppo import Policy

    tr = smoke.training.model_copy(
        update={"bc_candidates": {1: 2}, "bc_candidate_episodes": 2, "seed": 3}
    )
    sp = smoke.model_copy(update={"training": tr})

    def fresh() -> Policy:
        torch.manual_seed(0)
        return Trainer(sp, 1, "pemn", alphas=None, seed=0, num_envs=8).policy

    pol = fresh()
    mse, record = warm_start(sp, 1, pol, tmp_path)
    seeds = [c["seed"] for c in record["candidates"]]
    assert seeds == [6, 7]  # seed 3 x 2 + (0, 1)
    dirs = {}
    for c in record["candidates"]:
        own = sp.model_copy(update={"training": tr.model_copy(update={"seed": c["seed"]})})
        d = clone_dir(own, 1, pol, tmp_path)
        assert d.name == c["clone"] and (d / "bc.json").is_file()
        dirs[c["seed"]] = d
    best = max(record["candidates"], key=lambda c: (c["success"], -c["collision"]))
    assert record["chosen"] == best["clone"]

    def holds(d) -> bool:
        state = torch.load(d / "actor.pt", weights_only=True)
        now = pol.state_dict()
        return all(torch.equal(v, now[k]) for k, v in state.items())

    assert holds(dirs[best["seed"]])
    # make the other candidate the best on record: the choice follows the cached scores
    other = next(c for c in record["candidates"] if c["clone"] != best["clone"])
    score_file = next(dirs[other["seed"]].glob("val-seed3-episodes2.json"))
    score_file.write_text(json.dumps({"success": 2.0, "collision": 0.0,
                                      "collision_by_alpha": [0.0, 0.0]}))  # fmt: skip
    pol = fresh()
    _, again = warm_start(sp, 1, pol, tmp_path)
    assert again["chosen"] == other["clone"]
    assert holds(dirs[other["seed"]]) and not holds(dirs[best["seed"]])
    # the baselines' alpha-blind clone is fitted once, as with the spec's own seed
    torch.manual_seed(0)
    plain = Trainer(sp, 1, "ippo", alphas=None, seed=0, num_envs=8).policy
    assert warm_start(sp, 1, plain, tmp_path)[1] is None
    assert (clone_dir(sp, 1, plain, tmp_path) / "bc.json").is_file()


def test_a_clone_depends_on_its_seed_only_not_on_the_policy_it_is_loaded_into(smoke, tmp_path):
    """A clone is cached by its seed, so its fit must start from the actor a Trainer of that
    seed starts with, also when it is fitted for another seed's base (a candidate)."""
    from pemn_datagen.rl.clone import _fit_clone
    from pemn_datagen.rl.ppo import behaviour_clone

    tr = smoke.training.model_copy(update={"seed": 3})
    sp = smoke.model_copy(update={"training": tr})
    own = Trainer(sp, 1, "pemn", alphas=None, seed=3, num_envs=8).policy  # the seed's start
    behaviour_clone(sp, 1, own, tr.bc_samples, tr.bc_epochs, seed=3, num_envs=8,
                    rounds=tr.bc_rounds)  # fmt: skip
    other = Trainer(sp, 1, "pemn", alphas=None, seed=0, num_envs=8).policy  # another start
    _fit_clone(sp, 1, other, tmp_path)
    want, got = own.state_dict(), other.state_dict()
    fitted = [k for k in want if k.startswith(("norm.", "actor.mean."))]
    assert fitted and all(torch.equal(want[k], got[k]) for k in fitted)
