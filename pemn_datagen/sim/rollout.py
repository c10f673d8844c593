"""Roll policies out on a fixed set of maps and count outcomes: the evaluation primitive
that the rule-driver check, the demo and later the trainer's evaluation share."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..scenario import RoadMap, sample_map
from ..spec import Spec
from . import kernels as K
from .engine import NarrowRoadEngine, map_seed

Policy = Callable[[NarrowRoadEngine], np.ndarray]


@dataclass
class Outcomes:
    """Per-agent outcome counts over a set of episodes (absent agents excluded)."""

    counts: dict[str, int]
    agents: int
    episodes: int
    all_goal: int  # episodes in which every present car reached its goal
    mean_steps: float

    def rate(self, name: str) -> float:
        return self.counts.get(name, 0) / max(self.agents, 1)

    @property
    def episode_success(self) -> float:
        return self.all_goal / max(self.episodes, 1)


def held_out_maps(
    spec: Spec, level: int, n: int, seed: int = 0, split: str = "test"
) -> list[RoadMap]:
    lv = spec.level(level)
    return [sample_map(lv, spec.engine, map_seed(split, seed, i)) for i in range(n)]


def solo(maps: list[RoadMap], end: str = "left") -> list[RoadMap]:
    """The same maps with only the cars of one end present."""
    out = []
    for m in maps:
        keep = m.direction > 0 if end == "left" else m.direction < 0
        out.append(dataclasses.replace(m, present=keep.copy()))
    return out


def run_episodes(
    spec: Spec,
    level: int,
    maps: list[RoadMap],
    policy: Policy,
    alphas: object = 0.5,
    threads: int | None = None,
) -> Outcomes:
    """One episode per map, all in one batch; returns the outcome counts."""
    status, present, steps = rollout_status(spec, level, maps, policy, alphas, threads)
    counts: dict[str, int] = {}
    for code in (K.GOAL, K.COLLISION, K.OFFROAD, K.DEADLOCK, K.TIMEOUT):
        counts[K.OUTCOME_NAMES[code]] = int(((status == code) & present).sum())
    all_goal = int(all_goal_episodes(status, present).sum())
    return Outcomes(counts, int(present.sum()), len(maps), all_goal, float(steps.mean()))


def all_goal_episodes(status: np.ndarray, present: np.ndarray) -> np.ndarray:
    """(E,) whether every present car of each episode reached its goal (episode success)."""
    return np.all((status == K.GOAL) | ~present, axis=1)


def rollout_status(
    spec: Spec,
    level: int,
    maps: list[RoadMap],
    policy: Policy,
    alphas: object = 0.5,
    threads: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One episode per map, all in one batch; returns each car's final status (E, A), which
    cars were present (E, A) and each episode's length in steps (E,)."""
    eng = NarrowRoadEngine(spec, level, len(maps), autoreset=False, alphas=alphas, threads=threads)
    eng.reset(maps=maps)
    finished = np.zeros(len(maps), bool)
    steps = np.zeros(len(maps), np.int64)
    while not finished.all():
        out = eng.step(policy(eng))
        newly = out.env_done & ~finished
        steps[newly] = eng.t[newly]
        finished |= out.env_done
    return eng.status.copy(), eng.present.copy(), steps
