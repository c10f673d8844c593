"""Ego training: the population's PPO on a view of the engine in which only the ego car is in
play (:class:`EgoEnv`), with a centralised critic; its jobs are cached by key."""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from ..config import Spec
from ..data.logs import load_episodes
from ..io import content_key, is_temp
from ..layout import Layout
from ..rl.nets import Critic, other_cars, valid_rows
from ..rl.ppo import IterStats, Policy, Trainer
from ..sim import kernels as K
from ..sim.engine import NarrowRoadEngine, StepOutput
from ..sim.replay import ReplayError, ReplayLog, apply
from .traffic import (
    BASELINES,
    GRID,
    MODES,
    RULE,
    EgoError,
    Traffic,
    _check_compatible,
    _check_root,
    _restart,
    check_train_traffic,
    population_spec,
    reactive_traffic,
    traffic_filter,
)

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------- training
class EgoEnv:
    """The trainer's view of a batched engine with one ego car per env.

    Only the ego is reported in play (``status``), so only its transitions enter PPO; the
    other cars are background traffic: ``traffic`` policies (reactive, one drawn per
    episode) or ``logs`` (replay, one drawn per episode, every car but the ego replayed).
    An env starts a new episode as soon as its ego's has ended (``env_done`` of the
    returned step output; the last observation is in ``final_obs``).

    Attributes: ``ego`` (E, A) bool, the ego car of each env; ``kind`` (E,) int, the
    traffic (reactive) or log (replay) index of each env's episode.
    """

    def __init__(
        self,
        eng: NarrowRoadEngine,
        mode: str,
        traffic: Sequence[Traffic] = (),
        logs: Sequence[ReplayLog] = (),
        seed: int = 0,
    ):
        if mode not in MODES:
            raise EgoError(f"mode: unknown mode {mode!r}; use {' or '.join(MODES)}")
        if mode == "reactive" and not traffic:
            raise EgoError("reactive ego training needs background traffic policies")
        if mode == "replay" and not logs:
            raise EgoError("replay ego training needs recorded episodes")
        self.eng, self.mode = eng, mode
        self.traffic, self.logs = list(traffic), list(logs)
        eng.autoreset = False  # episodes restart here, when the ego's ends
        self.rng = np.random.default_rng([seed, 0xE90])
        E, A = eng.num_envs, eng.num_agents
        self.ego = np.zeros((E, A), np.bool_)
        self.kind = np.zeros(E, np.int64)
        self.num_envs, self.num_agents, self.obs_dim = E, A, eng.obs_dim
        self.episodes_started = 0
        # traffic of one policy is driven by one call (the rule drives all its alphas): the
        # group of each traffic index, and a traffic of each group to call
        groups: dict[int, int] = {}
        self._group_traffic: list[Traffic] = []
        for t in self.traffic:
            if id(t.policy) not in groups:
                groups[id(t.policy)] = len(self._group_traffic)
                self._group_traffic.append(t)
        self._group = np.array([groups[id(t.policy)] for t in self.traffic], np.int64)

    @property
    def status(self) -> np.ndarray:
        """(E, A) status codes of the ego cars; background cars read as absent."""
        return np.where(self.ego, self.eng.status, K.ABSENT).astype(np.int8)

    @property
    def alpha(self) -> np.ndarray:
        return self.eng.alpha

    @property
    def obs(self) -> np.ndarray:
        return self.eng.obs

    def _start(self, envs: np.ndarray) -> None:
        eng = self.eng
        picks = self.rng.integers(len(self.logs or self.traffic), size=len(envs))
        self.kind[envs] = picks
        maps = [self.logs[k].map for k in picks] if self.mode == "replay" else None
        _restart(eng, envs, maps)
        for e, k in zip(envs.tolist(), picks.tolist(), strict=True):
            cars = np.flatnonzero(eng.present[e])
            ego = int(self.rng.choice(cars))
            self.ego[e] = False
            self.ego[e, ego] = True
            others = [int(c) for c in cars if c != ego]
            eng.alpha[e] = 1.0 if self.mode == "replay" else self.traffic[k].alpha
            eng.alpha[e, ego] = 1.0  # no personality: its own reward (and no mixing)
            if self.mode == "replay" and others:
                apply(eng, e, self.logs[k], others)
        self.episodes_started += len(envs)

    def reset(self) -> np.ndarray:
        """New episodes in every env; returns the observations (E, A, D)."""
        self._start(np.arange(self.num_envs))
        return self.eng.obs

    def background_actions(self, actions: np.ndarray) -> np.ndarray:
        """``actions`` with those of the background cars in play replaced by their
        traffic's (reactive; the engine ignores a replayed or waiting car's action)."""
        if self.mode == "replay":
            return actions
        out = np.array(actions, np.float32, copy=True)
        bg = ~self.ego & (self.eng.status == K.IN_PLAY)
        group = self._group[self.kind]  # (E,) the policy group of each env's traffic
        for g, tr in enumerate(self._group_traffic):
            m = bg & (group == g)[:, None]
            if m.any():
                out[m] = tr.actions(self.eng, m)
        return out

    def step(self, actions: np.ndarray) -> StepOutput:
        eng = self.eng
        out = eng.step(self.background_actions(actions))
        ego_live = self.ego & ((eng.status == K.IN_PLAY) | (eng.status == K.PENDING))
        ended = out.env_done | ~ego_live.any(1)
        if ended.any():
            ids = np.flatnonzero(ended)
            eng.final_obs[ids] = eng.obs[ids]
            self._start(ids)
        return dataclasses.replace(out, env_done=ended, final_obs=eng.final_obs)


