"""The warm start: the rule driver's clone, its candidates, its seed and its weights."""

from __future__ import annotations

import json

import numpy as np
import torch

from pemn_datagen.rl.ppo import Trainer


def test_over_accel_weight_makes_the_clone_err_toward_braking(smoke):
    """Weighing the clone's over-acceleration moves its remaining acceleration error from
    accelerating harder than the rule driver toward braking harder, on states the rule
    driver visits (the same start, samples and passes for both fits)."""
    from pemn_datagen.rl.ppo import Policy, behaviour_clone
    from pemn_datagen.sim import codes
    from pemn_datagen.sim.engine import NarrowRoadEngine
    from pemn_datagen.sim.rule import RuleDriver

    eng = NarrowRoadEngine(smoke, 1, 16, seed=7, threads=1)
    obs, rule = eng.reset(), RuleDriver()
    xs, ys = [], []
    for _ in range(150):
        valid = eng.status == codes.IN_PLAY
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
    from pemn_datagen.rl.clone import fit_clone
    from pemn_datagen.rl.ppo import behaviour_clone

    tr = smoke.training.model_copy(update={"seed": 3})
    sp = smoke.model_copy(update={"training": tr})
    own = Trainer(sp, 1, "pemn", alphas=None, seed=3, num_envs=8).policy  # the seed's start
    behaviour_clone(sp, 1, own, tr.bc_samples, tr.bc_epochs, seed=3, num_envs=8,
                    rounds=tr.bc_rounds)  # fmt: skip
    other = Trainer(sp, 1, "pemn", alphas=None, seed=0, num_envs=8).policy  # another start
    fit_clone(sp, 1, other, tmp_path)
    want, got = own.state_dict(), other.state_dict()
    fitted = [k for k in want if k.startswith(("norm.", "actor.mean."))]
    assert fitted and all(torch.equal(want[k], got[k]) for k in fitted)


def test_the_cosine_schedule_fits_another_clone_under_another_key(smoke, tmp_path):
    """``training.bc_lr_schedule: cosine`` decays the clone's step size: the same samples
    and passes fit other weights, cached under another key; ``constant`` keeps the key it
    had before the setting existed."""
    from pemn_datagen.rl.clone import clone_dir, fit_clone

    def fitted(schedule: str):
        # several passes a round: the first step of a round is at the full step size
        tr = smoke.training.model_copy(update={"bc_lr_schedule": schedule, "bc_epochs": 3})
        sp = smoke.model_copy(update={"training": tr})
        pol = Trainer(sp, 1, "pemn", seed=0, num_envs=4).policy
        fit_clone(sp, 1, pol, tmp_path)
        return clone_dir(sp, 1, pol, tmp_path), pol.actor.mean.state_dict()

    const_dir, const = fitted("constant")
    cos_dir, cos = fitted("cosine")
    assert const_dir != cos_dir and (cos_dir / "actor.pt").is_file()
    assert any(not torch.equal(const[k], cos[k]) for k in const)
    # a constant schedule is the key from before the setting: no "lr_schedule" entry
    sp = smoke.model_copy(update={"training": smoke.training.model_copy(update={"bc_epochs": 3})})
    pol = Trainer(sp, 1, "pemn", seed=0, num_envs=4).policy
    assert clone_dir(sp, 1, pol, tmp_path) == const_dir
