"""The PettingZoo ParallelEnv over the engine: API conformance, determinism, infos, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from pettingzoo.test import parallel_api_test, parallel_seed_test

from pemn_datagen.config import default_spec, load_spec, parse_spec
from pemn_datagen.envs import narrow_road_v0

ROOT = Path(__file__).resolve().parents[2]
SMOKE = ROOT / "specs" / "smoke.yaml"
OUTCOMES = {"goal", "collision", "offroad", "deadlock", "timeout"}
INFO_KEYS = {"pose", "outcome", "pending", "reward_self", "reward_coop", "alpha", "role"}


@pytest.fixture(scope="module")
def smoke():
    return load_spec(SMOKE)


def make(spec, level=1, **kw):
    return narrow_road_v0.parallel_env(level=level, spec=spec, **kw)


def spec_with(spec, engine=None, spawn=None):
    """``spec`` with some engine fields and every level's spawn fields replaced."""
    data = spec.model_dump(mode="json")
    data["engine"].update(engine or {})
    for lv in data["levels"]:
        lv["spawn"].update(spawn or {})
    return parse_spec(data)


@pytest.mark.parametrize("level", [1, 3])
def test_parallel_api(smoke, level):
    parallel_api_test(make(smoke, level), num_cycles=1000)


@pytest.mark.parametrize("level", [1, 3])
def test_parallel_seed(smoke, level):
    parallel_seed_test(lambda: make(smoke, level, alphas=(0.2, 0.9)))


def test_spaces_are_cached(smoke):
    env = make(smoke)
    assert env.possible_agents == ["left_0", "right_0"]
    assert env.metadata["name"] == "narrow_road_v0"
    for a in env.possible_agents:
        assert env.observation_space(a) is env.observation_space(a)
        assert env.action_space(a) is env.action_space(a)
        assert env.action_space(a).shape == (2,)
        assert env.action_space(a).dtype == np.float32
        assert env.observation_space(a).dtype == np.float32
    assert env.action_space("left_0") is not env.action_space("right_0")
    obs, _ = env.reset(seed=1)
    for a, o in obs.items():
        assert env.observation_space(a).contains(o)
    assert env.state_space.contains(env.state())


def test_reset_infos_and_pending(smoke):
    env = make(smoke, alphas=(0.2, 0.8))
    for seed in range(50):  # find a map where a car waits out a start delay
        obs, infos = env.reset(seed=seed)
        if any(i["pending"] for i in infos.values()):
            break
    else:
        pytest.fail("no map with a pending car in 50 seeds")
    assert env.agents == env.possible_agents  # pending cars are agents
    state = env.state().reshape(-1, 4)
    for a in env.agents:
        info = infos[a]
        assert set(info) == INFO_KEYS
        assert info["outcome"] == "none"
        assert info["role"] == a.split("_")[0]
        assert info["alpha"] == (0.2 if info["role"] == "left" else 0.8)
        assert info["reward_self"] == info["reward_coop"] == 0.0
        assert len(info["pose"]) == 4 and all(isinstance(v, float) for v in info["pose"])
        np.testing.assert_allclose(info["pose"], state[env.possible_agents.index(a)], rtol=1e-6)
        if info["pending"]:
            assert not obs[a].any(), "a pending car observes zeros"
        else:
            assert obs[a].any()


def test_seeding(smoke):
    env = make(smoke)
    obs_a, _ = env.reset(seed=5)
    map_a = env.map_seed
    obs_b, _ = env.reset()
    assert env.map_seed != map_a  # unseeded reset continues the stream
    obs_c, _ = env.reset(seed=5)
    assert env.map_seed == map_a
    for a in obs_a:
        np.testing.assert_array_equal(obs_a[a], obs_c[a])
    env.reset(seed=2**40 + 5)  # taken modulo 2**24
    assert env.map_seed == map_a
    env.reset(seed=np.int64(5))
    assert env.map_seed == map_a


def test_whole_episode_is_deterministic(smoke):
    # parallel_seed_test stops after one step; replay a whole episode in two envs
    envs = [make(smoke, level=3), make(smoke, level=3)]
    runs = []
    for env in envs:
        env.reset(seed=11)
        rng = np.random.default_rng(0)
        trace = []
        while env.agents:
            acts = {a: rng.uniform(-0.3, 1.0, 2).astype(np.float32) for a in env.agents}
            obs, rew, term, trunc, infos = env.step(acts)
            trace.append((np.concatenate(list(obs.values())), rew, term, trunc, infos))
        runs.append(trace)
    assert len(runs[0]) == len(runs[1]) > 1
    for (o1, *rest1), (o2, *rest2) in zip(*runs, strict=True):
        np.testing.assert_array_equal(o1, o2)
        assert rest1 == rest2


def test_random_episode_ends_for_everyone(smoke):
    env = make(smoke, level=3)
    env.reset(seed=3)
    for a in env.possible_agents:
        env.action_space(a).seed(3)
    finished = {}
    for _ in range(400):
        acts = {a: env.action_space(a).sample() for a in env.agents}
        obs, rew, term, trunc, infos = env.step(acts)
        assert set(obs) == set(rew) == set(term) == set(trunc) == set(infos) == set(acts)
        for a in acts:
            assert isinstance(rew[a], float)
            assert np.isclose(rew[a], infos[a]["reward_self"] + infos[a]["reward_coop"], atol=1e-5)
            assert not (term[a] and trunc[a])
            if term[a] or trunc[a]:
                assert a not in env.agents
                assert infos[a]["outcome"] in OUTCOMES
                assert (infos[a]["outcome"] == "timeout") == trunc[a]
                finished[a] = infos[a]["outcome"]
            else:
                assert a in env.agents and infos[a]["outcome"] == "none"
        if not env.agents:
            break
    assert not env.agents
    assert set(finished) == set(env.possible_agents)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


