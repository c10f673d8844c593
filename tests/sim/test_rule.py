from __future__ import annotations

import pytest

from pemn_datagen.sim.rollout import held_out_maps, run_episodes, solo
from pemn_datagen.sim.rule import RuleDriver


@pytest.mark.parametrize("level", [1, 6])
def test_rule_drivers_solve_held_out_maps(spec, level):
    """The reference driver proves a level solvable: alone, and meeting an oncoming car.

    (The full 500-map table over all levels is `pemn-datagen rule-check`.)"""
    maps = held_out_maps(spec, level, 60)
    lone = run_episodes(spec, level, solo(maps), RuleDriver())
    assert lone.rate("goal") >= 0.98, lone.counts
    lone_r = run_episodes(spec, level, solo(maps, "right"), RuleDriver())
    assert lone_r.rate("goal") >= 0.98, lone_r.counts
    pair = run_episodes(spec, level, maps, RuleDriver())
    assert pair.episode_success >= 0.9, pair.counts
    assert pair.rate("deadlock") == 0.0


def test_someone_waits_when_they_meet(spec):
    """Two rule drivers take longer than one: the meeting is a real interaction."""
    maps = held_out_maps(spec, 2, 40)
    lone = run_episodes(spec, 2, solo(maps), RuleDriver())
    pair = run_episodes(spec, 2, maps, RuleDriver())
    assert pair.mean_steps > lone.mean_steps
