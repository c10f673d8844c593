from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pemn_datagen.data.record import record
from pemn_datagen.sim.rollout import held_out_maps, rollout, solo
from pemn_datagen.sim.rule import RuleConfig, RuleDriver, prior_config


@pytest.mark.parametrize("level", [1, 6])
def test_rule_drivers_solve_held_out_maps(spec, level):
    """The reference driver proves a level solvable: alone, and meeting an oncoming car.

    (The full 500-map table over all levels is `pemn-datagen rule-check`.)"""
    maps = held_out_maps(spec, level, 60)
    lone = rollout(spec, level, solo(maps), RuleDriver()).outcomes()
    assert lone.rate("goal") >= 0.98, lone.counts
    lone_r = rollout(spec, level, solo(maps, "right"), RuleDriver()).outcomes()
    assert lone_r.rate("goal") >= 0.98, lone_r.counts
    pair = rollout(spec, level, maps, RuleDriver()).outcomes()
    assert pair.episode_success >= 0.9, pair.counts
    assert pair.rate("deadlock") == 0.0


def test_someone_waits_when_they_meet(spec):
    """Two rule drivers take longer than one: the meeting is a real interaction."""
    maps = held_out_maps(spec, 2, 40)
    lone = rollout(spec, 2, solo(maps), RuleDriver()).outcomes()
    pair = rollout(spec, 2, maps, RuleDriver()).outcomes()
    assert pair.mean_steps > lone.mean_steps


def test_personality_prior_changes_who_yields_and_who_crashes(spec):
    """With the prior (``training.bc_prior``), selfish pairs collide more than cooperative
    ones, and in a mixed pair the cooperative car is the one that yields; at strength 0 alpha
    changes nothing."""
    maps = held_out_maps(spec, 3, 80)
    prior = RuleDriver(prior_config(spec.training.bc_prior, 3))
    coop = rollout(spec, 3, maps, prior, alphas=[0.0, 0.0]).outcomes()
    selfish = rollout(spec, 3, maps, prior, alphas=[1.0, 1.0]).outcomes()
    assert coop.rate("collision") == 0.0, coop.counts
    assert selfish.rate("collision") >= 0.1, selfish.counts

    def yields(driver, alphas):  # episodes in which the left / the right car yielded
        ids = [str(i) for i in range(len(maps))]
        al = np.array([alphas], np.float32)
        b = record(spec, 3, "test", maps, driver, al, ["rule"] * 2, [""] * 2, ids, threads=2)
        y = np.asarray(b.labels["yielder"]).astype(np.int64)
        return int((y == 0).sum()), int((y == 1).sum())

    left_coop = yields(prior, [0.0, 1.0])
    right_coop = yields(prior, [1.0, 0.0])
    assert left_coop[0] > 2 * left_coop[1], left_coop
    assert right_coop[1] > 2 * right_coop[0], right_coop
    blind = RuleDriver(RuleConfig(personality=0.0))
    assert yields(blind, [0.0, 1.0]) == yields(blind, [1.0, 0.0])


def test_a_car_giving_way_expects_a_clear_oncoming_car_to_keep_coming(spec):
    """``training.bc_prior.oncoming_min_mps``: on level 1, a cooperative car that timed a
    selfish car just leaving its obstacle at its swerving speed cut in front of it; expecting
    it to come on at cruise speed removes those collisions without making two cooperative
    cars wait for each other (the floor applies only to a car with no zone of its own left
    to give way at)."""
    maps = held_out_maps(spec, 1, 300)
    floor = spec.training.bc_prior.oncoming_min(1)
    assert floor > 0.5  # the default spec sets it on level 1
    base = dataclasses.replace(prior_config(spec.training.bc_prior, 1), oncoming_min_mps=0.5)
    now, before = RuleDriver(prior_config(spec.training.bc_prior, 1)), RuleDriver(base)
    for pair in ([1.0, 0.0], [0.0, 1.0]):
        old = rollout(spec, 1, maps, before, alphas=pair).outcomes()
        new = rollout(spec, 1, maps, now, alphas=pair).outcomes()
        assert old.counts["collision"] >= 4, old.counts  # measured: 10 and 10 cars
        assert new.counts["collision"] == 0, new.counts
    old = rollout(spec, 1, maps, before, alphas=[0.0, 0.0]).outcomes()
    new = rollout(spec, 1, maps, now, alphas=[0.0, 0.0]).outcomes()
    assert new.episode_success >= old.episode_success - 0.02, (old.counts, new.counts)
    assert new.counts["deadlock"] == 0, new.counts
