"""PPO's core: GAE, the PeMN critic's two streams, determinism, a diverged update."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pemn_datagen.rl.ppo import Trainer, gae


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


def test_pemn_fits_two_streams(smoke):
    tr = Trainer(smoke, 1, "pemn", alphas=(0.2, 0.2), seed=0, num_envs=4)
    buf = tr.collect()
    assert buf["rew"].shape[-1] == 2
    stats = tr.update(buf)
    assert np.isfinite(list(stats.values())).all()


def test_a_diverged_policy_stops_the_update_with_a_clear_error(smoke):
    tr = Trainer(smoke, 1, "ippo", seed=0, num_envs=4)
    with torch.no_grad():
        tr.policy.critic.v[0].weight.fill_(float("nan"))
    with pytest.raises(FloatingPointError, match="iteration 0: the loss is nan.*diverged"):
        tr.train(1)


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


def test_the_anchor_decays_to_zero_over_its_agent_steps(smoke):
    """``training.bc_anchor_decay_agent_steps``: each iteration's anchor weight is
    ``bc_anchor`` x (1 - the job's agent-steps so far / the decay's), then 0 for good; the
    rollouts' anchor term is then 0."""
    ppo = smoke.training.ppo.model_copy(update={"value_warmup_iters": 0, "rollout_steps": 8})
    tr_spec = smoke.training.model_copy(update={
        "bc_anchor": 2.0, "bc_anchor_target": "rule", "bc_anchor_decay_agent_steps": 300,
        "ppo": ppo})  # fmt: skip
    trainer = Trainer(smoke.model_copy(update={"training": tr_spec}), 1, "pemn",
                      alphas=(0.2, 0.8), seed=0, num_envs=8)  # fmt: skip
    trainer.set_anchor()
    seen: list[tuple[int, float, float]] = []
    before = [0]

    def on_iter(st) -> None:
        seen.append((before[0], trainer.anchor_coef, st.extra["anchor"]))
        before[0] = trainer.agent_steps

    trainer.train(600, on_iter)
    assert len(seen) >= 4 and seen[0][1] == 2.0
    for steps, coef, _ in seen:
        assert coef == pytest.approx(2.0 * max(0.0, 1.0 - steps / 300))
    # past the decay: no anchor term, no teacher queried, and the distance not measured
    assert seen[-1][1] == 0.0 and math.isnan(seen[-1][2])
    assert "teach" not in trainer.collect()
    assert seen[0][2] > 0.0


def test_rule_anchor_pulls_the_actor_toward_the_rule_drivers_actions(smoke):
    """``bc_anchor_target: rule``: each rollout records the action the clone's rule driver
    (with the level's personality prior) takes in every state the policy visits, and the
    updates pull the actor's mean action toward it; with weight 0 nothing is recorded."""
    from pemn_datagen.sim.rule import RuleDriver, prior_config

    def trainer_for(weight: float) -> Trainer:
        ppo = smoke.training.ppo.model_copy(
            update={"lr": 0.01, "lr_schedule": "constant", "value_warmup_iters": 0})  # fmt: skip
        tr_spec = smoke.training.model_copy(
            update={"bc_anchor": weight, "bc_anchor_target": "rule", "ppo": ppo})  # fmt: skip
        sp = smoke.model_copy(update={"training": tr_spec})
        return Trainer(sp, 1, "pemn", alphas=(0.2, 0.8), seed=0, num_envs=8)

    trainer = trainer_for(100.0)
    trainer.set_anchor()
    assert trainer.anchor is None and trainer.teacher is not None
    first = RuleDriver(prior_config(smoke.training.bc_prior, 1))(trainer.eng).copy()
    buf = trainer.collect()
    valid0 = buf["valid"][0]
    np.testing.assert_array_equal(buf["teach"][0][valid0], first[valid0])
    pol = trainer.policy
    valid = buf["valid"][:-1]
    obs = pol.norm(torch.from_numpy(buf["obs"][:-1][valid]))
    alpha = torch.from_numpy(buf["alpha"][:-1][valid])
    teach = torch.from_numpy(buf["teach"][valid])

    def distance() -> float:
        with torch.no_grad():
            return float(((pol.actor(obs, alpha) - teach) ** 2).sum(-1).mean())

    before = distance()
    for _ in range(3):
        reported = trainer.update(buf)["anchor"]
    assert distance() < 0.5 * before
    assert reported > 0.0
    unanchored = trainer_for(0.0)
    unanchored.set_anchor()
    assert unanchored.teacher is None and "teach" not in unanchored.collect()


def test_reward_alpha_fixes_the_rewards_alpha_and_keeps_the_cars_own(smoke):
    """``training.reward_alpha`` (the ablation "prior only"): two selfish cars (alpha 1) get
    no cooperative reward, and with the reward's alpha fixed at 0.5 they do once they are
    near each other; the actor and the rollout still see each car's own alpha."""

    def coop_rewards(reward_alpha: float | None) -> tuple[float, np.ndarray]:
        tr_spec = smoke.training.model_copy(update={"reward_alpha": reward_alpha})
        sp = smoke.model_copy(update={"training": tr_spec})
        trainer = Trainer(sp, 1, "pemn", alphas=(1.0, 1.0), seed=0, num_envs=8)
        total, alphas = 0.0, []
        for _ in range(8):  # until the cars have met
            buf = trainer.collect()
            total += float(np.abs(buf["rew"][..., 1]).sum())
            alphas.append(buf["alpha"][buf["valid"]])
        return total, np.concatenate(alphas)

    own, own_alpha = coop_rewards(None)
    fixed, fixed_alpha = coop_rewards(0.5)
    assert own == 0.0 and fixed > 0.0
    assert (own_alpha == 1.0).all() and (fixed_alpha == 1.0).all()
