"""Parity of the batched engine with highway-env (``pemn_datagen.envs.highway``) and with the
exact numpy reference: poses, statuses and observations step by step, lidar against every
segment, and the separating-axis collision test against highway-env's polygon test.

The engines run with one numba thread: with the OpenMP layer, numba's spinning workers and
OpenBLAS's compete for the two cores when engine steps are interleaved with numpy work, which
costs ~6 ms per step instead of ~0.05 ms (see the report on the engine).
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from highway_env import utils
from highway_env.vehicle.objects import Obstacle

from pemn_datagen.config import load_spec
from pemn_datagen.envs import highway as hw_env
from pemn_datagen.envs.highway import PemnVehicle, make_highway_env
from pemn_datagen.scenario import RoadMap, box_corners, sample_map
from pemn_datagen.sim import kernels as K
from pemn_datagen.sim import reference
from pemn_datagen.sim.engine import NarrowRoadEngine, map_seed

SPEC = load_spec(Path(__file__).resolve().parents[2] / "specs" / "level1-6.yaml")
ES = SPEC.engine
LEVELS = [lv.level for lv in SPEC.levels]
POS_TOL = 1e-4  # [m], and [m/s] for the speed
YAW_TOL = 1e-5  # [rad]
OBS_TOL = 1e-5  # observation features (normalised)
LIDAR_TOL = 1e-3  # [m]


def no_delay(m: RoadMap, **changes) -> RoadMap:
    """The map with every car entering at step 0 (the engine holds a car pending until then)."""
    return dataclasses.replace(m, start_step=np.zeros_like(m.start_step), **changes)


def first_map(level: int, seed: int = 0) -> RoadMap:
    return no_delay(sample_map(SPEC.level(level), ES, map_seed("train", seed, 0)))


def engine_on(m: RoadMap) -> NarrowRoadEngine:
    eng = NarrowRoadEngine(SPEC, m.level, num_envs=1, autoreset=False, threads=1)
    eng.reset(maps=[m])
    return eng


def stop_route(m: RoadMap) -> np.ndarray:
    """Per car, the route coordinate its centre must stay behind: before the first obstacle."""
    margin = ES.car_length_m / 2 + 1.0
    if len(m.obstacles) == 0:
        return np.full(m.num_agents, m.length / 2 - 10.0)
    first_l = m.obstacle_s[:, 0].min() - margin
    first_r = m.length - m.obstacle_s[:, 1].max() - margin
    return np.where(m.direction > 0, first_l, first_r)


def lane_controller(m: RoadMap, kin: np.ndarray, t: int, r_stop: np.ndarray, plan: int = 230):
    """Smooth actions from the engine's poses: track the own lane's centre with a weave of
    +-0.25 m (Stanley-like steering), at a speed that brings the car to its stop point at step
    ``plan`` (at least 0.4 m/s, so no deadlock), modulated by +-25 %."""
    s, d, j = m.project(kin[:, :2])
    seg = m.centerline[j + 1] - m.centerline[j]
    sgn = m.direction.astype(np.float64)
    road_yaw = np.arctan2(seg[:, 1], seg[:, 0]) + np.where(sgn < 0, np.pi, 0.0)
    herr = (kin[:, 2] - road_yaw + np.pi) % (2 * np.pi) - np.pi
    half = np.interp(s, m.s, m.half_width)
    phase = np.arange(len(kin))
    target = -half / 2 + 0.25 * np.sin(2 * np.pi * t / 40 + phase)
    v = kin[:, 3]
    steer = np.clip(
        (-herr - np.arctan2(1.5 * (d * sgn - target), v + 1.0)) / ES.steer_max_rad, -1, 1
    )
    r = np.where(sgn > 0, s, m.length - s)
    v_target = np.clip((r_stop - r) / max((plan - t) * ES.dt_s, 1.0), 0.4, 4.0)
    v_target = v_target * (1 + 0.25 * np.sin(2 * np.pi * t / 30 + phase))
    acc = np.clip((v_target - v) / (0.5 * ES.accel_max), -1, 1)
    return np.stack([acc, steer], axis=1).astype(np.float32)


def lockstep(m: RoadMap, policy, steps: int, **env_config):
    """Run the engine and the highway-env env side by side on map m with the actions
    ``policy(kin, t)`` computes from the engine's poses; yield (t, engine, env, env obs)."""
    eng = engine_on(m)
    env = make_highway_env(SPEC, m.level, road_map=m, **env_config)
    obs, _ = env.reset()
    np.testing.assert_allclose(obs, eng.obs[0], rtol=0, atol=OBS_TOL)
    for t in range(steps):
        act = policy(eng.kin[0], t)
        eng.step(act[None])
        obs, *_ = env.step(act)
        yield t + 1, eng, env, obs


