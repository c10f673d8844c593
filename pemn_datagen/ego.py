"""An ego policy trained against background traffic of diverse personalities, and the
paper's Table 1 evaluation (section "Adaptive Cooperation with Traffic Flow Modeled with
Different Personalities").

Background traffic, per env, is everything but the ego car:

- ``reactive``: a population policy of the dataset. A personality ``alpha`` is the PeMN
  policy of the pair (alpha, alpha) (its fine-tune, else the conditioned base; the car gets
  alpha as its input); a baseline (``ippo``, ``mappo``, ``mfpo``) is that baseline's own
  checkpoint. Ego training draws alpha from the personality grid per episode.
- ``replay``: a recorded train-split PeMN episode of the dataset. The ego takes the start
  (and so the goal) of one of its recorded cars, chosen at random; the other cars follow
  their logs exactly (:mod:`.sim.replay`); the map is re-drawn from the episode's seed.

Ego training (:func:`train_ego`) is the population's PPO (:class:`~.rl.ppo.Trainer`,
unchanged: same rollout storage, GAE, clipped loss and value loss) on a view of the engine
(:class:`EgoEnv`) in which only the ego car is "in play": its transitions alone train. The
ego has no personality input (a plain actor, warm-started from the level's rule-driver
clone if the spec says ``warm_start: rule_bc``), its reward is its own r_d + r_p, and its
critic is centralised (:class:`EgoCritic`: it also sees the other cars' observations).
An episode ends for training when the ego's does.

Evaluation (:func:`ego_table`), per level on fresh held-out test-split maps: each method
(the baselines' self-play checkpoints, and ``ours``) drives the ego car against each
traffic (every personality of the grid, reactive; each baseline driving the background
car), the ego entering from the left in even episodes and from the right in odd ones; one
batched engine per cell runs all its episodes at once, on the same maps for every cell.
Metrics, of the ego car only: success (reached its goal) with a 95 % Wilson interval,
safety (1 - collision rate) and efficiency (N_success - N_failure) / T, with every
non-goal outcome a failure and T the ego's summed driving time in minutes (from its entry
to its outcome).

Outputs: ``<root>/ego/level=<L>/ours-<mode>-<key>/`` (``policy.pt``, ``curve.parquet``,
``job.json`` last, the directory renamed into place when finished), and the table rows
(:func:`write_table`: CSV, one row per cell, and Markdown).
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .data.logs import dataset_spec, load_episodes
from .io import atomic_output, atomic_write_text, content_key, is_temp
from .rl.nets import Critic, other_cars, valid_rows
from .rl.ppo import IterStats, Policy, Trainer
from .scenario import RoadMap
from .sim import kernels as K
from .sim.engine import NarrowRoadEngine, StepOutput
from .sim.replay import ReplayError, ReplayLog, apply
from .sim.rollout import held_out_maps
from .spec import Spec
from .stats import wilson

log = logging.getLogger(__name__)

MODES = ("replay", "reactive")
BASELINES = ("ippo", "mappo", "mfpo")
PAPER_LEVELS = (1, 3, 6)
CSV_COLUMNS = (
    "level", "traffic", "method", "episodes", "success", "success_lo", "success_hi", "safety",
    "efficiency", "collision", "offroad", "deadlock", "timeout", "ego_minutes", "seed",
    "method_checkpoint", "traffic_checkpoint",
)  # fmt: skip
_ENDED = (K.GOAL, K.COLLISION, K.OFFROAD, K.DEADLOCK, K.TIMEOUT)


class EgoError(Exception):
    """An ego job or table that cannot run as asked; the message names the path at fault and
    says what to run."""


# ---------------------------------------------------------------------------- the dataset
def _check_root(root: Path) -> Path:
    root = Path(root)
    if not root.is_dir():
        raise EgoError(
            f"{root}: no such dataset directory; build one with "
            f"`pemn-datagen build SPEC --out {root}`"
        )
    return root


def population_spec(root: str | os.PathLike[str], spec: Spec | None = None) -> Spec:
    """The spec the dataset's population was trained with: its manifest's, else ``spec``."""
    root = _check_root(Path(root))
    if (root / "manifest.json").is_file():
        try:
            return dataset_spec(root)
        except ReplayError as err:
            raise EgoError(str(err)) from err
    if spec is None:
        raise EgoError(
            f"{root}: not a finished dataset (no manifest.json); finish "
            f"`pemn-datagen build SPEC --out {root}` or pass the spec"
        )
    return spec


def _check_level(spec: Spec, level: int) -> None:
    try:
        spec.level(level)
    except ValueError as err:
        raise EgoError(str(err)) from err


def _check_compatible(spec: Spec, pop: Spec, level: int) -> None:
    """The ego must drive the engine and level that the population was trained on."""
    _check_level(spec, level)
    _check_level(pop, level)
    if spec.engine != pop.engine or spec.level(level) != pop.level(level):
        raise EgoError(
            f"spec: the engine or level {level} differs from the dataset's (the background "
            "policies and logs are of the dataset's); override only training or reward settings"
        )


# ---------------------------------------------------------------------------- traffic
@dataclass(frozen=True)
class Traffic:
    """One kind of background traffic: a population policy and the personality it is given."""

    name: str  # "0.2" (a personality of the grid) or "ippo", "mappo", "mfpo"
    policy: Policy
    alpha: float  # the background cars' personality input and mixing (1.0: baselines)
    checkpoint: str  # the population job directory the policy comes from


def traffic_name(kind: float | str) -> str:
    """ "0.2" for a personality, the algorithm's name for a baseline."""
    return kind if isinstance(kind, str) else f"{float(kind):.1f}"


