"""The background traffic an ego drives against (a population policy, the rule driver, or
recorded episodes replayed), the held-out partners of its evaluation, and the checks of the
dataset it comes from.

The evaluation's partners come in groups (:data:`EVAL_GROUPS`). Two are traffic that some
row of the study trains against: ``grid`` (each personality's PeMN policy) and ``baselines``
(each baseline's checkpoint). The others are held out, never a training traffic of any row
(:func:`check_held_out` proves it partner by partner, see :func:`partner_id`):

- ``off-grid``: the conditioned PeMN base driven at the alphas halfway between the grid's
  (0.1, 0.3, ..., 0.9 on the default grid), personalities no pair was trained or recorded at;
- ``mixed``: the conditioned base with each background car's alpha drawn uniformly in
  [0, 1] per episode (off the grid almost surely; on a level with several cars per end,
  mixed pairs among the background cars);
- ``rule-perturbed``: the rule driver with parameters outside the range that the
  personality prior spans over alpha in [0, 1] (:data:`RULE_VARIANTS`);
- ``erratic``: a stress partner, the prior's rule driver (alpha 0.5) that brakes late and
  hesitates at random (:class:`ErraticDriver`);
- ``other-seed`` (asked for by name: it trains a population): the population of another
  training seed (:data:`HELD_OUT_SEED`), trained for the evaluation only with the
  dataset's spec (its PeMN base and the grid's pairs (alpha, alpha), and its baselines),
  cached by key like every population job.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import Spec
from ..data.logs import dataset_spec
from ..layout import Layout
from ..rl.ppo import Policy
from ..scenario import RoadMap
from ..sim import codes
from ..sim.engine import NarrowRoadEngine
from ..sim.replay import ReplayError
from ..sim.rule import RuleConfig, RuleDriver, prior_config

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
    if Layout(root).manifest.is_file():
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

    name: str  # "0.2" (a personality of the grid), "ippo", "mappo", "mfpo", "rule 0.2", ...
    policy: Policy | RuleDriver
    alpha: float  # the background cars' personality input and mixing (1.0: baselines)
    checkpoint: str  # the population job directory the policy comes from ("rule": none)
    alpha_range: tuple[float, float] | None = None  # if set: each background car's alpha
    # drawn uniformly in it per episode instead of ``alpha``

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


# ---------------------------------------------------------------------------- held-out partners
TRAIN_GROUPS = ("grid", "baselines")  # evaluation partners that some row trains against
DEFAULT_HELD_OUT = ("off-grid", "mixed", "rule-perturbed", "erratic")  # cheap: nothing trains
HELD_OUT = (*DEFAULT_HELD_OUT, "other-seed")  # partners no row trains against
EVAL_GROUPS = (*TRAIN_GROUPS, *HELD_OUT)
HELD_OUT_SEED = 1000
"""The training seed of the ``other-seed`` population (never a study seed)."""


def held_out_population_spec(spec: Spec) -> Spec:
    """The dataset's spec with ``training.seed`` :data:`HELD_OUT_SEED`: the ``other-seed``
    population's."""
    tr = spec.training.model_copy(update={"seed": HELD_OUT_SEED})
    return spec.model_copy(update={"training": tr})


def held_out_population_jobs(spec: Spec, level: int) -> list:
    """The jobs of the ``other-seed`` population of ``level`` (of
    :func:`held_out_population_spec`): the PeMN base, the grid's pairs (alpha, alpha), the
    baselines."""
    from ..rl.jobs import plan

    seed_pop = held_out_population_spec(spec)
    return plan(seed_pop, [level], pairs=[(a, a) for a in seed_pop.personality.alphas])


def _rule_timid(prior: RuleConfig) -> RuleConfig:
    """Enters a zone only with 5 s to spare before an oncoming car arrives (its margin; the
    prior's is at most 2 s), cruises at 5.5 m/s (the prior: 7 - 9 m/s on its 8 m/s base)
    and keeps a 14 m gap; alpha plays no part."""
    return dataclasses.replace(prior, personality=0.0, time_margin_s=5.0, cruise_mps=5.5,
                               follow_gap_m=14.0)  # fmt: skip


def _rule_pushy(prior: RuleConfig) -> RuleConfig:
    """Driven at alpha 1: enters a zone unless an oncoming car would reach it more than 7 s
    before it is out (margin 2 - 9 = -7 s; the prior: -4 s at its most selfish), holds its
    right of way until an oncoming car is 35 m in (the prior: 20 m) and cruises at 10.4 m/s
    (the prior: 9)."""
    return dataclasses.replace(prior, personality=1.0, margin_span_s=9.0, commit_span_m=35.0,
                               cruise_span=0.6)  # fmt: skip


