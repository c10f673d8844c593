"""Evaluation API: policies for each car, a level and held-out maps -> outcome rates."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..sim.engine import NarrowRoadEngine
from ..sim.rollout import Outcomes, held_out_maps, run_episodes
from ..sim.rule import RuleDriver
from ..spec import Spec
from .ppo import Policy

Driver = Policy | str  # a trained policy, or "rule"


def policy_fn(drivers: Sequence[Driver]):
    """An engine -> actions function that drives car a with drivers[a]."""
    rule = RuleDriver()

    def act(eng: NarrowRoadEngine) -> np.ndarray:
        out = np.zeros((eng.num_envs, eng.num_agents, 2), np.float32)
        rule_actions = rule(eng) if any(isinstance(d, str) for d in drivers) else None
        for a, d in enumerate(drivers):
            if isinstance(d, str):
                if d != "rule":
                    raise ValueError(f"drivers[{a}]: unknown driver {d!r}; use a Policy or 'rule'")
                out[:, a] = rule_actions[:, a]
            else:
                out[:, a] = d.act(eng.obs[:, a], eng.alpha[:, a])
        return out

    return act


def evaluate(
    spec: Spec,
    level: int,
    drivers: Sequence[Driver],
    alphas: Sequence[float],
    episodes: int = 200,
    seed: int = 0,
    split: str = "test",
) -> Outcomes:
    """Roll out ``episodes`` episodes on held-out maps; car a is driven by drivers[a] with
    personality alphas[a] (a per-car list, left cars first)."""
    maps = held_out_maps(spec, level, episodes, seed=seed, split=split)
    n_agents = maps[0].num_agents
    if len(drivers) != n_agents or len(alphas) != n_agents:
        raise ValueError(f"drivers, alphas: need one per car ({n_agents}), got "
                         f"{len(drivers)} and {len(alphas)}")  # fmt: skip
    return run_episodes(spec, level, maps, policy_fn(drivers), alphas=np.asarray(alphas)[None])
