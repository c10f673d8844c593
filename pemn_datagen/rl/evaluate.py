"""Evaluation API: policies for each car, a level and held-out maps -> outcome rates."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

from ..config import Spec
from ..sim import codes
from ..sim.engine import NarrowRoadEngine
from ..sim.rollout import Outcomes, Rollout, held_out_maps, rollout
from ..sim.rule import RuleDriver, prior_config
from ..stats import by_alpha, ratio_rate
from .ppo import Policy

Driver = Policy | str  # a trained policy, or "rule"


def policy_fn(drivers: Sequence[Driver], rule_config=None):
    """An engine -> actions function that drives car a with drivers[a]. A policy that drives
    several cars acts for all of them in one call, and only for cars in play (the engine
    ignores the others' actions; theirs are zero). ``rule_config``: the "rule" cars' config
    (a ``RuleConfig``; default: the personality-blind rule driver)."""
    rule = RuleDriver(rule_config)
    groups: dict[int, tuple[Policy, list[int]]] = {}  # cars of each policy
    rule_cars = []
    for a, d in enumerate(drivers):
        if not isinstance(d, str):
            groups.setdefault(id(d), (d, []))[1].append(a)
        elif d == "rule":
            rule_cars.append(a)
        else:
            raise ValueError(f"drivers[{a}]: unknown driver {d!r}; use a Policy or 'rule'")

    def act(eng: NarrowRoadEngine) -> np.ndarray:
        out = np.zeros((eng.num_envs, eng.num_agents, 2), np.float32)
        if rule_cars:
            out[:, rule_cars] = rule(eng)[:, rule_cars]
        for pol, cars in groups.values():
            live = eng.status[:, cars] == codes.IN_PLAY  # (E, n)
            if not live.any():
                continue
            sub = np.zeros((eng.num_envs, len(cars), 2), np.float32)
            sub[live] = pol.act(eng.obs[:, cars][live], eng.alpha[:, cars][live])
            out[:, cars] = sub
        return out

    act.needs_obs = bool(groups)  # the rule driver reads the engine's state, not its obs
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
    return rollout(
        spec, level, maps, policy_fn(drivers), alphas=np.asarray(alphas)[None]
    ).outcomes()


def pair_success(
    spec: Spec,
    level: int,
    policy: Driver,
    pairs: Sequence[tuple[float, float]],
    episodes: int,
    seed: int = 0,
    split: str = "val",
) -> np.ndarray:
    """The share of episodes in which every car reaches its goal, for each personality pair
    (alpha of the left cars, of the right cars) with ``policy`` driving every car: one
    batched rollout of len(pairs) x episodes episodes, every pair on the same maps.
    ``policy`` "rule": the rule driver with the personality prior (``training.bc_prior``)
    that the conditioned clone imitates."""
    got = pair_rollouts(spec, level, policy, pairs, episodes, seed, split)
    return got.all_goal().reshape(len(pairs), episodes).mean(1)


def pair_rollouts(
    spec: Spec,
    level: int,
    policy: Driver,
    pairs: Sequence[tuple[float, float]],
    episodes: int,
    seed: int = 0,
    split: str = "val",
    rule_config=None,
) -> Rollout:
    """``sim.rollout.rollout`` of every personality pair on the same ``episodes`` held-out maps,
    in one batch: pair p's episodes are rows p x episodes ... (p + 1) x episodes - 1.
    ``rule_config``: the "rule" cars' config (default: the level's personality prior)."""
    maps = held_out_maps(spec, level, episodes, seed=seed, split=split)
    n_end = spec.level(level).spawn.agents_per_end
    alphas = np.repeat(np.array(pairs, np.float64), n_end, axis=1)  # (P, A)
    alphas = np.repeat(alphas, episodes, axis=0)  # (P x episodes, A)
    cfg = rule_config or prior_config(spec.training.bc_prior, level)
    drive = policy_fn([policy] * 2 * n_end, cfg)
    return rollout(spec, level, maps * len(pairs), drive, alphas=alphas)


class GridRollouts(NamedTuple):
    """``pair_rollouts`` of every (left, right) pair of the personality grid, with per-pair
    tables (n, n), rows the left car's alpha: ``collision`` the agent-level collision rate,
    ``success`` the share of episodes in which every car reached its goal."""

    collision: np.ndarray
    success: np.ndarray
    status: np.ndarray
    present: np.ndarray
    steps: np.ndarray


def grid_rollouts(
    spec: Spec, level: int, policy: Driver, episodes: int, seed: int = 0, split: str = "val",
    rule_config=None,
) -> GridRollouts:  # fmt: skip
    """Every pair of the personality grid on the same ``episodes`` held-out maps, one batch."""
    grid = spec.personality.alphas
    n = len(grid)
    pairs = [(a, b) for a in grid for b in grid]
    got = pair_rollouts(spec, level, policy, pairs, episodes, seed, split, rule_config)
    status, present, steps = got
    coll = ((status == codes.COLLISION) & present).sum(1) / present.sum(1)
    coll = coll.reshape(n, n, episodes).mean(2)
    succ = got.all_goal().reshape(n, n, episodes).mean(2)
    return GridRollouts(coll, succ, status, present, steps)


def clone_score(spec: Spec, level: int, policy: Policy, episodes: int, seed: int = 0) -> dict:
    """A conditioned clone's validation score (``training.bc_candidates``): mean episode
    success and agent collision rate over the personality grid, ``episodes`` a pair, and the
    collision rate by alpha."""
    g = grid_rollouts(spec, level, policy, episodes, seed, split="val")
    return {"success": float(g.success.mean()), "collision": float(g.collision.mean()),
            "collision_by_alpha": by_alpha(g.collision)}  # fmt: skip


def pair_policy(root, spec: Spec, level: int, alphas: tuple[float, float]) -> tuple[Policy, str]:
    """The population's policy for a personality pair: its fine-tune if trained, else the
    level's conditioned base (given the pair's alphas as input). Returns (policy, job name)."""
    from .checkpoints import load_policy
    from .jobs import Job, job_dir, job_key

    tr = spec.training
    base = Job(level, "pemn", None, tr.budget_agent_steps)
    base_key = job_key(spec, base, None)
    pair = Job(level, "pemn", tuple(alphas), tr.pair_budget_agent_steps, "pemn-base")
    for job, key in ((pair, job_key(spec, pair, base_key)), (base, base_key)):
        d = job_dir(root, job, key)
        if (d / "job.json").is_file():
            return load_policy(d), d.name
    raise FileNotFoundError(f"{job_dir(root, base, base_key)}: level {level} has no trained "
                            "PeMN base; run `pemn-datagen train` first")  # fmt: skip


class GridTables(NamedTuple):
    """The population over the personality grid (rows the left car's alpha): per-pair
    agent-level goal (success) and collision rates (n, n), the collision rate's standard error
    (episodes as the unit), and the job that drove each pair (row-major)."""

    alphas: list[float]
    success: np.ndarray
    collision: np.ndarray
    collision_se: np.ndarray
    sources: list[str]


def population_grid(
    root, spec: Spec, level: int, episodes: int = 100, seed: int = 0,
    on_progress: Callable[[int, int, str], None] | None = None,
) -> GridTables:  # fmt: skip
    """Success and collision rates over the personality grid on held-out test maps, each pair
    driven by its population policy (``pair_policy``); ``on_progress(done, total, pair)``
    after each pair."""
    grid = spec.personality.alphas
    n = len(grid)
    succ, coll, se = np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n))
    sources = []
    n_end = spec.level(level).spawn.agents_per_end
    maps = held_out_maps(spec, level, episodes, seed=seed, split="test")
    for i, al in enumerate(grid):
        for j, ar in enumerate(grid):
            pol, name = pair_policy(root, spec, level, (al, ar))
            sources.append(name)
            alphas = np.array([[al] * n_end + [ar] * n_end])
            status, present, _ = rollout(spec, level, maps, policy_fn([pol] * 2 * n_end),
                                                alphas=alphas)  # fmt: skip
            succ[i, j] = ratio_rate((status == codes.GOAL) & present, present)[0]
            coll[i, j], se[i, j] = ratio_rate((status == codes.COLLISION) & present, present)
            if on_progress:
                on_progress(i * n + j + 1, n * n, f"level {level} pair ({al:g}, {ar:g})")
    return GridTables(list(grid), succ, coll, se, sources)


def population_policy(
    root, spec: Spec, level: int, algo: str, alphas: tuple[float, float] | None
) -> tuple[Policy, str]:
    """A trained policy of the population: PeMN for a personality pair (see pair_policy),
    or a baseline (``algo`` ippo / mappo / mfpo, ``alphas`` None). Returns (policy, job
    directory name, which is the checkpoint id)."""
    from .checkpoints import load_policy
    from .jobs import baseline_job, job_dir, job_key

    if algo == "pemn":
        if alphas is None:
            raise ValueError("population_policy: PeMN needs a personality pair")
        return pair_policy(root, spec, level, alphas)
    job = baseline_job(spec, level, algo)
    d = job_dir(root, job, job_key(spec, job, None))
    if not (d / "job.json").is_file():
        raise FileNotFoundError(f"{d}: level {level} has no trained {algo}; train it first")
    return load_policy(d), d.name
