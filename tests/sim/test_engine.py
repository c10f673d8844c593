from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from pemn_datagen.scenario import sample_map
from pemn_datagen.sim import kernels as K
from pemn_datagen.sim.engine import NarrowRoadEngine


def _map(spec, level=1, seed=0, **changes):
    m = sample_map(spec.level(level), spec.engine, seed)
    changes.setdefault("start_step", np.zeros_like(m.start_step))
    return dataclasses.replace(m, **changes)


def _engine(spec, maps, **kw):
    eng = NarrowRoadEngine(spec, maps[0].level, len(maps), autoreset=False, **kw)
    eng.reset(maps=maps)
    return eng


def _spawn_at(m, a, s, d, yaw_off=0.0, speed=None):
    """Pose of agent a at centreline s, offset d, heading along its direction + yaw_off."""
    x = np.interp(s, m.s, m.centerline[:, 0])
    y = np.interp(s, m.s, m.centerline[:, 1])
    j = min(np.searchsorted(m.s, s), len(m.s) - 1)
    t = m.centerline[j] - m.centerline[j - 1]
    yaw = math.atan2(t[1], t[0])
    n = np.array([-math.sin(yaw), math.cos(yaw)])
    heading = yaw if m.direction[a] > 0 else yaw + math.pi
    spawn = m.spawn.copy()
    spawn[a, :3] = (x + n[0] * d, y + n[1] * d, heading + yaw_off)
    if speed is not None:
        spawn[a, 3] = speed
    return spawn


def test_bicycle_step_matches_closed_form(spec):
    m = _map(spec, present=np.array([True, False]))
    eng = _engine(spec, [m])
    x, y, yaw, v = eng.kin[0, 0]
    act = np.zeros((1, 2, 2), np.float32)
    act[0, 0] = (0.4, 0.3)
    eng.step(act)
    dt, L = spec.engine.dt_s, spec.engine.car_length_m
    delta = float(np.float32(0.3)) * spec.engine.steer_max_rad
    beta = math.atan(0.5 * math.tan(delta))
    assert eng.kin[0, 0, 0] == pytest.approx(x + v * math.cos(yaw + beta) * dt, abs=1e-12)
    assert eng.kin[0, 0, 1] == pytest.approx(y + v * math.sin(yaw + beta) * dt, abs=1e-12)
    assert eng.kin[0, 0, 2] == pytest.approx(yaw + v * math.sin(beta) / (L / 2) * dt, abs=1e-12)
    a = float(np.float32(0.4)) * spec.engine.accel_max
    assert eng.kin[0, 0, 3] == pytest.approx(v + a * dt, abs=1e-12)
    assert eng.applied[0, 0, 0] == pytest.approx(a, rel=1e-6)
    assert eng.applied[0, 0, 1] == pytest.approx(delta, rel=1e-6)


def test_speed_stays_in_range_and_reversing_is_opt_in(spec):
    m = _map(spec, present=np.array([True, False]))
    eng = _engine(spec, [m])
    brake = np.zeros((1, 2, 2), np.float32)
    brake[..., 0] = -1.0
    for _ in range(40):
        eng.step(brake)
    assert eng.kin[0, 0, 3] == 0.0  # never negative without reversing
    rev = spec.model_copy(update={"engine": spec.engine.model_copy(update={"v_min_mps": -2.0})})
    eng = _engine(rev, [m])
    for _ in range(40):
        eng.step(brake)
    assert eng.kin[0, 0, 3] == pytest.approx(-2.0)
    full = -brake
    for _ in range(200):
        eng.step(full)
        if eng.status[0, 0] != K.IN_PLAY:
            break
        assert eng.kin[0, 0, 3] <= spec.engine.v_max_mps + 1e-12


def test_collision_with_obstacle_stops_the_car_and_it_stays_a_body(spec):
    m = _map(spec)
    o_s = m.obstacle_s[0].mean()
    side = m.obstacle_side[0]
    lane_car = 0 if side < 0 else 1  # the car whose lane the obstacle blocks
    spawn = _spawn_at(m, lane_car, o_s - m.direction[lane_car] * 6.0, side * 1.8, speed=6.0)
    m = dataclasses.replace(m, spawn=spawn)
    eng = _engine(spec, [m])
    straight = np.zeros((1, 2, 2), np.float32)
    for _ in range(30):
        eng.step(straight)
        if eng.status[0, lane_car] != K.IN_PLAY:
            break
    assert eng.status[0, lane_car] == K.COLLISION
    pose = eng.kin[0, lane_car].copy()
    assert pose[3] == 0.0
    eng.step(straight)
    assert np.array_equal(eng.kin[0, lane_car], pose)  # stays where it crashed
    assert K.is_body(int(eng.status[0, lane_car]))