RULE_VARIANTS = {"rule timid": (_rule_timid, 0.0), "rule pushy": (_rule_pushy, 1.0)}
"""The ``rule-perturbed`` partners: name -> (the prior's config -> the variant's, alpha)."""


def rule_behaviour(cfg: RuleConfig, alpha: float) -> dict[str, float]:
    """What a rule driver of personality ``alpha`` does (see ``RuleConfig.personality``): its
    give-way margin [s], its hold on its right of way [m] and its cruise speed [m/s]."""
    p = cfg.personality
    return {
        "margin_s": cfg.time_margin_s - p * cfg.margin_span_s * alpha,
        "commit_m": p * cfg.commit_span_m * alpha,
        "cruise_mps": cfg.cruise_mps * (1.0 + p * cfg.cruise_span * (alpha - 0.5)),
    }


def prior_range(prior: RuleConfig) -> dict[str, tuple[float, float]]:
    """The range of each of :func:`rule_behaviour`'s quantities that the personality prior
    spans over alpha in [0, 1] (each is linear in alpha: its ends)."""
    ends = [rule_behaviour(prior, a) for a in (0.0, 1.0)]
    return {k: (min(e[k] for e in ends), max(e[k] for e in ends)) for k in ends[0]}


class ErraticDriver(RuleDriver):
    """The rule driver, erratic: it brakes late (it plans its stops at ``late_brake`` times
    the config's comfortable deceleration, so it starts braking later and harder) and
    hesitates at random (a moving car in play starts, with probability ``p_hesitate`` a step,
    a hesitation of ``hesitate_steps`` steps, drawn uniformly, in which it brakes fully).
    Its draws come from ``seed``, from the start in every cell (the same stream for every
    ego it meets)."""

    def __init__(
        self,
        config: RuleConfig,
        late_brake: float = 2.0,
        p_hesitate: float = 0.02,
        hesitate_steps: tuple[int, int] = (10, 30),
        seed: int = 0,
    ):
        super().__init__(dataclasses.replace(config, decel=config.decel * late_brake))
        self.late_brake, self.p_hesitate = late_brake, p_hesitate
        self.hesitate_steps = hesitate_steps
        self.seed = seed
        self.reset()

    def reset(self) -> None:
        """Start its draws again (:func:`~.table.run_cell` does, for every cell)."""
        self._rng = np.random.default_rng([self.seed, 0xE77])
        self._left: np.ndarray | None = None  # (E, A) steps of hesitation left

    def __call__(self, eng: NarrowRoadEngine) -> np.ndarray:
        out = super().__call__(eng).copy()
        shape = (eng.num_envs, eng.num_agents)
        if self._left is None or self._left.shape != shape:
            self._left = np.zeros(shape, np.int64)
        moving = (eng.status == codes.IN_PLAY) & (np.abs(eng.kin[..., 3]) > 0.5)
        lo, hi = self.hesitate_steps
        start = (self._rng.random(shape) < self.p_hesitate) & moving & (self._left == 0)
        self._left[start] = self._rng.integers(lo, hi + 1, size=int(start.sum()))
        held = self._left > 0
        out[held, 0] = -1.0  # full brake; steering as the rule driver's
        self._left[held] -= 1
        return out

    def describe(self) -> str:
        """Its parameters, for its :func:`partner_id`."""
        lo, hi = self.hesitate_steps
        return (f"late_brake={self.late_brake:g},p_hesitate={self.p_hesitate:g},"
                f"hesitate={lo}-{hi},seed={self.seed}")  # fmt: skip


def off_grid_alphas(alphas: Sequence[float]) -> list[float]:
    """The alphas halfway between neighbours of the grid ``alphas`` (sorted)."""
    a = sorted(float(x) for x in alphas)
    return [round((x + y) / 2, 6) for x, y in zip(a, a[1:], strict=False)]


def base_policy(root: str | os.PathLike[str], spec: Spec, level: int) -> tuple[Policy, str]:
    """The level's personality-conditioned PeMN base (never a pair's fine-tune) and its job
    directory's name."""
    from ..rl.checkpoints import load_policy
    from ..rl.jobs import Job, job_dir, job_key

    base = Job(level, "pemn", None, spec.training.budget_agent_steps)
    d = job_dir(Path(root), base, job_key(spec, base, None))
    if not (d / "job.json").is_file():
        raise EgoError(f"{d}: level {level} has no trained PeMN base; run `pemn-datagen build` "
                       "for this dataset")  # fmt: skip
    return load_policy(d), d.name