class EgoCritic(Critic):
    """The ego's centralised critic: V(o_ego, o_others), one stream (its own reward).

    The MAPPO critic's layout (so :func:`~.rl.checkpoints.load_policy` reads an ego
    checkpoint as a ``mappo`` policy), but the other cars' observations are not masked by
    ``valid``, which in ego training marks the ego alone (the cars that train): they enter
    as the engine wrote them, zeros for a car not in play (pending, finished, absent), and
    the presence inputs are ones."""

    def __init__(self, obs_dim: int, n_agents: int, hidden: list[int]):
        super().__init__("mappo", obs_dim, n_agents, hidden, False)

    # inputs and heads, not forward: the PPO update calls these two directly
    def inputs(self, obs, valid, act, alpha, live) -> tuple[torch.Tensor, ...]:
        return valid_rows(obs, live), valid_rows(other_cars(obs), live)  # (K, D), (K, A-1, D)

    def heads(self, own: torch.Tensor, others: torch.Tensor) -> torch.Tensor:
        flags = own.new_ones(own.shape[0], others.shape[1])
        return self.v(torch.cat([own, others.flatten(1), flags], -1))


class EgoPolicy(Policy):
    """A plain (unconditioned) actor with the :class:`EgoCritic`; saved as a ``mappo``
    policy."""

    def __init__(self, obs_dim: int, n_agents: int, hidden: list[int], init_log_std: float):
        super().__init__("mappo", obs_dim, n_agents, hidden, False, init_log_std)
        self.critic = EgoCritic(obs_dim, n_agents, hidden)


def ego_policy(spec: Spec, level: int) -> EgoPolicy:
    """A fresh ego policy of ``level`` (torch's current seed draws its weights)."""
    es, ppo = spec.engine, spec.training.ppo
    obs_dim = K.obs_size(es.lidar_rays, es.route_points, es.nearest_cars, es.route_zones)
    n_agents = 2 * spec.level(level).spawn.agents_per_end
    return EgoPolicy(obs_dim, n_agents, ppo.hidden, ppo.init_log_std)


def warm_start_policy(root: str | os.PathLike[str], spec: Spec, level: int) -> tuple[Policy, Path]:
    """The ego's warm start by itself, untrained: the level's plain rule-driver clone of
    ``spec`` (of its ``training.seed``, cached under ``root``, fitted first if missing) in an
    ego policy; and the clone's directory."""
    from ..rl.clone import clone_dir, warm_start

    with torch.random.fork_rng(devices=[]):
        policy = ego_policy(spec, level)
    warm_start(spec, level, policy, Path(root))
    policy.eval()
    return policy, clone_dir(spec, level, policy, Path(root))