def load_traffic(
    root: str | os.PathLike[str], spec: Spec, level: int, kinds: Sequence[float | str]
) -> list[Traffic]:
    """Background traffic of the population at ``root`` (trained with ``spec``): a float is
    a personality (the PeMN policy of the pair (alpha, alpha)), a string a baseline."""
    from .rl.evaluate import population_policy

    out = []
    for kind in kinds:
        try:
            if isinstance(kind, str):
                if kind not in BASELINES:
                    raise EgoError(f"traffic: unknown kind {kind!r}; use a personality or one "
                                   f"of {', '.join(BASELINES)}")  # fmt: skip
                pol, ckpt = population_policy(root, spec, level, kind, None)
                alpha = 1.0
            else:
                alpha = float(kind)
                pol, ckpt = population_policy(root, spec, level, "pemn", (alpha, alpha))
        except FileNotFoundError as err:
            raise EgoError(f"{err} (run `pemn-datagen build` for this dataset)") from err
        out.append(Traffic(traffic_name(kind), pol, alpha, ckpt))
    return out


class MixedDriver:
    """An actor (engine -> actions (E, A, 2)) in which car (e, a) is driven by
    ``policies[who[e, a]]`` (deterministic: the policy's mean) and cars with ``who`` -1 get
    zeros (replayed or absent cars, whose actions the engine ignores). Each policy is called
    once per step, on the cars it drives."""

    def __init__(self, policies: Sequence[Policy], who: np.ndarray):
        self.policies = list(policies)
        self.who = who

    def __call__(self, eng: NarrowRoadEngine) -> np.ndarray:
        out = np.zeros((eng.num_envs, eng.num_agents, 2), np.float32)
        for k, pol in enumerate(self.policies):
            m = self.who == k
            if m.any():
                out[m] = pol.act(eng.obs[m], eng.alpha[m])
        return out


def _first_of_end(eng: NarrowRoadEngine, env: int, left: bool) -> int:
    """The first present car of an end (of the other end if none is present there)."""
    for want in (left, not left):
        cars = np.flatnonzero(eng.present[env] & ((eng.direction[env] > 0) == want))
        if len(cars):
            return int(cars[0])
    raise EgoError(f"env {env}: no car on the map")