def held_out_traffic(
    root: str | os.PathLike[str], spec: Spec, level: int, groups: Sequence[str] = DEFAULT_HELD_OUT
) -> list[tuple[str, Traffic]]:
    """The held-out partners of ``groups`` (see the module docstring) as (group, traffic);
    ``other-seed`` needs its population trained (``ego eval --held-out other-seed`` trains
    it)."""
    for g in groups:
        if g not in HELD_OUT:
            raise EgoError(f"held-out: unknown partner group {g!r}; use {', '.join(HELD_OUT)}")
    prior = prior_config(spec.training.bc_prior, level)
    out: list[tuple[str, Traffic]] = []
    if "off-grid" in groups or "mixed" in groups:
        base, ckpt = base_policy(root, spec, level)
        if "off-grid" in groups:
            out += [("off-grid", Traffic(f"base {a:g}", base, a, ckpt))
                    for a in off_grid_alphas(spec.personality.alphas)]  # fmt: skip
        if "mixed" in groups:
            out.append(("mixed", Traffic("base mixed", base, 0.5, ckpt, (0.0, 1.0))))
    if "rule-perturbed" in groups:
        for name, (make, alpha) in RULE_VARIANTS.items():
            out.append(("rule-perturbed", Traffic(name, RuleDriver(make(prior)), alpha, RULE)))
    if "erratic" in groups:
        out.append(("erratic", Traffic("erratic", ErraticDriver(prior), 0.5, RULE)))
    if "other-seed" in groups:
        seed_pop = held_out_population_spec(spec)
        kinds = [*seed_pop.personality.alphas,
                 *(b for b in BASELINES if b in seed_pop.training.algorithms)]  # fmt: skip
        try:
            got = load_traffic(root, seed_pop, level, kinds)
        except EgoError as err:
            how = f"`pemn-datagen ego eval {root} --held-out other-seed`"
            raise EgoError(f"{err}; the other-seed population is trained by {how}") from err
        out += [("other-seed", dataclasses.replace(t, name=f"s{HELD_OUT_SEED} {t.name}"))
                for t in got]  # fmt: skip
    return out


def partner_id(tr: Traffic) -> str:
    """What makes a partner the partner it is: a policy's checkpoint (and, if conditioned,
    the alpha it is given), a rule driver's parameters (and its alpha, if it has a
    personality). Two partners of one id drive alike; a partner whose id is not among a
    run's training partners' is one that run never met."""
    if tr.alpha_range is not None:
        at = f"@U[{tr.alpha_range[0]:g},{tr.alpha_range[1]:g}]"
    else:
        at = f"@{tr.alpha:.4f}"
    if isinstance(tr.policy, RuleDriver):
        return _rule_id(tr.policy, at)
    return tr.checkpoint + (at if tr.policy.conditioned else "")


def _rule_id(driver: RuleDriver, at: str) -> str:
    cfg = driver.config
    out = "rule[" + ",".join(f"{v:.6g}" for v in cfg.vector()) + "]"
    if isinstance(driver, ErraticDriver):
        out = f"erratic[{driver.describe()}]" + out
    return out + (at if cfg.personality > 0 else "")


def recorded_partner_ids(
    root: str | os.PathLike[str], spec: Spec, level: int, name: str
) -> set[str]:
    """The :func:`partner_id` of every car in the recorded train-split episodes of training
    traffic ``name`` (what a replay ego of that traffic may replay): the checkpoint (and
    alpha) of a policy's car, the prior's rule driver (and alpha) of a rule car."""
    import polars as pl

    from ..data.dataset import Dataset
    from ..data.manifest import DatasetError

    check_train_traffic(spec, name)
    try:
        ds = Dataset(root, schema=False)
    except DatasetError as err:
        raise EgoError(str(err)) from None
    if not ds.files("episodes", [level]) or not ds.files("agents", [level]):
        raise EgoError(f"{ds.root}: no level-{level} tables; run `pemn-datagen build` for it")
    eps = (
        pl.scan_parquet([str(p) for p in ds.files("episodes", [level])], hive_partitioning=False)
        .filter((pl.col("split") == "train") & pl.col("scene_id").is_null() & traffic_filter(name))
        .select("episode_id")
    )
    agents = pl.scan_parquet([str(p) for p in ds.files("agents", [level])],
                             hive_partitioning=False)  # fmt: skip
    cars = (agents.join(eps, on="episode_id").filter(pl.col("present"))
            .select("policy", "checkpoint", "alpha").unique().collect())  # fmt: skip
    rule = RuleDriver(prior_config(spec.training.bc_prior, level))
    out = set()
    for policy, ckpt, alpha in cars.iter_rows():
        at = f"@{float(alpha):.4f}" if alpha is not None else ""
        if policy == RULE:
            out.add(_rule_id(rule, at))
        else:
            out.add(str(ckpt) + (at if policy == "pemn" else ""))
    return out