class EgoTrainer(Trainer):
    """The population's PPO for one ego car per env (see :class:`EgoEnv`): the ego's own
    reward r_d + r_p, its transitions only, a centralised critic."""

    def __init__(
        self,
        spec: Spec,
        level: int,
        mode: str,
        traffic: Sequence[Traffic] = (),
        logs: Sequence[ReplayLog] = (),
        seed: int = 0,
        num_envs: int | None = None,
    ):
        torch.manual_seed(seed)  # the ego's initial weights (the Trainer seeds again)
        super().__init__(spec, level, "mappo", None, seed, num_envs, ego_policy(spec, level))
        self.env = EgoEnv(self.eng, mode, traffic, logs, seed)
        self.eng = self.env
        self.obs = self.env.reset().copy()

    def _set_alphas(self, envs: np.ndarray) -> None:
        """Personalities are set by the :class:`EgoEnv` when an episode starts."""

    def _rewards(self, out) -> np.ndarray:
        """The ego's own reward r_d + r_p (no personality mixing), one stream."""
        return (out.reward_dense + out.reward_terminal)[..., None]


def train_episodes(root: str | os.PathLike[str], level: int):
    """The train-split rows of the dataset's ordinary episodes of ``level`` (a polars lazy
    frame; counterfactual scenes, many runs of a few maps, are left out); :class:`EgoError`
    if the level has no table."""
    import polars as pl

    from ..data.dataset import Dataset
    from ..data.manifest import DatasetError

    try:
        files = Dataset(root, schema=False).checked_files("episodes", [level])
    except DatasetError as err:
        raise EgoError(str(err)) from None
    if not files:
        folder = Layout(root).table("episodes", level)
        raise EgoError(f"{folder}: no episodes tables; run `pemn-datagen build` for this dataset")
    return pl.scan_parquet([str(f) for f in files], hive_partitioning=False).filter(
        (pl.col("split") == "train") & pl.col("scene_id").is_null()
    )


def train_logs(
    root: str | os.PathLike[str],
    spec: Spec,
    level: int,
    max_episodes: int | None = 2048,
    seed: int = 0,
    traffic: str = GRID,
) -> list[ReplayLog]:
    """The dataset's train-split episodes of ``level`` and training ``traffic`` as replay
    logs: all, or at most ``max_episodes``, an equal share from every personality pair
    (drawn with ``seed``). ``traffic`` (see ``traffic.train_traffic_names``): ``grid``
    every PeMN pair, "0.4" the PeMN pair (0.4, 0.4), ``rule`` the rule driver's episodes,
    a baseline its self-play episodes."""
    check_train_traffic(spec, traffic)
    desc = {GRID: "PeMN", RULE: RULE, **{b: b for b in BASELINES}}.get(
        traffic, f"PeMN ({traffic}, {traffic})"
    )
    eps = (
        train_episodes(root, level)
        .filter(traffic_filter(traffic))
        .select("episode_id", "alpha_left", "alpha_right")
        .sort("episode_id")
        .collect()
    )
    if eps.height == 0:
        raise EgoError(f"{Path(root)}: level {level} has no recorded train-split {desc} episodes")
    ids = eps["episode_id"].to_list()
    if max_episodes is not None and len(ids) > max_episodes:
        rng = np.random.default_rng([seed, level])
        groups = eps.partition_by("alpha_left", "alpha_right", maintain_order=True)
        share = math.ceil(max_episodes / len(groups))
        ids = []
        for g in groups:
            gid = g["episode_id"].to_list()
            ids += [gid[i] for i in sorted(rng.permutation(len(gid))[:share])]
        if len(ids) > max_episodes:
            ids = rng.choice(ids, max_episodes, replace=False).tolist()
        ids.sort()
    try:
        return load_episodes(root, ids, spec)
    except ReplayError as err:
        raise EgoError(str(err)) from err


