"""An engine that skips the observations (``observe=False``, for an actor that reads none)
moves the cars exactly as one that writes them."""

from __future__ import annotations

import numpy as np

from pemn_datagen.config import load_spec
from pemn_datagen.data.record import record
from pemn_datagen.data.tables import batch_tables
from pemn_datagen.rl.evaluate import policy_fn
from pemn_datagen.scenario import sample_map
from pemn_datagen.sim.engine import NarrowRoadEngine, map_seed
from pemn_datagen.sim.rule import prior_config


def test_the_rule_driver_records_the_same_rows_without_observations():
    spec = load_spec("smoke", ["generation.rule=true"])
    lv = spec.level(3)
    maps = [sample_map(lv, spec.engine, map_seed("train", 0, i)) for i in range(6)]
    rule = policy_fn(["rule"] * 2, prior_config(spec.training.bc_prior, 3))
    assert rule.needs_obs is False

    def reads_obs(eng):  # the same driver, declared as reading the observations
        return rule(eng)

    tables = []
    for actor in (rule, reads_obs):
        batch = record(spec, 3, "train", maps, actor, np.array([[0.0, 1.0]]), ["rule"] * 2,
                       [""] * 2, [f"e{i}" for i in range(6)])  # fmt: skip
        tables.append(batch_tables(batch))
    for name in tables[0]:
        assert tables[0][name].equals(tables[1][name]), name
    # and the engine skipped them: no observation was written, where one that observes
    # writes them once the cars are on the road
    off, on = NarrowRoadEngine(spec, 3, 4, observe=False), NarrowRoadEngine(spec, 3, 4)
    off.reset()
    on.reset()
    still = np.zeros((4, off.num_agents, 2), np.float32)
    for _ in range(30):
        off.step(still)
        on.step(still)
    assert on.obs.any() and not off.obs.any()