def _restart(eng: NarrowRoadEngine, envs: np.ndarray, maps: Sequence[RoadMap] | None) -> None:
    """Start new episodes in ``envs`` now (the engine's auto-reset, on demand): on ``maps``,
    else on the next maps of the engine's seed stream."""
    eng.replay[envs] = False
    if maps is None:
        eng._draw_maps(envs)
    else:
        for e, m in zip(envs, maps, strict=True):
            eng.load_map(int(e), m)
    mask = np.zeros(eng.num_envs, np.bool_)
    mask[envs] = True
    eng._reset_kernel(mask)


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
        for k, tr in enumerate(self.traffic):
            m = bg & (self.kind == k)[:, None]
            if m.any():
                out[m] = tr.policy.act(self.eng.obs[m], self.eng.alpha[m])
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
        es, ppo = spec.engine, spec.training.ppo
        torch.manual_seed(seed)  # the ego's initial weights (the Trainer seeds again)
        obs_dim = K.obs_size(es.lidar_rays, es.route_points, es.nearest_cars, es.route_zones)
        n_agents = 2 * spec.level(level).spawn.agents_per_end
        policy = EgoPolicy(obs_dim, n_agents, ppo.hidden, ppo.init_log_std)
        super().__init__(spec, level, "mappo", None, seed, num_envs, policy)
        self.env = EgoEnv(self.eng, mode, traffic, logs, seed)
        self.eng = self.env
        self.obs = self.env.reset().copy()

    def _set_alphas(self, envs: np.ndarray) -> None:
        """Personalities are set by the :class:`EgoEnv` when an episode starts."""

    def _rewards(self, out) -> np.ndarray:
        """The ego's own reward r_d + r_p (no personality mixing), one stream."""
        return (out.reward_dense + out.reward_terminal)[..., None]


