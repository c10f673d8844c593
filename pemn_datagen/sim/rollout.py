"""Roll policies out on a fixed set of maps and count outcomes: the evaluation primitive
(:func:`rollout`) that the rule-driver check, the trainer's evaluation, the population's
grid and the ego's table share."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..config import Spec
from ..scenario import RoadMap, sample_map
from . import codes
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


class Rollout(NamedTuple):
    """One episode per map, run to its end: each car's final status (E, A), which cars were
    present (E, A) and each episode's length in steps (E,)."""

    status: np.ndarray
    present: np.ndarray
    steps: np.ndarray

    def all_goal(self) -> np.ndarray:
        """(E,) whether every present car of each episode reached its goal (episode success)."""
        return np.all((self.status == codes.GOAL) | ~self.present, axis=1)

    def outcomes(self) -> Outcomes:
        """The per-agent outcome counts (absent cars excluded)."""
        status, present = self.status, self.present
        counts = {
            codes.OUTCOME_NAMES[code]: int(((status == code) & present).sum())
            for code in codes.ENDED
        }
        return Outcomes(counts, int(present.sum()), len(status), int(self.all_goal().sum()),
                        float(self.steps.mean()))  # fmt: skip


def rollout(
    spec: Spec,
    level: int,
    maps: list[RoadMap],
    policy: Policy,
    alphas: object = 0.5,
    threads: int | None = None,
) -> Rollout:
    """One episode per map, all in one batch, each run to its end."""
    eng = NarrowRoadEngine(spec, level, len(maps), autoreset=False, alphas=alphas, threads=threads)
    eng.reset(maps=maps)
    finished = np.zeros(len(maps), bool)
    steps = np.zeros(len(maps), np.int64)
    while not finished.all():
        out = eng.step(policy(eng))
        newly = out.env_done & ~finished
        steps[newly] = eng.t[newly]
        finished |= out.env_done
    return Rollout(eng.status.copy(), eng.present.copy(), steps)