def test_car_car_collision_flags_both(spec):
    m = _map(spec)
    mid = m.length / 2
    spawn = _spawn_at(m, 0, mid - 2.8, 0.0, speed=3.0)
    m = dataclasses.replace(m, spawn=spawn)
    spawn = _spawn_at(m, 1, mid + 2.8, 0.0, speed=3.0)
    m = dataclasses.replace(m, spawn=spawn)
    eng = _engine(spec, [m])
    out = eng.step(np.zeros((1, 2, 2), np.float32))
    assert list(eng.status[0]) == [K.COLLISION, K.COLLISION]
    assert out.done[0].all() and out.env_done[0]
    assert out.reward_self[0, 0] == pytest.approx(
        spec.reward.collision + 0.5 * out.reward_dense[0, 0], abs=1e-5
    )


def test_offroad(spec):
    m = _map(spec, present=np.array([True, False]))
    eng = _engine(spec, [m])
    act = np.zeros((1, 2, 2), np.float32)
    act[0, 0] = (0.5, -1.0)  # hard right, off the kerb
    for _ in range(60):
        eng.step(act)
        if eng.status[0, 0] != K.IN_PLAY:
            break
    assert eng.status[0, 0] == K.OFFROAD
    assert eng.kin[0, 0, 3] == 0.0


def test_goal_removes_the_car_from_the_road(spec):
    m = _map(spec)
    spawn = _spawn_at(m, 0, m.goal_r - 0.3, -1.8, speed=6.0)
    m = dataclasses.replace(m, spawn=spawn)
    spawn = _spawn_at(m, 1, m.goal_r - 12.0, 1.8, speed=0.0)  # right car near the left goal
    m = dataclasses.replace(m, spawn=spawn)
    eng = _engine(spec, [m])
    lidar_before = eng.obs[0, 1, : spec.engine.lidar_rays].copy()
    out = eng.step(np.zeros((1, 2, 2), np.float32))
    assert eng.status[0, 0] == K.GOAL
    assert out.reward_self[0, 0] > spec.reward.goal * 0.5
    assert not K.is_body(K.GOAL)
    # the right car no longer sees it
    assert eng.obs[0, 1, spec.engine.lidar_rays + K.EGO_FEATURES + 2 * 5] == 0.0
    assert (eng.obs[0, 1, : spec.engine.lidar_rays] >= lidar_before - 1e-6).all()


