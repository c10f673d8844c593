"""The background traffic an ego drives against (a population policy, or recorded episodes
replayed), and the checks of the dataset it comes from."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import Spec
from ..data.logs import dataset_spec
from ..rl.ppo import Policy
from ..scenario import RoadMap
from ..sim.engine import NarrowRoadEngine
from ..sim.replay import ReplayError
from ..sim.rule import RuleDriver, prior_config

MODES = ("replay", "reactive")
BASELINES = ("ippo", "mappo", "mfpo")
PAPER_LEVELS = (1, 3, 6)
GRID = "grid"  # the traffic "ours" trains against: every personality pair of the population
RULE = "rule"  # the rule driver with the personality prior, over the personality grid


class EgoError(Exception):
    """An ego job or table that cannot run as asked; the message names the path at fault and
    says what to run."""


# ---------------------------------------------------------------------------- the dataset
def _check_root(root: Path) -> Path:
    """``root`` as an absolute path (the run directories under it are), if it is a folder."""
    root = Path(root).absolute()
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
    """One kind of background traffic: a population policy (or the rule driver) and the
    personality it is given."""

    name: str  # "0.2" (a personality of the grid), "ippo", "mappo", "mfpo" or "rule 0.2"
    policy: Policy | RuleDriver
    alpha: float  # the background cars' personality input and mixing (1.0: baselines)
    checkpoint: str  # the population job directory the policy comes from ("rule": none)

    def actions(self, eng: NarrowRoadEngine, cars: np.ndarray) -> np.ndarray:
        """The actions of the (E, A) mask ``cars`` of the engine, (n, 2)."""
        if isinstance(self.policy, RuleDriver):
            return self.policy(eng)[cars]
        return self.policy.act(eng.obs[cars], eng.alpha[cars])


def traffic_name(kind: float | str) -> str:
    """ "0.2" for a personality, the algorithm's name for a baseline."""
    return kind if isinstance(kind, str) else f"{float(kind):.1f}"


def load_traffic(
    root: str | os.PathLike[str], spec: Spec, level: int, kinds: Sequence[float | str]
) -> list[Traffic]:
    """Background traffic of the population at ``root`` (trained with ``spec``): a float is
    a personality (the PeMN policy of the pair (alpha, alpha)), a string a baseline."""
    from ..rl.evaluate import population_policy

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


def train_traffic_names(spec: Spec) -> list[str]:
    """The background traffic an ego can train against: ``grid`` (ours: every personality
    pair), one personality of the grid ("0.4": the pair (0.4, 0.4)), ``rule`` (the rule
    driver over the grid) and each baseline of the population (its self-play traffic)."""
    algos = spec.training.algorithms
    return [GRID, *(traffic_name(a) for a in spec.personality.alphas), RULE,
            *(b for b in BASELINES if b in algos)]  # fmt: skip


def check_train_traffic(spec: Spec, name: str) -> str:
    """``name`` if an ego can train against it on this dataset (see train_traffic_names),
    else :class:`EgoError` naming the choices."""
    known = train_traffic_names(spec)
    if name not in known:
        raise EgoError(f"traffic: unknown training traffic {name!r}; use one of {', '.join(known)}")
    return name


def traffic_filter(name: str):
    """The polars expression that selects the recorded episodes of training traffic ``name``
    in an episodes table (alphas are float32 there: compared within 1e-6)."""
    import polars as pl

    if name == GRID:
        return (pl.col("policy_left") == "pemn") | (pl.col("policy_right") == "pemn")
    if name == RULE or name in BASELINES:
        return pl.col("policy_left") == name
    a = float(name)
    near = [(pl.col(c).cast(pl.Float64) - a).abs() < 1e-6 for c in ("alpha_left", "alpha_right")]
    return (pl.col("policy_left") == "pemn") & near[0] & near[1]


def reactive_traffic(
    root: str | os.PathLike[str], spec: Spec, level: int, name: str
) -> list[Traffic]:
    """The background policies of training traffic ``name`` (see train_traffic_names): one
    is drawn per episode."""
    check_train_traffic(spec, name)
    if name == GRID:
        return load_traffic(root, spec, level, list(spec.personality.alphas))
    if name == RULE:
        rule = RuleDriver(prior_config(spec.training.bc_prior, level))
        return [Traffic(f"rule {traffic_name(a)}", rule, float(a), RULE)
                for a in spec.personality.alphas]  # fmt: skip
    return load_traffic(root, spec, level, [name if name in BASELINES else float(name)])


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