def train_logs(
    root: str | os.PathLike[str],
    spec: Spec,
    level: int,
    max_episodes: int | None = 2048,
    seed: int = 0,
) -> list[ReplayLog]:
    """The dataset's train-split PeMN episodes of ``level`` as replay logs: all, or at most
    ``max_episodes``, an equal share from every personality pair (drawn with ``seed``)."""
    import polars as pl

    files = sorted((Path(root) / "episodes" / f"level={level}").glob("*.parquet"))
    if not files:
        raise EgoError(
            f"{Path(root) / 'episodes' / f'level={level}'}: no episodes tables; "
            "run `pemn-datagen build` for this dataset"
        )
    pemn = (pl.col("policy_left") == "pemn") | (pl.col("policy_right") == "pemn")
    eps = (
        pl.scan_parquet([str(f) for f in files], hive_partitioning=False)
        .filter((pl.col("split") == "train") & pemn)
        .select("episode_id", "alpha_left", "alpha_right")
        .sort("episode_id")
        .collect()
    )
    if eps.height == 0:
        raise EgoError(f"{Path(root)}: level {level} has no recorded train-split PeMN episodes")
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
    spec: Spec, pop: Spec, level: int, mode: str, budget: int, seed: int, max_logs: int | None
) -> str:
    """Hash of everything that produces an ego job: its spec's sections, the population's
    spec (the background traffic and logs), mode, budget, seed."""
    payload = {
        "engine": spec.engine.model_dump(mode="json"),
        "reward": spec.reward.model_dump(mode="json"),
        "level": spec.level(level).model_dump(mode="json"),
        "personality": spec.personality.model_dump(mode="json"),
        "training": spec.training.model_dump(mode="json"),
        "dataset": pop.spec_hash(),
        "ego": {"mode": mode, "budget": budget, "seed": seed,
                "max_logs": max_logs if mode == "replay" else None},
        # 2: a warm-started ego keeps its observation statistics; 3: the PPO update uses the
        # ego's own critic inputs (session 5's first update fell back to MAPPO's masked ones)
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
    from .rl.jobs import baseline_job

    return max(DEFAULT_BUDGET, baseline_job(spec, 0, "ippo").budget)


def ego_dir(
    root: str | os.PathLike[str],
    spec: Spec | None,
    level: int,
    mode: str,
    budget: int | None = None,
    seed: int = 0,
    max_logs: int | None = 2048,
) -> Path:
    """``<root>/ego/level=<L>/ours-<mode>-<key>``: where that ego job is (to be) written."""
    if mode not in MODES:
        raise EgoError(f"mode: unknown mode {mode!r}; use {' or '.join(MODES)}")
    pop = population_spec(root, spec)
    spec = spec or pop
    _check_compatible(spec, pop, level)
    budget = budget or default_budget(spec)
    key = ego_key(spec, pop, level, mode, budget, seed, max_logs)
    return Path(root) / "ego" / f"level={level}" / f"ours-{mode}-{key}"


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
) -> Path:
    """Train the ego of ``level`` against the dataset's background traffic and write its
    job directory (see the module docstring); returns it. ``spec`` (default: the dataset's)
    gives the PPO settings (``training.num_envs`` envs, ``training.ppo``, the warm start);
    the background traffic and logs are always the dataset's. ``budget``: ego agent-steps
    (default :func:`default_budget`); ``max_logs``: recorded episodes replayed (replay
    mode). ``out_dir`` (default ``root``): where ``ego/`` and the warm start's cached clone
    go (:func:`ego_table` reads ``root``). A finished job is reused unless ``overwrite``."""
    from .rl.checkpoints import write_job
    from .rl.clone import warm_start

    root = _check_root(Path(root))
    pop = population_spec(root, spec)
    spec = spec or pop
    out = Path(out_dir) if out_dir is not None else root
    final = out / ego_dir(root, spec, level, mode, budget, seed, max_logs).relative_to(root)
    if (final / "job.json").is_file() and not overwrite:
        log.info("%s: finished, reused", final)
        return final
    budget = budget or default_budget(spec)
    t0 = time.perf_counter()
    traffic: list[Traffic] = []
    logs: list[ReplayLog] = []
    if mode == "reactive":
        traffic = load_traffic(root, pop, level, list(pop.personality.alphas))
    else:
        logs = train_logs(root, pop, level, max_logs, seed)
    trainer = EgoTrainer(spec, level, mode, traffic, logs, seed)
    bc_mse = None
    if spec.training.warm_start == "rule_bc":  # the ego's actor is plain: one clone, no choice
        bc_mse = warm_start(spec, level, trainer.policy, out)[0]
    # as in population.run_job: a warm-started actor keeps the observation statistics it was
    # fitted with (moving them wrecks the clone without a gradient step)
    trainer.update_norm = spec.training.warm_start == "none"
    rows = trainer.train(budget, on_iter)
    background = (
        {"traffic": [{"name": t.name, "alpha": t.alpha, "checkpoint": t.checkpoint}
                     for t in traffic]}
        if mode == "reactive"
        else {"logs": len(logs), "episode_ids": [lg.episode_id for lg in logs]}
    )  # fmt: skip
    meta = {
        "job": {"level": level, "mode": mode, "budget": budget, "seed": seed,
                "num_envs": trainer.E, "max_logs": max_logs},
        "name": f"ours-{mode}",
        "key": final.name.rsplit("-", 1)[-1],
        "dataset": str(root),
        "dataset_spec_hash": pop.spec_hash(),
        "policy": trainer.policy.meta(),
        "critic": "ego: V(o_ego, o_others) on the MAPPO layout, own reward r_d + r_p",
        "background": background,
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
) -> tuple[Policy, Path]:
    """A finished ego job's policy and directory; :class:`EgoError` if it is not there."""
    from .rl.checkpoints import load_policy

    d = ego_dir(root, spec, level, mode, budget, seed, max_logs)
    if not (d / "job.json").is_file():
        others = sorted(p.name for p in d.parent.glob(f"ours-{mode}-*") if not is_temp(p))
        seen = f" (other ego jobs there: {', '.join(others)})" if others else ""
        n = budget or default_budget(spec or population_spec(root))
        flags = f"--level {level} --mode {mode} --budget {n}"
        flags += f" --seed {seed}" + (f" --max-logs {max_logs}" if mode == "replay" else "")
        raise EgoError(
            f"{d}: no trained ego for level {level} ({mode}){seen}; run "
            f"`pemn-datagen ego train {root} {flags}` (with the same --set, if any)"
        )
    return load_policy(d), d