def assert_same_state(t, eng, env, obs, check_obs=True):
    ek, hk = eng.kin[0], env.kin()
    assert np.abs(hk[:, :2] - ek[:, :2]).max() <= POS_TOL, f"step {t}: positions differ"
    assert np.abs(hk[:, 3] - ek[:, 3]).max() <= POS_TOL, f"step {t}: speeds differ"
    # the engine's yaw is unwrapped, like highway-env's heading
    assert np.abs(hk[:, 2] - ek[:, 2]).max() <= YAW_TOL, f"step {t}: headings differ"
    np.testing.assert_array_equal(env.status, eng.status[0], err_msg=f"step {t}: statuses")
    if check_obs:
        np.testing.assert_allclose(obs, eng.obs[0], rtol=0, atol=OBS_TOL, err_msg=f"step {t}")
        np.testing.assert_allclose(
            env.agent_rewards, eng.rew[0], rtol=0, atol=1e-5, err_msg=f"step {t}: rewards"
        )


# ---------------------------------------------------------------------------- (a) poses
@pytest.mark.parametrize("level", LEVELS)
def test_poses_match_highway_env_for_200_steps(level):
    """Same map, same smooth actions: poses, statuses, observations and rewards agree at every
    step, and both cars are in play for at least 200 steps."""
    m = first_map(level)
    r_stop = stop_route(m)
    in_play = 0
    for t, eng, env, obs in lockstep(m, lambda k, t: lane_controller(m, k, t, r_stop), 220):
        assert_same_state(t, eng, env, obs)
        if not (eng.status[0] == K.IN_PLAY).all():
            break
        in_play = t
    assert in_play >= 200, f"both cars in play for only {in_play} steps"
    assert eng.kin[0, :, 3].min() > 0.1  # still moving: the kinematics were exercised