def ego_key(
    spec: Spec,
    pop: Spec,
    level: int,
    mode: str,
    budget: int,
    seed: int,
    max_logs: int | None,
    traffic: str = GRID,
) -> str:
    """Hash of everything that produces an ego job: its spec's sections, the population's
    spec (the background traffic and logs), mode, budget, seed, the traffic it trains
    against (not in the payload for ``grid``, so that those keys stay as they were)."""
    ego = {"mode": mode, "budget": budget, "seed": seed,
           "max_logs": max_logs if mode == "replay" else None}  # fmt: skip
    if traffic != GRID:
        ego["traffic"] = traffic
    payload = {
        "engine": spec.engine.model_dump(mode="json"),
        "reward": spec.reward.model_dump(mode="json"),
        "level": spec.level(level).model_dump(mode="json"),
        "personality": spec.personality.model_dump(mode="json"),
        "training": spec.training.model_dump(mode="json"),
        "dataset": pop.spec_hash(),
        "ego": ego,
        # 2: a warm-started ego keeps its observation statistics; 3: the PPO update uses the
        # ego's own critic inputs (an earlier update fell back to MAPPO's masked ones)
        "recipe": 3,
    }  # fmt: skip
    return content_key(payload)


DEFAULT_BUDGET = 4_000_000
"""Ego agent-steps by default. Measured on specs/level1-6.yaml (replay mode, Table 1 mean
success over the personality traffic, 200 held-out episodes per cell): with a baseline's
1.5M the ego reaches L1 0.96, L3 0.93, L6 0.74 (the best baseline: 0.95, 0.88, 0.86); with
4M, 0.99, 1.00, 0.89. The baselines keep their own budget
(``training.baseline_budget_agent_steps``)."""


def default_budget(spec: Spec) -> int:
    """Ego agent-steps by default: :data:`DEFAULT_BUDGET`, or a baseline's budget if larger."""
    from ..rl.jobs import baseline_job

    return max(DEFAULT_BUDGET, baseline_job(spec, 0, "ippo").budget)


def ego_dir(
    root: str | os.PathLike[str],
    spec: Spec | None,
    level: int,
    mode: str,
    budget: int | None = None,
    seed: int = 0,
    max_logs: int | None = 2048,
    traffic: str = GRID,
) -> Path:
    """``<root>/ego/level=<L>/<name>-<key>``: where that ego job is (to be) written; the name
    is ``ours-<mode>`` for the ego of the grid's traffic, else ``ego-<traffic>-<mode>``."""
    if mode not in MODES:
        raise EgoError(f"mode: unknown mode {mode!r}; use {' or '.join(MODES)}")
    pop = population_spec(root, spec)
    spec = spec or pop
    _check_compatible(spec, pop, level)
    check_train_traffic(pop, traffic)
    budget = budget or default_budget(spec)
    key = ego_key(spec, pop, level, mode, budget, seed, max_logs, traffic)
    return Layout(root).ego(level) / f"{ego_name(traffic, mode)}-{key}"


def ego_name(traffic: str, mode: str) -> str:
    """``ours-<mode>`` (the grid's traffic) or ``ego-<traffic>-<mode>``."""
    return f"ours-{mode}" if traffic == GRID else f"ego-{traffic}-{mode}"


