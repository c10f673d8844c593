"""Evidence that a spec's levels are drivable and that its population drives by personality:
the rule driver alone and in pairs (``rule-check``; its pass/fail verdict is in ``verdict``),
with the personality prior, and the population over the personality grid (``grid``)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..config import Spec
from ..rl.evaluate import population_grid
from ..sim.rollout import Outcomes, held_out_maps, rollout, solo
from ..sim.rule import RuleDriver, prior_config
from ..stats import alpha_trend, by_alpha, by_alpha_se


@dataclass
class RuleCheck:
    """The personality-blind rule driver on one level's held-out (test) maps: a lone car
    (the left end's), then both, and the seconds it took."""

    level: int
    lone: Outcomes
    pair: Outcomes
    seconds: float


def rule_check(
    spec: Spec, level: int, n: int, seed: int = 0, threads: int | None = None
) -> RuleCheck:
    """The rule driver on ``n`` held-out maps of ``level``: alone, then two cars."""
    t0 = time.perf_counter()
    driver = RuleDriver()
    maps = held_out_maps(spec, level, n, seed=seed)
    lone = rollout(spec, level, solo(maps), driver, threads=threads).outcomes()
    pair = rollout(spec, level, maps, driver, threads=threads).outcomes()
    return RuleCheck(level, lone, pair, time.perf_counter() - t0)


def prior_pairs(spec: Spec) -> list[tuple[float, float]]:
    """The pairs ``prior_check`` drives: each diagonal pair and the two most mixed ones."""
    grid = spec.personality.alphas
    return [(a, a) for a in grid] + [(grid[0], grid[-1]), (grid[-1], grid[0])]


def prior_check(
    spec: Spec, level: int, n: int, seed: int = 0, threads: int | None = None
) -> list[Outcomes]:
    """Rule drivers with the spec's personality prior (``training.bc_prior``) on held-out
    maps, one result per pair of :func:`prior_pairs`."""
    maps = held_out_maps(spec, level, n, seed=seed)
    driver = RuleDriver(prior_config(spec.training.bc_prior, level))
    return [
        rollout(spec, level, maps, driver, alphas=list(p), threads=threads).outcomes()
        for p in prior_pairs(spec)
    ]


def grid_report(
    root: Path, spec: Spec, level: int, episodes: int, seed: int = 0,
    on_progress: Callable[[int, int, str], None] | None = None,
) -> dict:  # fmt: skip
    """The population over the personality grid on held-out test maps: per-pair success and
    collision tables, the collision rate by alpha with standard errors (episodes as the
    unit) and its least-squares trend in the pair's mean alpha (``grid --json``)."""
    g = population_grid(root, spec, level, episodes, seed, on_progress)
    rate, se = by_alpha(g.collision), by_alpha_se(g.collision_se)
    slope, slope_se = alpha_trend(g.alphas, g.collision, g.collision_se)
    return {
        "episodes": episodes, "alphas": g.alphas, "sources": g.sources,
        "success": g.success.tolist(), "collision": g.collision.tolist(),
        "collision_se": g.collision_se.tolist(), "collision_by_alpha": rate,
        "collision_by_alpha_se": se, "collision_slope": slope, "collision_slope_se": slope_se,
    }  # fmt: skip