# ---------------------------------------------------------------------------- evaluation
@dataclass
class CellResult:
    """Ego outcome counts of one (level, traffic, method) cell."""

    episodes: int
    counts: dict[str, int]  # goal, collision, offroad, deadlock, timeout
    ego_seconds: float  # summed time the ego was on the road (entry to outcome) [s]

    def row(self) -> dict[str, float | int]:
        n = self.episodes
        goal = self.counts["goal"]
        lo, hi = wilson(goal, n)
        minutes = self.ego_seconds / 60.0
        return {
            "episodes": n,
            "success": goal / n,
            "success_lo": lo,
            "success_hi": hi,
            "safety": 1.0 - self.counts["collision"] / n,
            "efficiency": (goal - (n - goal)) / minutes if minutes > 0 else math.nan,
            **{k: self.counts[k] / n for k in ("collision", "offroad", "deadlock", "timeout")},
            "ego_minutes": minutes,
        }


def run_cell(
    spec: Spec,
    level: int,
    maps: Sequence[RoadMap],
    ego_policy: Policy,
    traffic: Traffic,
    threads: int | None = 1,
) -> CellResult:
    """One episode per map, all in one engine: the ego car (the first car of the left end in
    even episodes, of the right end in odd ones) driven by ``ego_policy``, every other car
    by the traffic. Steps until every ego's episode has ended."""
    E = len(maps)
    eng = NarrowRoadEngine(spec, level, E, autoreset=False, threads=threads)
    eng.reset(maps=list(maps))
    envs = np.arange(E)
    ego_car = np.array([_first_of_end(eng, e, left=e % 2 == 0) for e in range(E)])
    ego = np.zeros((E, eng.num_agents), np.bool_)
    ego[envs, ego_car] = True
    eng.alpha[...] = traffic.alpha
    eng.alpha[ego] = 1.0  # unused: no method's ego takes a personality input
    who = np.where(ego, 0, 1)
    driver = MixedDriver([ego_policy, traffic.policy], who)
    while True:
        st = eng.status[envs, ego_car]
        if not ((st == K.IN_PLAY) | (st == K.PENDING)).any():
            break
        driver.who = np.where(eng.status == K.IN_PLAY, who, -1)  # only moving cars act
        eng.step(driver(eng))
    st = eng.status[envs, ego_car]
    counts = {K.OUTCOME_NAMES[c]: int((st == c).sum()) for c in _ENDED}
    on_road = eng.outcome_step[envs, ego_car] - eng.start_step[envs, ego_car]
    seconds = float(np.clip(on_road, 0, None).sum()) * spec.engine.dt_s
    return CellResult(E, counts, seconds)


def ego_table(
    root: str | os.PathLike[str],
    spec: Spec | None = None,
    levels: Sequence[int] = PAPER_LEVELS,
    episodes: int = 200,
    seed: int = 0,
    mode: str = "replay",
    budget: int | None = None,
    train_seed: int = 0,
    max_logs: int | None = 2048,
    threads: int | None = 1,
    progress: Callable[[int, int, str], None] | None = None,
) -> list[dict]:
    """The paper's Table 1 on the dataset at ``root``: one row per (level, traffic, method)
    cell with the columns of :data:`CSV_COLUMNS` (see the module docstring).

    ``episodes`` held-out maps per level (test split, drawn with ``seed``), the same for
    every cell; ``ours`` is the ego job of ``mode``, ``budget`` and ``train_seed`` (see
    :func:`train_ego`). Every checkpoint is looked up before any episode runs, so a missing
    one fails at once (:class:`EgoError`, naming its path)."""
    if episodes < 1:
        raise EgoError(f"episodes: need at least 1, got {episodes}")
    root = _check_root(Path(root))
    pop = population_spec(root, spec)
    spec = spec or pop
    for lv in levels:
        _check_compatible(spec, pop, lv)
    algos = pop.training.algorithms
    if "pemn" not in algos:
        raise EgoError(f"{root}: the dataset has no PeMN population to draw traffic from")
    baselines = [a for a in BASELINES if a in algos]
    kinds: list[float | str] = [*pop.personality.alphas, *baselines]
    plan = []
    for lv in levels:
        traffic = load_traffic(root, pop, lv, kinds)
        methods = [(t.name, t.policy, t.checkpoint) for t in load_traffic(root, pop, lv, baselines)]
        ours, d = load_ego(root, spec, lv, mode, budget, train_seed, max_logs)
        methods.append(("ours", ours, d.name))
        plan.append((lv, traffic, methods))
    total = sum(len(t) * len(m) for _, t, m in plan)
    rows: list[dict] = []
    for lv, traffic, methods in plan:
        maps = held_out_maps(spec, lv, episodes, seed=seed, split="test")
        for name, pol, ckpt in methods:
            for tr in traffic:
                res = run_cell(spec, lv, maps, pol, tr, threads)
                rows.append({"level": lv, "traffic": tr.name, "method": name, **res.row(),
                             "seed": seed, "method_checkpoint": ckpt,
                             "traffic_checkpoint": tr.checkpoint})  # fmt: skip
                if progress:
                    progress(len(rows), total, f"level {lv} {name} vs {tr.name}")
    return rows


