"""Rollouts on held-out maps: rule drivers and policies, personality pairs in one batch."""

from __future__ import annotations

import numpy as np
import pytest

from pemn_datagen.rl.evaluate import evaluate
from pemn_datagen.sim.rule import prior_config


def test_evaluate_rule_and_policies(smoke):
    out = evaluate(smoke, 1, ["rule", "rule"], [0.5, 0.5], episodes=6)
    assert out.episodes == 6 and out.agents == 12
    assert sum(out.counts.values()) == 12
    with pytest.raises(ValueError, match="drivers, alphas: need one per car"):
        evaluate(smoke, 1, ["rule"], [0.5], episodes=2)


def test_pair_success_batches_pairs_as_one_rollout_each_would(smoke):
    """pair_success runs every pair in one batch; each pair's share equals the per-pair
    evaluation on the same maps (the rule driver with the personality prior)."""
    from pemn_datagen.rl.evaluate import pair_success, policy_fn
    from pemn_datagen.sim.rollout import held_out_maps, rollout

    pairs = [(0.0, 0.0), (1.0, 1.0), (0.0, 1.0)]
    got = pair_success(smoke, 1, "rule", pairs, episodes=12, seed=0, split="val")
    maps = held_out_maps(smoke, 1, 12, seed=0, split="val")
    drive = policy_fn(["rule", "rule"], prior_config(smoke.training.bc_prior, 1))
    for share, pair in zip(got, pairs, strict=True):
        o = rollout(smoke, 1, maps, drive, alphas=np.array(pair)[None]).outcomes()
        assert share == pytest.approx(o.episode_success), pair
    assert got.shape == (3,) and 0.0 < got.mean() <= 1.0