def train_ego(
    root: str | os.PathLike[str],
    spec: Spec | None = None,
    level: int = 1,
    mode: str = "replay",
    budget: int | None = None,
    seed: int = 0,
    out_dir: str | os.PathLike[str] | None = None,
    max_logs: int | None = 2048,
    overwrite: bool = False,
    on_iter: Callable[[IterStats], None] | None = None,
    traffic: str = GRID,
) -> Path:
    """Train the ego of ``level`` against the dataset's background ``traffic`` (see
    ``traffic.train_traffic_names``; default the whole grid) and write its job directory
    (see the module docstring); returns it. ``spec`` (default: the dataset's)
    gives the PPO settings (``training.num_envs`` envs, ``training.ppo``, the warm start);
    the background traffic and logs are always the dataset's. ``budget``: ego agent-steps
    (default :func:`default_budget`); ``max_logs``: recorded episodes replayed (replay
    mode). ``out_dir`` (default ``root``): where ``ego/`` and the warm start's cached clone
    go (:func:`~.study.ego_study` reads ``root``). A finished job is reused unless ``overwrite``."""
    from ..rl.checkpoints import write_job
    from ..rl.clone import warm_start

    root = _check_root(Path(root))
    pop = population_spec(root, spec)
    spec = spec or pop
    out = Path(out_dir) if out_dir is not None else root
    final = out / ego_dir(root, spec, level, mode, budget, seed, max_logs, traffic).relative_to(
        root
    )
    if (final / "job.json").is_file() and not overwrite:
        log.info("%s: finished, reused", final)
        return final
    budget = budget or default_budget(spec)
    t0 = time.perf_counter()
    background: list[Traffic] = []
    logs: list[ReplayLog] = []
    if mode == "reactive":
        background = reactive_traffic(root, pop, level, traffic)
    else:
        logs = train_logs(root, pop, level, max_logs, seed, traffic)
    trainer = EgoTrainer(spec, level, mode, background, logs, seed)
    bc_mse = None
    if spec.training.warm_start == "rule_bc":  # the ego's actor is plain: one clone, no choice
        bc_mse = warm_start(spec, level, trainer.policy, out)[0]
    # as in population.run_job: a warm-started actor keeps the observation statistics it was
    # fitted with (moving them wrecks the clone without a gradient step)
    trainer.update_norm = spec.training.warm_start == "none"
    rows = trainer.train(budget, on_iter)
    used = (
        {"traffic": [{"name": t.name, "alpha": t.alpha, "checkpoint": t.checkpoint}
                     for t in background]}
        if mode == "reactive"
        else {"logs": len(logs), "episode_ids": [lg.episode_id for lg in logs]}
    )  # fmt: skip
    meta = {
        "job": {"level": level, "mode": mode, "budget": budget, "seed": seed,
                "num_envs": trainer.E, "max_logs": max_logs, "traffic": traffic},
        "name": ego_name(traffic, mode),
        "key": final.name.rsplit("-", 1)[-1],
        "dataset": str(root),
        "dataset_spec_hash": pop.spec_hash(),
        "policy": trainer.policy.meta(),
        "critic": "ego: V(o_ego, o_others) on the MAPPO layout, own reward r_d + r_p",
        "background": used,
        "agent_steps": trainer.agent_steps,
        "episodes": trainer.env.episodes_started,
        "bc_mse": bc_mse,
        "seconds": time.perf_counter() - t0,
        "final": rows[-1] if rows else None,
    }  # fmt: skip
    return write_job(final, trainer.policy, rows, meta)


def load_ego(
    root: str | os.PathLike[str],
    spec: Spec | None,
    level: int,
    mode: str,
    budget: int | None = None,
    seed: int = 0,
    max_logs: int | None = 2048,
    traffic: str = GRID,
) -> tuple[Policy, Path]:
    """A finished ego job's policy and directory; :class:`EgoError` if it is not there."""
    from ..rl.checkpoints import load_policy

    d = ego_dir(root, spec, level, mode, budget, seed, max_logs, traffic)
    if not (d / "job.json").is_file():
        name = ego_name(traffic, mode)
        others = sorted(p.name for p in d.parent.glob(f"{name}-*") if not is_temp(p))
        seen = f" (other ego jobs there: {', '.join(others)})" if others else ""
        n = budget or default_budget(spec or population_spec(root))
        flags = f"--level {level} --mode {mode} --budget {n}"
        flags += f" --seed {seed}" + (f" --max-logs {max_logs}" if mode == "replay" else "")
        flags += f" --traffic {traffic}" if traffic != GRID else ""
        raise EgoError(
            f"{d}: no trained ego for level {level} ({mode}){seen}; run "
            f"`pemn-datagen ego train {root} {flags}` (with the same --set, if any)"
        )
    return load_policy(d), d
