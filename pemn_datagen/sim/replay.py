"""Log-replay traffic: drive cars of the engine from recorded trajectories.

A :class:`ReplayLog` is one recorded episode: its map and, per agent slot, the poses,
commands, flags and outcome of the dataset's ``steps`` and ``agents`` tables. Read them
from a dataset or from an in-memory batch with ``pemn_datagen.data.logs`` (this module knows
nothing of files).

>>> logs = data.logs.load_episodes(root, ["L1-test-pemn-0.0-1.0-000003"])
>>> eng.reset(maps=[log.map for log in logs])
>>> for e, log in enumerate(logs):
...     apply(eng, e, log, agents=[1])   # car 1 follows its log; car 0 is the ego
>>> out = eng.step(policy(eng))          # the actions of car 1 are ignored

The ego takes the start and goal of the recorded car of its slot and is driven by a policy;
the replayed cars follow their logs exactly, end as their logs ended, and are bodies the
ego can collide with (such a collision counts for the ego only). :class:`ReplayDriver` does
the installing from inside any rollout loop that takes an actor (``record``,
``sim.rollout.rollout``); ``data.logs.record_replay`` records a replayed batch with the recorder.

The dataset stores poses in float32 with yaw wrapped to [-pi, pi); :meth:`ReplayLog.kin`
turns them into engine poses that the recorder writes back bit for bit, so replaying every
car of an episode reproduces its ``steps`` rows and outcomes exactly: x, y, yaw, speed,
accel, the commands and the flags bit for bit; the columns the recorder derives from the
engine's float64 state (vx, vy, yaw_rate, s, d) to float32 rounding (the log holds no more).
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..scenario import RoadMap
from .engine import NarrowRoadEngine

Policy = Callable[[NarrowRoadEngine], np.ndarray]


class ReplayError(ValueError):
    """A log that cannot be replayed as asked (unknown episode, map not reproducible, ...)."""


@dataclass
class ReplayLog:
    """One recorded episode, per agent slot (T = recorded steps, A = agent slots).

    Row t is the state after t engine steps, as in the ``steps`` table; rows of an absent
    car are zeros.
    """

    episode_id: str
    level: int
    split: str
    map: RoadMap  # the episode's map (present and start steps as recorded)
    pose: np.ndarray  # (T, A, 4) float32 x, y, yaw (wrapped to [-pi, pi)), speed
    command: np.ndarray  # (T, A, 2) float32 accel_cmd [m/s^2], steer_cmd [rad] from row t
    valid: np.ndarray  # (T, A) bool
    collided: np.ndarray  # (T, A) bool
    offroad: np.ndarray  # (T, A) bool
    present: np.ndarray  # (A,) bool
    outcome: np.ndarray  # (A,) int8 status code (GOAL ... TIMEOUT; ABSENT if absent)
    outcome_step: np.ndarray  # (A,) int32 (-1 if none)
    policy: list[str] = field(default_factory=list)  # (A,) the policy that drove each slot

    @property
    def num_steps(self) -> int:
        return self.pose.shape[0]

    @property
    def num_agents(self) -> int:
        return self.pose.shape[1]

    def kin(self, agent: int) -> np.ndarray:
        """Agent ``agent``'s poses as engine state (T, 4) float64.

        A recorded yaw is float32 of the engine's yaw wrapped to [-pi, pi); float32(pi) lies
        just outside that interval, so a yaw recorded as +-float32(pi) is moved inside it
        (by < 1e-6 rad) to one that the recorder wraps and rounds back to the same float32.
        """
        out = self.pose[:, agent].astype(np.float64)
        yaw = out[:, 2]
        yaw[(yaw < -math.pi) & (yaw >= -math.pi - 1e-6)] = -math.pi
        yaw[(yaw > math.pi) & (yaw <= math.pi + 1e-6)] = math.pi - 1e-9
        return out


def apply(
    eng: NarrowRoadEngine, env: int, log: ReplayLog, agents: Sequence[int] | None = None
) -> list[int]:
    """Replay ``agents`` (default: every present car) of ``log`` in env ``env``, which must
    have just been reset on the log's map. Returns the replayed agent slots."""
    if eng.level != log.level or eng.num_agents != log.num_agents:
        raise ReplayError(
            f"apply: log {log.episode_id!r} is of level {log.level} with "
            f"{log.num_agents} agents; the engine runs level {eng.level} with "
            f"{eng.num_agents}"
        )
    slots = [int(a) for a in (np.flatnonzero(log.present) if agents is None else agents)]
    for a in slots:
        if not 0 <= a < log.num_agents or not log.present[a]:
            raise ReplayError(f"apply: car {a} is not present in log {log.episode_id!r}")
        start = eng.spawn[env, a, :2].astype(np.float32)
        if not np.allclose(start, log.pose[0, a, :2], rtol=0.0, atol=1e-3):
            raise ReplayError(
                f"apply: env {env} is not on the map of log "
                f"{log.episode_id!r}: car {a} starts at {start.tolist()}, its "
                f"log at {log.pose[0, a, :2].tolist()}"
            )
        eng.set_replay(
            env, a, log.kin(a), int(log.outcome[a]), int(log.outcome_step[a]), log.command[:, a]
        )
    return slots


class ReplayDriver:
    """An actor (engine -> actions) for rollout loops: on its first call on an engine it
    replays ``logs[e]`` in env e (``agents`` of each, default every present car); then it
    returns ``policy``'s actions (zeros without one) for the cars that are not replayed.

    The engine must have been reset on ``[log.map for log in logs]`` and not stepped yet;
    replay ends with each env's episode (an auto-reset does not re-install it).
    """

    def __init__(
        self,
        logs: Sequence[ReplayLog],
        policy: Policy | None = None,
        agents: Sequence[int] | None = None,
    ):
        self.logs = list(logs)
        self.policy = policy
        self.agents = None if agents is None else [int(a) for a in agents]
        self._engine: weakref.ref | None = None
        self._zeros: np.ndarray | None = None

    def install(self, eng: NarrowRoadEngine) -> None:
        if len(self.logs) != eng.num_envs:
            raise ReplayError(f"ReplayDriver: {len(self.logs)} logs for {eng.num_envs} envs")
        for e, log in enumerate(self.logs):
            apply(eng, e, log, self.agents)
        self._engine = weakref.ref(eng)

    def __call__(self, eng: NarrowRoadEngine) -> np.ndarray:
        if self._engine is None or self._engine() is not eng:
            self.install(eng)
        if self.policy is not None:
            return self.policy(eng)
        shape = (eng.num_envs, eng.num_agents, 2)
        if self._zeros is None or self._zeros.shape != shape:
            self._zeros = np.zeros(shape, np.float32)
        return self._zeros