# ---------------------------------------------------------------------------- output
METRICS = {
    "success": "success rate of the ego (reached its goal)",
    "safety": "safety of the ego (1 - collision rate)",
    "efficiency": "efficiency of the ego: (N_success - N_failure) / T, T the ego's summed "
    "driving time [min]",
}


def _is_personality(traffic: str) -> bool:
    return traffic not in BASELINES


def markdown(rows: Sequence[dict], metric: str = "success") -> str:
    """One Markdown table per level: rows the ego's method, columns the background traffic
    (the personalities, their mean, then the baselines)."""
    if metric not in METRICS:
        raise EgoError(f"metric: unknown metric {metric!r}; use one of {', '.join(METRICS)}")
    out = []
    for lv in sorted({r["level"] for r in rows}):
        sub = [r for r in rows if r["level"] == lv]
        traffic = list(dict.fromkeys(r["traffic"] for r in sub))
        pers = [t for t in traffic if _is_personality(t)]
        base = [t for t in traffic if not _is_personality(t)]
        cols = [*pers, "mean", *base]
        n = sorted({r["episodes"] for r in sub})
        per_cell = "/".join(map(str, n))
        out.append(f"Level {lv}: {METRICS[metric]}; {per_cell} held-out episodes per cell; "
                   "columns: background traffic (mean: over the personalities)\n")  # fmt: skip
        out.append("| method | " + " | ".join(cols) + " |")
        out.append("|---|" + "---:|" * len(cols))
        for m in dict.fromkeys(r["method"] for r in sub):
            cell = {r["traffic"]: r[metric] for r in sub if r["method"] == m}
            vals = [cell.get(t, math.nan) for t in pers]
            mean = float(np.mean(vals)) if vals else math.nan
            line = [*(f"{cell.get(t, math.nan):.2f}" for t in pers), f"{mean:.2f}",
                    *(f"{cell.get(t, math.nan):.2f}" for t in base)]  # fmt: skip
            out.append(f"| {m} | " + " | ".join(line) + " |")
        out.append("")
    return "\n".join(out)


def table_markdown(rows: Sequence[dict]) -> str:
    """The success, safety and efficiency tables of every level."""
    head = (
        "# Ego policy against background traffic of diverse personalities (Table 1 protocol)\n\n"
        "Rows: the policy driving the ego car (ippo / mappo / mfpo: the baseline's self-play "
        "checkpoint; ours: the ego trained against the PeMN traffic). Columns: the background "
        "car (a personality alpha: the PeMN policy of the pair (alpha, alpha); a baseline: its "
        "checkpoint). The ego enters from the left in even episodes, from the right in odd "
        "ones. Failure: any outcome but the goal (collision, off road, deadlock, timeout); T: "
        "the ego's summed time on the road, from its entry to its outcome, in minutes.\n"
    )
    parts = [head]
    for metric in METRICS:
        parts.append(f"## {metric}\n")
        parts.append(markdown(rows, metric))
    return "\n".join(parts)


def write_table(rows: Sequence[dict], path: str | os.PathLike[str]) -> tuple[Path, Path]:
    """The rows as CSV at ``path`` (columns :data:`CSV_COLUMNS`) and Markdown beside it
    (same name, ``.md``); each written to a temp name and renamed. Returns both paths."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    md = path.with_suffix(".md")
    with atomic_output(path) as tmp, tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(CSV_COLUMNS), extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    atomic_write_text(md, table_markdown(rows))
    return path, md
