"""The rollout primitive: held-out maps per split, one end's cars alone, outcome counts."""

from __future__ import annotations

import numpy as np

from pemn_datagen.sim import codes
from pemn_datagen.sim.rollout import held_out_maps, rollout, solo
from pemn_datagen.sim.rule import RuleDriver


def test_held_out_maps_are_reproducible_and_disjoint_by_split(smoke):
    a = held_out_maps(smoke, 1, 5, seed=3, split="test")
    b = held_out_maps(smoke, 1, 5, seed=3, split="test")
    v = held_out_maps(smoke, 1, 5, seed=3, split="val")
    assert [m.seed for m in a] == [m.seed for m in b]
    assert not {m.seed for m in a} & {m.seed for m in v}
    assert all(np.array_equal(x.obstacles, y.obstacles) for x, y in zip(a, b, strict=True))


def test_solo_keeps_one_end_only(smoke):
    maps = held_out_maps(smoke, 1, 3)
    for end, sign in (("left", 1), ("right", -1)):
        for m in solo(maps, end):
            assert m.present.any()
            assert np.all(m.present == (np.sign(m.direction) == sign))


def test_outcomes_count_what_the_rollout_returns(smoke):
    maps = held_out_maps(smoke, 1, 12)
    status, present, steps = rollout(smoke, 1, maps, RuleDriver(), threads=1)
    got = rollout(smoke, 1, maps, RuleDriver(), threads=1)
    out = got.outcomes()
    assert np.array_equal(got.status, status)  # deterministic
    assert out.episodes == 12 and out.agents == int(present.sum())
    for code in (codes.GOAL, codes.COLLISION, codes.OFFROAD, codes.DEADLOCK, codes.TIMEOUT):
        assert out.counts[codes.OUTCOME_NAMES[code]] == int(((status == code) & present).sum())
    assert sum(out.counts.values()) == out.agents  # every present car ended one way
    assert out.all_goal == int(got.all_goal().sum())
    assert np.array_equal(got.all_goal(), np.all((status == codes.GOAL) | ~present, axis=1))
    assert out.mean_steps == float(steps.mean()) and (steps > 0).all()
    assert 0.0 <= out.episode_success <= 1.0