def test_deadlock_is_judged_by_displacement(spec):
    rev = spec.model_copy(update={"engine": spec.engine.model_copy(update={"v_min_mps": -2.0})})
    m = _map(rev)
    eng = _engine(rev, [m])
    steps = round(rev.engine.deadlock_time_s / rev.engine.dt_s)
    act = np.zeros((1, 2, 2), np.float32)
    act[..., 0] = -1.0
    amax, dt = rev.engine.accel_max, rev.engine.dt_s
    for _ in range(20):  # brake to a stop (not into reverse)
        act[0, :, 0] = np.clip(-eng.kin[0, :, 3] / (amax * dt), -1, 1)
        eng.step(act)
    t_stop = int(eng.t[0])
    assert eng.status[0].tolist() == [K.IN_PLAY, K.IN_PLAY]
    assert np.abs(eng.kin[0, :, 3]).max() < 1e-6
    # rock forward and back (+0.8 m/s, then -0.8 m/s): moving, never 1 m from the stop
    for k in range(steps + 20):
        act[..., 0] = 0.4 if (k // 4) % 4 in (0, 3) else -0.4
        out = eng.step(act)
        if out.env_done[0]:
            break
    assert eng.status[0].tolist() == [K.DEADLOCK, K.DEADLOCK]
    assert int(eng.outcome_step[0, 0]) <= t_stop + steps + 12
    assert out.reward_self[0, 0] < rev.reward.deadlock * 0.5


def test_timeout(spec):
    short = spec.model_copy(
        update={
            "levels": [spec.level(1).model_copy(update={"horizon_steps": 15})],
            "engine": spec.engine.model_copy(update={"deadlock_time_s": None}),
        }
    )
    eng = _engine(short, [_map(short)])
    for _ in range(15):
        out = eng.step(np.zeros((1, 2, 2), np.float32))
    assert eng.status[0].tolist() == [K.TIMEOUT, K.TIMEOUT]
    assert out.env_done[0] and out.done[0].all()
    # an ended episode stays ended without auto-reset
    eng.step(np.zeros((1, 2, 2), np.float32))
    assert int(eng.t[0]) == 15


def test_personality_mixing_of_reward_streams(spec):
    m = _map(spec)
    mid = m.length / 2
    m = dataclasses.replace(m, spawn=_spawn_at(m, 0, mid - 15.0, -1.8, speed=5.0))
    m = dataclasses.replace(m, spawn=_spawn_at(m, 1, mid + 15.0, 1.8, speed=5.0))
    eng = _engine(spec, [m], alphas=(0.2, 0.7))
    r_before = eng.route_r[0].copy()
    out = eng.step(np.zeros((1, 2, 2), np.float32))
    rw, vmax = spec.reward, spec.engine.v_max_mps
    rd = rw.k1_progress * (eng.route_r[0] - r_before) + rw.k2_speed * eng.kin[0, :, 3] / vmax
    assert out.reward_dense[0] == pytest.approx(rd, rel=1e-5)
    alpha = np.array([0.2, 0.7])
    assert out.reward_self[0] == pytest.approx(alpha * rd, rel=1e-5)
    assert out.reward_coop[0] == pytest.approx((1 - alpha) * rd[::-1], rel=1e-5)
    assert out.reward[0] == pytest.approx(out.reward_self[0] + out.reward_coop[0], rel=1e-6)
    # beyond the 40 m radius the streams are not mixed
    far = _map(spec)
    eng = _engine(spec, [far], alphas=(0.2, 0.7))
    out = eng.step(np.zeros((1, 2, 2), np.float32))
    assert (out.reward_coop[0] == 0).all()
    assert out.reward_self[0] == pytest.approx(out.reward_dense[0], rel=1e-6)


def test_pending_car_enters_at_its_start_step(spec):
    m = sample_map(spec.level(1), spec.engine, 0)
    m = dataclasses.replace(m, start_step=np.array([0, 5], np.int32))
    eng = _engine(spec, [m])
    assert eng.status[0].tolist() == [K.IN_PLAY, K.PENDING]
    assert (eng.obs[0, 1] == 0).all()
    for _ in range(5):
        out = eng.step(np.ones((1, 2, 2), np.float32) * 0.1)
    assert eng.status[0, 1] == K.IN_PLAY
    assert np.allclose(eng.kin[0, 1], m.spawn[1])  # it stood at its spawn until now
    assert not out.done[0].any()


def test_autoreset_draws_the_next_map_and_keeps_the_final_observation(spec):
    eng = NarrowRoadEngine(spec, 1, 4, seed=3)
    eng.reset()
    seeds = eng.map_seeds.copy()
    act = np.zeros((4, 2, 2), np.float32)
    act[..., 0] = -1.0
    while True:
        out = eng.step(act)
        if out.env_done.any():
            break
    e = int(np.flatnonzero(out.env_done)[0])
    assert eng.map_seeds[e] not in seeds
    assert eng.t[e] == 0
    assert set(np.unique(out.outcome[e])) <= {K.DEADLOCK, K.TIMEOUT, K.COLLISION, K.OFFROAD}
    assert not np.array_equal(out.final_obs[e], eng.obs[e])


def test_same_seed_same_rollout(spec):
    runs = []
    for _ in range(2):
        eng = NarrowRoadEngine(spec, 3, 8, seed=5)
        obs = [eng.reset().copy()]
        rng = np.random.default_rng(0)
        for _ in range(60):
            out = eng.step(rng.uniform(-1, 1, (8, 2, 2)))
            obs.append(out.obs.copy())
        runs.append(np.stack(obs))
    assert np.array_equal(runs[0], runs[1])


def test_splits_use_disjoint_maps(spec):
    a = NarrowRoadEngine(spec, 1, 16, seed=0, split="train")
    b = NarrowRoadEngine(spec, 1, 16, seed=0, split="test")
    a.reset()
    b.reset()
    assert not set(a.map_seeds) & set(b.map_seeds)


def test_bad_input_names_the_argument(spec):
    with pytest.raises(ValueError, match="alphas: personality must lie in"):
        NarrowRoadEngine(spec, 1, 2, alphas=1.5)
    with pytest.raises(ValueError, match="alphas"):
        NarrowRoadEngine(spec, 1, 2, alphas=(0.1, -0.1))
    with pytest.raises(ValueError, match="level: unknown level 7"):
        NarrowRoadEngine(spec, 7, 2)
    with pytest.raises(TypeError, match="seed: must be an integer"):
        NarrowRoadEngine(spec, 1, 2, seed=1.5)
    with pytest.raises(ValueError, match="split"):
        NarrowRoadEngine(spec, 1, 2, split="dev")
    eng = NarrowRoadEngine(spec, 1, 2)
    eng.reset()
    with pytest.raises(ValueError, match=r"actions: expected shape \(2, 2, 2\)"):
        eng.step(np.zeros((2, 2)))
    bad = np.zeros((2, 2, 2))
    bad[1, 0, 1] = np.nan
    with pytest.raises(ValueError, match="actions: non-finite value for env 1, agent 0"):
        eng.step(bad)
    with pytest.raises(ValueError, match="actions: expected real numbers"):
        eng.step(np.full((2, 2, 2), "x"))


def test_engine_draws_the_same_maps_as_sample_map(spec):
    eng = NarrowRoadEngine(spec, 5, 6, seed=2)
    eng.reset()
    for e in range(6):
        m = sample_map(spec.level(5), spec.engine, int(eng.map_seeds[e]))
        n, k = len(m.s), len(m.obstacles)
        assert eng.n_seg[e] == n - 1 and eng.n_obs[e] == k
        assert np.array_equal(eng.cl[e, :n], m.centerline)
        assert np.array_equal(eng.hw[e, :n], m.half_width)
        left, right = m.edges()
        assert np.array_equal(eng.edge_l[e, :n], left)
        assert np.array_equal(eng.edge_r[e, :n], right)
        assert np.allclose(eng.obs_c[e, :k], m.obstacle_corners(), atol=1e-12)
        assert np.array_equal(eng.spawn[e], m.spawn)
        assert np.array_equal(eng.start_step[e], m.start_step)
