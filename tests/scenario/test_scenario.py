from __future__ import annotations

import numpy as np
import pytest

from pemn_datagen.scenario import box_corners, sample_map
from pemn_datagen.sim import reference as R


@pytest.mark.parametrize("level", [1, 2, 3, 4, 5, 6])
def test_map_is_deterministic_per_seed(spec, level):
    lv = spec.level(level)
    a, b, c = (sample_map(lv, spec.engine, s) for s in (11, 11, 12))
    assert np.array_equal(a.centerline, b.centerline)
    assert np.array_equal(a.obstacles, b.obstacles)
    assert np.array_equal(a.spawn, b.spawn)
    assert not np.array_equal(a.obstacles, c.obstacles) or not np.array_equal(
        a.centerline, c.centerline
    )


@pytest.mark.parametrize("level", [1, 2, 3, 4, 5, 6])
def test_obstacles_alternate_block_the_centre_and_leave_room_for_one_car(spec, level):
    lv, car_w = spec.level(level), spec.engine.car_width_m
    for seed in range(40):
        m = sample_map(lv, spec.engine, seed)
        lo, hi = lv.obstacles.count
        assert lo <= len(m.obstacles) <= hi
        assert np.all(m.obstacle_side[1:] == -m.obstacle_side[:-1])  # alternating sides
        gaps = m.obstacle_s[1:, 0] - m.obstacle_s[:-1, 1]
        assert np.all(gaps >= lv.obstacles.gap_m[0] - 1e-9)
        for o in range(len(m.obstacles)):
            corners = m.obstacle_corners()[o]
            _, d, _ = m.project(corners)
            s_c = m.obstacle_s[o].mean()
            hw = np.interp(s_c, m.s, m.half_width)
            side = m.obstacle_side[o]
            # the obstacle reaches across the centre line from its own edge ...
            assert (side * d).min() < 0, "obstacle leaves the centre line free"
            # ... and leaves a corridor wider than one car but narrower than two
            free = hw - (-side * d).max()
            assert car_w + 0.5 < free < 2 * car_w
            assert m.free_width[o] == pytest.approx(2 * hw - m.obstacles[o, 4])


def test_lone_car_path_is_blocked_in_its_lane(spec):
    """A car that keeps to its lane centre hits an obstacle: the scenario is interactive."""
    m = sample_map(spec.level(1), spec.engine, 3)
    hit = False
    for o, side in enumerate(m.obstacle_side):
        lane_d = side * np.interp(m.obstacle_s[o].mean(), m.s, m.half_width) / 2
        for s_q in np.linspace(*m.obstacle_s[o], 5):
            j = min(np.searchsorted(m.s, s_q), len(m.s) - 1)
            t = m.centerline[min(j, len(m.s) - 1)] - m.centerline[max(j - 1, 0)]
            yaw = np.arctan2(t[1], t[0])
            p = np.interp(s_q, m.s, m.centerline[:, 0]), np.interp(s_q, m.s, m.centerline[:, 1])
            n = np.array([-np.sin(yaw), np.cos(yaw)])
            c = np.array(p) + n * lane_d
            car = box_corners(np.array([[c[0], c[1], yaw, 5.0, 2.0]]))[0]
            hit |= R.boxes_overlap(car, m.obstacle_corners()[o])
    assert hit


def test_features_are_plain_arrays(spec):
    m = sample_map(spec.level(3), spec.engine, 0)
    feats = m.features()
    kinds = [f["kind"] for f in feats]
    assert kinds.count("road_edge") == 2 and kinds.count("centerline") == 1
    assert kinds.count("obstacle") == len(m.obstacles)
    for f in feats:
        assert isinstance(f["xs"], np.ndarray) and f["xs"].shape == f["ys"].shape
        if f["kind"] == "obstacle":
            assert f["xs"].shape == (4,)


def test_seed_must_be_an_integer(spec):
    with pytest.raises(TypeError, match="seed: must be an integer"):
        sample_map(spec.level(1), spec.engine, 1.5)
    with pytest.raises(TypeError, match="seed"):
        sample_map(spec.level(1), spec.engine, "7")