@pytest.mark.parametrize("level", [1, 3, 5])
def test_speed_clamps_and_crash_steps_match(level):
    """Full throttle / full braking along the lane (both speed clamps hit) until the cars
    crash: poses and statuses agree at every step, so the outcome steps are the same."""
    m = first_map(level)
    far = np.full(2, 1e9)

    def policy(k, t):
        act = lane_controller(m, k, t, far)
        act[:, 0] = 1.0 if (t // 25) % 2 == 0 else -1.0
        return act

    hit_max = hit_min = False
    for t, eng, env, obs in lockstep(m, policy, 400):
        assert_same_state(t, eng, env, obs)
        play = eng.status[0] == K.IN_PLAY
        hit_max |= bool(np.any(eng.kin[0, play, 3] == ES.v_max_mps))
        hit_min |= bool(np.any(eng.kin[0, play, 3] == ES.v_min_mps))
        if eng.env_done[0]:
            break
    assert eng.env_done[0], "episode still running"
    assert hit_max and hit_min, "speed clamps not exercised"
    np.testing.assert_array_equal(env.outcome_step, eng.outcome_step[0])


def _pose(m: RoadMap, s: float, d: float, backwards: bool, v: float) -> list[float]:
    j = int(np.clip(np.searchsorted(m.s, s) - 1, 0, len(m.s) - 2))
    w = (s - m.s[j]) / (m.s[j + 1] - m.s[j])
    seg = m.centerline[j + 1] - m.centerline[j]
    yaw = math.atan2(seg[1], seg[0])
    xy = m.centerline[j] + w * seg + d * np.array([-math.sin(yaw), math.cos(yaw)])
    return [xy[0], xy[1], yaw + (math.pi if backwards else 0.0), v]


@pytest.mark.parametrize("level", [1, 4, 6])
@pytest.mark.parametrize("case", ["head-on", "offset", "rear-end", "offroad"])
def test_collision_and_offroad_flagged_at_the_same_step(level, case):
    """Crafted car-car crashes and departures: the engine flags collision / off road at the step
    the highway-env env does (highway-env's ``crashed`` on actual overlap; our exact off-road
    test). Stock highway-env (predictive ``will_intersect``) raises ``crashed`` at that same step
    here, but its ``impact`` shifts the cars, which the engine deliberately does not do."""
    m0 = first_map(level)
    h = float(m0.half_width[0])
    spawn, act = {
        "head-on": ([(6, -h / 2, False, 6), (26, -h / 2, True, 6)], [[0, 0], [0, 0]]),
        "offset": ([(6, -h / 2, False, 6), (26, -h / 2 + 1.7, True, 4)], [[0.2, 0], [0, 0]]),
        "rear-end": ([(6, -h / 2, False, 9), (16, -h / 2, False, 1)], [[0, 0], [-1, 0]]),
        "offroad": (
            [(6, -h / 2, False, 6), (m0.length - 6, h / 2, True, 6)],
            [[0, 0.3], [0, -0.2]],
        ),
    }[case]
    m = no_delay(m0, spawn=np.array([_pose(m0, *p) for p in spawn]))
    act = np.array(act, np.float32)
    stock = make_highway_env(SPEC, level, road_map=m, predictive_collisions=True)
    stock.reset()
    stock_crash = [None, None]
    for t, eng, env, obs in lockstep(m, lambda k, t: act, 100):
        assert_same_state(t, eng, env, obs)
        stock.step(act)
        for a, v in enumerate(stock.controlled_vehicles):
            if stock_crash[a] is None and v.crashed:
                stock_crash[a] = t
        if eng.env_done[0]:
            break
    want = K.OFFROAD if case == "offroad" else K.COLLISION
    np.testing.assert_array_equal(eng.status[0], [want, want])
    np.testing.assert_array_equal(env.outcome_step, eng.outcome_step[0])
    if want == K.COLLISION:
        assert [v.crashed for v in env.controlled_vehicles] == [True, True]
        assert stock_crash == list(eng.outcome_step[0])


# ---------------------------------------------------------------------------- (b) lidar
def _random_poses(m: RoadMap, rng: np.random.Generator) -> np.ndarray:
    """Two random poses on or just beside the road; half of them next to an obstacle."""
    out = np.zeros((2, 4))
    for a in range(2):
        if len(m.obstacles) and rng.random() < 0.5:
            s = float(np.mean(m.obstacle_s[rng.integers(len(m.obstacles))])) + rng.uniform(-8, 8)
        else:
            s = rng.uniform(0.0, m.length)
        s = float(np.clip(s, 0.0, m.length - 1e-6))
        h = float(np.interp(s, m.s, m.half_width))
        out[a] = _pose(m, s, rng.uniform(-1.2, 1.2) * h, False, rng.uniform(0, ES.v_max_mps))
        out[a, 2] = rng.uniform(-np.pi, np.pi)
    return out


def test_lidar_and_observation_match_reference_on_random_poses():
    """Engine lidar vs brute-force ``reference.lidar`` against all segments (road edges,
    obstacles, the other car) within 1e-3 m, and the whole observation vs
    ``reference.observe``, on 300 random pose pairs across the levels."""
    rng = np.random.default_rng(1234)
    n_rays, rng_m = ES.lidar_rays, ES.lidar_range_m
    checked = 0
    hits = 0
    for level in LEVELS:
        n_env = 25
        maps = []
        for e in range(n_env):
            m = no_delay(sample_map(SPEC.level(level), ES, map_seed("test", 7, e)))
            maps.append(dataclasses.replace(m, spawn=_random_poses(m, rng)))
        eng = NarrowRoadEngine(SPEC, level, num_envs=n_env, autoreset=False, threads=1)
        obs = eng.reset(maps=maps)
        for e, m in enumerate(maps):
            kin = eng.kin[e]
            np.testing.assert_array_equal(kin, m.spawn)
            left, right = m.edges()
            static = np.concatenate(
                [
                    reference.polyline_segments(left),
                    reference.polyline_segments(right),
                    reference.box_segments(m.obstacle_corners()),
                ]
            )
            cars = box_corners(
                np.column_stack(
                    [kin[:, :3], np.full((2, 1), ES.car_length_m), np.full((2, 1), ES.car_width_m)]
                )
            )
            for a in range(2):
                segs = np.concatenate([static, reference.box_segments(cars[1 - a])])
                want = reference.lidar(kin[a, :2], kin[a, 2], segs, n_rays, rng_m)
                got = obs[e, a, :n_rays].astype(np.float64) * rng_m
                err = np.abs(got - want).max()
                assert err <= LIDAR_TOL, f"level {level} env {e} agent {a}: lidar off by {err} m"
                hits += int(np.sum(want < rng_m))
                checked += 1
            full = reference.observe(
                m, kin, eng.status[e], eng.last_u[e], 0, SPEC.level(level).horizon_steps, ES
            )
            np.testing.assert_allclose(obs[e, :, n_rays:], full[:, n_rays:], rtol=0, atol=OBS_TOL)
    assert checked == 2 * 25 * len(LEVELS)
    assert hits > checked * n_rays * 0.3  # most rays do hit something


# ---------------------------------------------------------------------------- (c) collisions
def _engine_overlap(a_box: np.ndarray, b_corners: np.ndarray) -> bool:
    ca = np.empty((4, 2))
    K.car_corners(*a_box, ca)
    return bool(K.boxes_overlap(ca, b_corners))


def test_sat_matches_highway_env_polygons():
    """The engine's SAT (``kernels.boxes_overlap`` on ``kernels.car_corners``) agrees with
    highway-env's ``utils.are_polygons_intersecting(...)[0]`` (the "intersecting" flag) on
    random car-car and car-obstacle pairs near each other.

    Only the actual-overlap flag is compared: highway-env's predictive ``will_intersect`` and
    the ``impact`` it applies are deliberately not reproduced (the engine flags only actual
    overlap; the highway-env env calls ``handle_collisions`` with dt = 0 for that reason).
    """
    rng = np.random.default_rng(99)
    L, W = ES.car_length_m, ES.car_width_m
    zero = np.zeros(2)
    results = {"car": [], "obstacle": []}
    obstacles = np.concatenate([first_map(level).obstacles for level in LEVELS])
    env = make_highway_env(SPEC, 1)
    for _ in range(400):
        a = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-np.pi, np.pi)])
        va = PemnVehicle.from_spec(None, [*a, 0.0], ES)
        # car-car: the other car within 6 m, any heading
        r, phi = rng.uniform(0, 6), rng.uniform(-np.pi, np.pi)
        b = np.array(
            [a[0] + r * math.cos(phi), a[1] + r * math.sin(phi), rng.uniform(-np.pi, np.pi)]
        )
        vb = PemnVehicle.from_spec(None, [*b, 0.0], ES)
        cb = np.empty((4, 2))
        K.car_corners(*b, L, W, cb)
        eng = _engine_overlap(np.array([*a, L, W]), cb)
        hwy = utils.are_polygons_intersecting(va.polygon(), vb.polygon(), zero, zero)[0]
        assert eng == bool(hwy) == reference.boxes_overlap(va.polygon()[:4], vb.polygon()[:4])
        results["car"].append(eng)
        # car-obstacle: an obstacle of the maps moved next to the car
        ob = obstacles[rng.integers(len(obstacles))].copy()
        r, phi = rng.uniform(0, 6), rng.uniform(-np.pi, np.pi)
        ob[:3] = a[0] + r * math.cos(phi), a[1] + r * math.sin(phi), rng.uniform(-np.pi, np.pi)
        o = Obstacle(env.road, ob[:2], heading=ob[2])
        o.LENGTH, o.WIDTH = ob[3], ob[4]
        eng = _engine_overlap(np.array([*a, L, W]), box_corners(ob)[0])
        hwy = utils.are_polygons_intersecting(va.polygon(), o.polygon(), zero, zero)[0]
        assert eng == bool(hwy), f"car {a} vs obstacle {ob}"
        results["obstacle"].append(eng)
    for kind, flags in results.items():
        frac = np.mean(flags)
        assert 0.2 < frac < 0.8, f"{kind}: {frac:.0%} overlapping, test poses too easy"


# ---------------------------------------------------------------------------- the env itself
def test_env_registered_and_renders():
    importlib.reload(hw_env)  # registering twice is harmless
    env = gymnasium.make(
        hw_env.ENV_ID, config={"spec": SPEC, "level": 3, "seed": 5}, render_mode="rgb_array"
    )
    obs, info = env.reset(seed=5)
    assert obs.shape == env.observation_space.shape
    assert info["map_seed"] == map_seed("train", 5, 0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert isinstance(reward, float) and not truncated
    frame = env.render()
    assert frame.shape == (400, 1000, 3) and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 3  # road lines, obstacles, cars
    env.close()