@pytest.mark.parametrize(("deadlock_s", "outcome"), [(None, "timeout"), (4.0, "deadlock")])
def test_braking_cars_time_out_or_deadlock(smoke, deadlock_s, outcome):
    spec = spec_with(smoke, engine={"deadlock_time_s": deadlock_s})
    env = make(spec)
    env.reset(seed=0)
    horizon = spec.level(1).horizon_steps
    t = 0
    while env.agents and t < horizon:
        acts = {a: np.array([-1.0, 0.0], np.float32) for a in env.agents}
        _, _, term, trunc, infos = env.step(acts)
        t += 1
    assert not env.agents
    assert {i["outcome"] for i in infos.values()} == {outcome}
    if outcome == "timeout":
        assert t == horizon and all(trunc.values()) and not any(term.values())
    else:
        assert t < horizon and all(term.values()) and not any(trunc.values())


def test_two_cars_per_end(smoke):
    spec = spec_with(smoke, spawn={"agents_per_end": 2})
    env = make(spec, alphas=(0.1, 0.7))
    assert env.possible_agents == ["left_0", "left_1", "right_0", "right_1"]
    _, infos = env.reset(seed=0)
    assert [infos[a]["alpha"] for a in env.agents] == [0.1, 0.1, 0.7, 0.7]
    assert [infos[a]["role"] for a in env.agents] == ["left", "left", "right", "right"]
    env = make(spec, alphas=[0.0, 0.25, 0.5, 1.0])
    _, infos = env.reset(seed=0)
    assert [infos[a]["alpha"] for a in env.agents] == [0.0, 0.25, 0.5, 1.0]
    parallel_api_test(env, num_cycles=300)


def test_solo_episode_leaves_absent_cars_out(smoke):
    env = make(spec_with(smoke, spawn={"solo_prob": 1.0}))
    obs, infos = env.reset(seed=0)
    assert len(env.agents) == 1 and set(obs) == set(infos) == set(env.agents)
    acts = {a: env.action_space(a).sample() for a in env.agents}
    assert set(env.step(acts)[0]) == set(acts)


def test_spec_arguments():
    spec = default_spec()
    assert spec.name == "level1-6"
    env = narrow_road_v0.parallel_env()  # the default spec, level 1
    assert env.spec == spec and env.level == 1
    env = narrow_road_v0.parallel_env(level=3, spec=str(SMOKE))
    assert env.level_spec.road.geometry == ["arc"]
    with pytest.raises(TypeError, match="spec"):
        narrow_road_v0.parallel_env(spec=yaml.safe_load(SMOKE.read_text()))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"alphas": (1.5, 0.5)}, "alphas"),
        ({"alphas": -0.1}, "alphas"),
        ({"alphas": (0.1, 0.2, 0.3)}, "alphas"),
        ({"alphas": "selfish"}, "alphas"),
        ({"alphas": (float("nan"), 0.5)}, "alphas"),
        ({"level": 99}, "level"),
        ({"level": True}, "level"),
        ({"level": "1"}, "level"),
        ({"split": "holdout"}, "split"),
        ({"render_mode": "human"}, "render_mode"),
    ],
)
def test_bad_constructor_arguments(smoke, kwargs, match):
    with pytest.raises(ValueError, match=match):
        narrow_road_v0.parallel_env(**{"spec": smoke, **kwargs})


@pytest.mark.parametrize("seed", [1.5, "3", True, [1]])
def test_bad_seed(smoke, seed):
    env = make(smoke)
    with pytest.raises(TypeError, match="seed"):
        env.reset(seed=seed)


def test_bad_actions(smoke):
    env = make(smoke)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset(seed=0)
    ok = np.zeros(2, np.float32)
    bad = [
        ({"left_0": ok}, ValueError, "right_0"),
        ({"left_0": ok, "right_0": ok, "left_9": ok}, ValueError, "left_9"),
        ({"left_0": np.zeros(3), "right_0": ok}, ValueError, r"left_0.*shape"),
        ({"left_0": ok, "right_0": [0.0, np.nan]}, ValueError, r"right_0.*non-finite"),
        ({"left_0": ok, "right_0": [np.inf, 0.0]}, ValueError, r"right_0.*non-finite"),
        ({"left_0": ["a", "b"], "right_0": ok}, ValueError, r"left_0.*real"),
        ([ok, ok], ValueError, "dict"),
    ]
    for acts, err, match in bad:
        with pytest.raises(err, match=match):
            env.step(acts)
    # rejected steps leave the episode untouched
    assert env._engine.t[0] == 0
    env.step({"left_0": ok, "right_0": [1, 0]})  # integers are fine


def test_render(smoke):
    env = make(smoke, level=3, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert max(frame.shape[:2]) <= 800 and len(np.unique(frame.reshape(-1, 3), axis=0)) > 3
    env.step({a: np.ones(2, np.float32) for a in env.agents})
    assert env.render().shape == frame.shape  # one size per map
    env.close()
    with pytest.warns(UserWarning, match="render_mode"):
        assert make(smoke).render() is None  # no render_mode: a warning, no frame
