"""Log-replay traffic: replayed cars follow their logs exactly, the ego is judged as usual."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from pemn_datagen.data import logs as L
from pemn_datagen.data.manifest import file_entry
from pemn_datagen.data.record import EpisodeBatch, record
from pemn_datagen.data.tables import batch_tables, write_parquet
from pemn_datagen.sim import codes
from pemn_datagen.sim import replay as R
from pemn_datagen.sim.engine import NarrowRoadEngine
from pemn_datagen.sim.rollout import held_out_maps
from pemn_datagen.sim.rule import RuleDriver

# columns recomputed by the recorder from the float64 state: the replay holds the float32
# poses, so these agree to float32 rounding only
DERIVED = ("vx", "vy", "yaw_rate", "s", "d")


def _ids(prefix: str, n: int) -> list[str]:
    return [f"{prefix}-{i:06d}" for i in range(n)]


def _rule(spec, level: int, n: int = 4) -> EpisodeBatch:
    maps = held_out_maps(spec, level, n, split="train")
    return record(spec, level, "train", maps, RuleDriver(), np.nan, ["rule"] * 2, [""] * 2,
                  _ids(f"L{level}-train-rule", n), threads=1)  # fmt: skip


@pytest.fixture(scope="module")
def rule1(smoke) -> EpisodeBatch:
    return _rule(smoke, 1)


@pytest.fixture(scope="module")
def rule3(smoke) -> EpisodeBatch:
    return _rule(smoke, 3)


def _clear_road(m):
    """Both cars on the centreline, the obstacles moved far off the road."""
    spawn = m.spawn.copy()
    spawn[:, 1] = 0.0
    obstacles = m.obstacles.copy()
    obstacles[:, 1] += 500.0
    return dataclasses.replace(m, spawn=spawn, obstacles=obstacles)


@pytest.fixture(scope="module")
def events(smoke) -> EpisodeBatch:
    """Level 1, obstacles away: a head-on collision (both flat out on the centreline), and
    a car steering off the road while the other stops and deadlocks."""
    maps = [_clear_road(m) for m in held_out_maps(smoke, 1, 2, split="train")]
    maps = [dataclasses.replace(m, start_step=np.zeros_like(m.start_step)) for m in maps]

    def actor(eng):
        act = np.zeros((eng.num_envs, eng.num_agents, 2), np.float32)
        act[0] = (1.0, 0.0)
        act[1, 0] = (1.0, 1.0)
        act[1, 1] = (-1.0, 0.0)
        return act

    return record(smoke, 1, "train", maps, actor, np.nan, ["scripted"] * 2, [""] * 2,
                  _ids("L1-train-events", 2), threads=1)  # fmt: skip


def _assert_same_recording(orig: EpisodeBatch, rep: EpisodeBatch) -> None:
    assert np.array_equal(rep.num_steps, orig.num_steps)
    assert np.array_equal(rep.outcome, orig.outcome)
    assert np.array_equal(rep.outcome_step, orig.outcome_step)
    for c, want in orig.steps.items():
        got = rep.steps[c]
        if c in DERIVED:
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-4, err_msg=c)
        else:
            assert np.array_equal(got, want), f"column {c} differs"
    for k in ("collision_with", "pass_step", "yielder", "yield_step", "first_collision_step"):
        assert np.array_equal(rep.labels[k], orig.labels[k]), k


# ------------------------------------------------------------------ whole-episode replay
@pytest.mark.parametrize("name", ["rule1", "rule3", "events"])
def test_full_replay_reproduces_the_log(name, smoke, request):
    orig = request.getfixturevalue(name)
    rep = L.record_replay(smoke, L.logs_from_batch(orig), threads=1)
    _assert_same_recording(orig, rep)
    assert rep.policy == ["replay", "replay"]


def test_events_cover_every_ending(events, rule1):
    assert events.outcome.tolist() == [
        [codes.COLLISION, codes.COLLISION],
        [codes.OFFROAD, codes.DEADLOCK],
    ]
    assert events.labels["collision_with"][0].tolist() == ["car", "car"]
    # a car heading along -x is recorded with yaw float32(-pi), outside [-pi, pi) in float64
    right = rule1.steps["yaw"][:, 0, 1]
    assert (right == np.float32(-math.pi)).any()


def test_replayed_car_follows_its_log_not_its_actions(smoke, events):
    logs = L.logs_from_batch(events)
    eng = NarrowRoadEngine(smoke, 1, 2, autoreset=False, threads=1)
    eng.reset(maps=[log.map for log in logs])
    for e, log in enumerate(logs):
        assert R.apply(eng, e, log) == [0, 1]
    rng = np.random.default_rng(0)
    while not eng.env_done.all():
        eng.step(rng.uniform(-1, 1, (2, 2, 2)))  # ignored for replayed cars
        t = eng.t
        for e, log in enumerate(logs):
            if t[e] < log.num_steps:
                moving = log.valid[t[e]]
                np.testing.assert_array_equal(
                    eng.poses()[e, moving, :2].astype(np.float32), log.pose[t[e], moving, :2]
                )
    assert eng.status.tolist() == events.outcome.tolist()
    assert eng.outcome_step.tolist() == events.outcome_step.tolist()


# ------------------------------------------------------------------ ego against replay
def test_rule_ego_against_a_yielding_partner_reaches_its_goal(smoke, rule1, rule3):
    tried = 0
    for orig in (rule1, rule3):
        logs = L.logs_from_batch(orig)
        for e, log in enumerate(logs):
            partner = int(orig.labels["yielder"][e])
            if partner < 0:
                continue
            ego = 1 - partner
            rep = L.record_replay(smoke, [log], RuleDriver(), agents=[partner], threads=1)
            assert rep.policy[partner] == "replay" and rep.policy[ego] == "rule"
            assert rep.outcome[0, ego] == codes.GOAL == orig.outcome[e, ego]
            # the partner is the log; the ego, the same driver against it, drives as it did
            T = int(orig.num_steps[e])
            for c in ("x", "y", "yaw", "speed", "valid"):
                assert np.array_equal(rep.steps[c][0, :T, partner], orig.steps[c][e, :T, partner])
            np.testing.assert_allclose(
                rep.steps["x"][0, :T, ego], orig.steps["x"][e, :T, ego], rtol=0, atol=1e-3
            )
            tried += 1
    assert tried >= 2


def _pursue(target: int, ego: int):
    """Flat out, steering straight at car ``target``."""

    def actor(eng):
        act = np.zeros((eng.num_envs, eng.num_agents, 2), np.float32)
        k = eng.kin
        want = np.arctan2(k[:, target, 1] - k[:, ego, 1], k[:, target, 0] - k[:, ego, 0])
        err = (want - k[:, ego, 2] + math.pi) % (2 * math.pi) - math.pi
        act[:, ego, 0] = 1.0
        act[:, ego, 1] = np.clip(3.0 * err / eng.spec.engine.steer_max_rad, -1.0, 1.0)
        return act

    return actor


def test_ego_collision_with_a_replayed_car_counts_for_the_ego(smoke):
    maps = [_clear_road(m) for m in held_out_maps(smoke, 1, 2, split="train")]
    orig = record(smoke, 1, "train", maps, RuleDriver(), np.nan, ["rule"] * 2, [""] * 2,
                  _ids("L1-train-clear", 2), threads=1)  # fmt: skip
    assert (orig.outcome == codes.GOAL).all()  # no collision in the log
    logs = L.logs_from_batch(orig)
    rep = L.record_replay(smoke, logs, _pursue(1, 0), agents=[1], policy_name="pursuit",
                          threads=1)  # fmt: skip
    assert (rep.outcome[:, 0] == codes.COLLISION).all()
    assert rep.labels["collision_with"][:, 0].tolist() == ["car", "car"]
    for e in range(2):
        t = int(rep.outcome_step[e, 0])
        assert rep.steps["collided"][e, t, 0] and not rep.steps["collided"][e, :, 1].any()
        assert t < orig.outcome_step[e, 1]  # hit while the replayed car was on the road
    # the replayed car is never judged: it drives on through its log to its goal
    assert np.array_equal(rep.outcome[:, 1], orig.outcome[:, 1])
    assert np.array_equal(rep.outcome_step[:, 1], orig.outcome_step[:, 1])
    for e in range(2):
        T = int(rep.num_steps[e])  # the episode ended with the replayed car's goal
        assert T == orig.outcome_step[e, 1] + 1
        for c in ("x", "y", "yaw", "speed", "valid"):
            assert np.array_equal(rep.steps[c][e, :T, 1], orig.steps[c][e, :T, 1]), c


def test_ego_observes_replayed_cars(smoke, rule1):
    log = L.logs_from_batch(rule1)[0]
    live = NarrowRoadEngine(smoke, 1, 1, autoreset=False, threads=1)
    live.reset(maps=[log.map])
    rep = NarrowRoadEngine(smoke, 1, 1, autoreset=False, threads=1)
    rep.reset(maps=[log.map])
    R.apply(rep, 0, log, agents=[1])
    drive = RuleDriver()
    worst = 0.0
    for _ in range(int(log.outcome_step[1])):
        live.step(drive(live))
        rep.step(drive(rep))
        worst = max(worst, float(np.abs(rep.obs[0, 0] - live.obs[0, 0]).max()))
    assert worst < 1e-4  # the ego's observation of the replayed car is that of the live one


# ------------------------------------------------------------------ from a dataset
def _write_dataset(root, batches, spec=None):
    """The batches' tables and a manifest that lists them; its spec is ``spec``'s (none: a
    manifest whose spec is missing, which a reader must be given one for)."""
    files = []
    for b in batches:
        for name, table in batch_tables(b).items():
            p = root / name / f"level-{b.level}" / "part-train-rule-000.parquet"
            p.parent.mkdir(parents=True, exist_ok=True)
            write_parquet(table, p, durable=False)
            files.append(file_entry(root, p))
    doc = {"spec": None, "spec_hash": None, "files": files}
    if spec is not None:
        doc |= {"spec": spec.model_dump(mode="json"), "spec_hash": spec.spec_hash()}
    (root / "manifest.json").write_text(json.dumps(doc))


def test_load_episode_from_parquet_and_replay(smoke, rule1, rule3, tmp_path):
    _write_dataset(tmp_path, [rule1, rule3], smoke)
    for orig in (rule1, rule3):
        logs = L.load_episodes(tmp_path, list(reversed(orig.episode_id)))[::-1]
        for log, want in zip(logs, L.logs_from_batch(orig), strict=True):
            assert log.episode_id == want.episode_id and log.level == orig.level
            for f in ("pose", "command", "valid", "collided", "offroad", "present", "outcome",
                      "outcome_step"):  # fmt: skip
                assert np.array_equal(getattr(log, f), getattr(want, f)), f
            assert log.map.seed == want.map.seed
            assert np.array_equal(log.map.centerline, want.map.centerline)
            assert np.array_equal(log.map.spawn, want.map.spawn)
        _assert_same_recording(orig, L.record_replay(smoke, logs, threads=1))
    one = L.load_episode(tmp_path, rule3.episode_id[2], spec=smoke)
    assert one.level == 3 and one.num_steps == rule3.num_steps[2]
    with pytest.raises(R.ReplayError, match="no episode 'nope'"):
        L.load_episode(tmp_path, "nope")


def test_load_refuses_a_map_the_seed_does_not_reproduce(smoke, rule1, events, tmp_path):
    edited = dataclasses.replace(rule1, maps=[_clear_road(m) for m in rule1.maps])
    _write_dataset(tmp_path / "a", [edited])
    with pytest.raises(R.ReplayError, match="does not reproduce the recorded map"):
        L.load_episode(tmp_path / "a", edited.episode_id[0], spec=smoke)
    with pytest.raises(R.ReplayError, match="manifest.json"):
        L.load_episode(tmp_path / "a", edited.episode_id[0])
    _write_dataset(tmp_path / "b", [events])  # start steps edited
    with pytest.raises(R.ReplayError, match=r"start steps \[0, 0\]\) differ from map seed"):
        L.load_episode(tmp_path / "b", events.episode_id[0], spec=smoke)


# ------------------------------------------------------------------ engine bookkeeping
def test_set_replay_checks_and_reset_clears(smoke, rule1):
    log = L.logs_from_batch(rule1)[0]
    eng = NarrowRoadEngine(smoke, 1, 1, autoreset=True, threads=1)
    eng.reset(maps=[log.map])
    kin = log.kin(0)
    with pytest.raises(ValueError, match="end status"):
        eng.set_replay(0, 0, kin, codes.IN_PLAY, 5)
    with pytest.raises(ValueError, match="outside the log"):
        eng.set_replay(0, 0, kin, codes.GOAL, log.num_steps)
    with pytest.raises(ValueError, match=r"\(T, 4\)"):
        eng.set_replay(0, 0, kin[:, :3], codes.GOAL, 5)
    R.apply(eng, 0, log)
    assert eng.replay.all()
    with pytest.raises(R.ReplayError, match="not present"):
        R.apply(eng, 0, dataclasses.replace(log, present=np.array([True, False])), [1])
    eng.step(np.zeros((1, 2, 2)))
    with pytest.raises(ValueError, match="start of an episode"):
        eng.set_replay(0, 0, kin, codes.GOAL, int(log.outcome_step[0]))
    done = False
    while not done:
        done = bool(eng.step(np.zeros((1, 2, 2))).env_done[0])
    assert not eng.replay.any()  # the auto-reset started an episode on another map
    assert eng.t[0] == 0
    eng.reset(maps=[log.map])
    R.apply(eng, 0, log, agents=[0])
    assert eng.replay.tolist() == [[True, False]]
    eng.reset(maps=[log.map])
    assert not eng.replay.any()


def test_apply_refuses_another_map(smoke, rule1):
    logs = L.logs_from_batch(rule1)
    eng = NarrowRoadEngine(smoke, 1, 1, autoreset=False, threads=1)
    eng.reset(maps=[logs[1].map])
    with pytest.raises(R.ReplayError, match="not on the map"):
        R.apply(eng, 0, logs[0])
