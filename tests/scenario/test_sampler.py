"""The sampler's own contract: the level-parameter vector, seeds, buffer sizes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pemn_datagen.scenario import sample_map, sampler


def test_level_params_hold_each_value_at_its_named_index(spec):
    for lv in spec.levels:
        g = sampler.level_params(lv, spec.engine)
        assert g.dtype == np.float64 and len(g) == sampler.G_GEOM + len(lv.road.geometry)
        assert (g[sampler.G_LEN0], g[sampler.G_LEN1]) == tuple(lv.road.length_m)
        assert g[sampler.G_TURN1] == pytest.approx(math.radians(lv.road.turn_deg[1]))
        assert (g[sampler.G_CNT0], g[sampler.G_CNT1]) == tuple(lv.obstacles.count)
        assert g[sampler.G_SOLO] == lv.spawn.solo_prob and g[sampler.G_LEVEL] == lv.level
        assert g[sampler.G_DT] == spec.engine.dt_s
        codes = [sampler.GEOMETRIES[int(c)] for c in g[sampler.G_GEOM :]]
        assert codes == list(lv.road.geometry) and g[sampler.G_NGEOM] == len(codes)


def test_seed_state_mixes_the_level_and_refuses_non_integers():
    assert sampler.seed_state(5, 1) != sampler.seed_state(5, 2)
    assert sampler.seed_state(5, 1) == sampler.seed_state(np.int64(5), 1)
    for bad in (1.5, "3", True):
        with pytest.raises(TypeError, match="seed: must be an integer"):
            sampler.seed_state(bad, 1)


def test_buffers_hold_every_map_a_level_can_draw(spec):
    for lv in spec.levels:
        n_pts, n_obs, n_agents = sampler.buffer_sizes(lv)
        for seed in range(20):
            m = sample_map(lv, spec.engine, seed)
            assert len(m.centerline) <= n_pts and len(m.obstacles) <= n_obs
            assert m.num_agents == n_agents
