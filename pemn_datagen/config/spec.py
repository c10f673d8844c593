"""Typed models of ``specs/*.yaml``.

Every section has defaults in code; a spec file only states what differs. Unknown keys are
rejected. :func:`load_spec` raises :class:`SpecError` holding *every* problem at once, each
with its dotted path (``levels[2].road.width_m: ...``).
"""

from __future__ import annotations

import copy
import math
import re
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

import yaml
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from ..io import content_key

Geometry = Literal["straight", "arc", "s_bend"]
Algorithm = Literal["pemn", "ippo", "mappo", "mfpo"]
Split = Literal["train", "val", "test"]

# every length [m], speed [m/s], time [s], angle [deg] and weight of a spec is at most
# PHYSICAL_MAX in size (level1-6: under 400): the engine's float32 arithmetic and the integer
# indices it derives from them overflow far above it (a spawn speed of 1e30 m/s did)
PHYSICAL_MAX = 1e6
NonNeg = Annotated[float, Field(ge=0, le=PHYSICAL_MAX)]
Pos = Annotated[float, Field(gt=0, le=PHYSICAL_MAX)]
Real = Annotated[float, Field(ge=-PHYSICAL_MAX, le=PHYSICAL_MAX)]

# Upper bounds of every size and count. Each is far above what specs/level1-6.yaml uses (the
# number in brackets) yet far below what exhausts memory or time after hours of training; the
# sizes that multiply into one array are also checked together (MEMORY_MAX_BYTES below).
LEVEL_MAX = 1000  # a level's number: an identifier (1 ... 6), written into paths and tables
LEVELS_MAX = 100  # levels in one spec (6): each trains its own population
HORIZON_MAX = 10_000  # steps an episode lasts at most (900 = 90 s; 10_000 = 1000 s at 10 Hz)
OBSTACLES_MAX = 100  # obstacles on one map (6); the road length bounds it further
POINTS_MAX = 20_000  # centreline points of one road, length / point_spacing (161)
BUDGET_MAX = 400_000_000  # agent-steps of one base or baseline (4M; ~1-3 h at 40-100k/s)
PAIR_BUDGET_MAX = 40_000_000  # agent-steps of one pair's fine-tune (200k; a level has 36)
NUM_ENVS_MAX = 16_384  # parallel environments (512)
BC_SAMPLES_MAX = 40_000_000  # behaviour-cloning agent-steps (4M: 1.7 GB of observations)
BC_ROUNDS_MAX = 100  # DAgger rounds (5)
EPOCHS_MAX = 200  # passes over the collected samples / a rollout (12 / 2)
CANDIDATES_MAX = 16  # clones fitted per level (2), each a full behaviour-cloning run
EPISODES_MAX = 10_000  # episodes per pair and split, or per validation score (200)
ROLLOUT_STEPS_MAX = 4096  # engine steps per PPO rollout (64)
MINIBATCH_MAX = 1_048_576  # samples per gradient step (16_384)
HIDDEN_MAX = 4096  # units of one hidden layer (64)
HIDDEN_LAYERS_MAX = 8  # hidden layers (2)
ITERS_MAX = 10_000  # PPO iterations between snapshots / of critic warm-up (10 / 4)
SEED_LIMIT = 2**24  # map_seed() packs a seed into 24 bits: seeds are in [0, 2**24)
SCENE_SEEDS = 2**31  # a split's map stream gives counterfactual scenes its upper half
MEMORY_MAX_BYTES = 32 * 2**30  # the largest single array a spec may imply (level1-6: 1.7 GB)
NAME_MAX = 100  # characters of a spec's name (the directory datasets/<name>)

_EXPONENT_TEXT = re.compile(r"\s*[+-]?(\d+\.?\d*|\.\d+)[eE][+-]?\d+\s*")


def _whole_number(v: object) -> object:
    """Runs before an int field's own checks: a bool is no count; an integral float (YAML's
    ``1.0e+30``) becomes that int, so the field's bound names the limit rather than an
    overflow; text in exponent form (YAML 1.1 reads ``1e30``, without dot or sign, as a
    string) is rejected with that explanation."""
    if isinstance(v, bool):
        raise ValueError(f"expected a whole number, got {v}")
    if isinstance(v, float) and math.isfinite(v) and v.is_integer():
        return int(v)
    if isinstance(v, str) and _EXPONENT_TEXT.fullmatch(v):
        raise ValueError(
            f"expected a whole number, got the text {v!r} (YAML reads 1e9 without a dot as a "
            "string): write its digits, e.g. 1000000000"
        )
    return v


_WHOLE = BeforeValidator(_whole_number)


__all__ = [
    "BC_ROUNDS_MAX",
    "BC_SAMPLES_MAX",
    "BUDGET_MAX",
    "CANDIDATES_MAX",
    "DEFAULT_SPEC_PATH",
    "EPISODES_MAX",
    "EPOCHS_MAX",
    "EngineSpec",
    "GenerationSpec",
    "HIDDEN_LAYERS_MAX",
    "HIDDEN_MAX",
    "HORIZON_MAX",
    "ITERS_MAX",
    "LEVELS_MAX",
    "LEVEL_MAX",
    "LevelSpec",
    "MEMORY_MAX_BYTES",
    "MINIBATCH_MAX",
    "NAME_MAX",
    "NUM_ENVS_MAX",
    "OBSTACLES_MAX",
    "PHYSICAL_MAX",
    "ONCOMING_MIN_MPS",
    "OVERRIDE_HELP",
    "ObstacleSpec",
    "PAIR_BUDGET_MAX",
    "POINTS_MAX",
    "PPOSpec",
    "PersonalitySpec",
    "ROLLOUT_STEPS_MAX",
    "RewardSpec",
    "RoadSpec",
    "RulePriorSpec",
    "SEED_LIMIT",
    "SPECS_DIR",
    "SelectSpec",
    "SpawnSpec",
    "Spec",
    "SpecError",
    "TrainingSpec",
    "apply_overrides",
    "default_spec",
    "load_spec",
    "override_path",
    "parse_spec",
    "resolve_spec_path",
    "spec_dict_hash",
    "spec_names",
]


class _Strict(BaseModel):
    # allow_inf_nan=False: .inf or .nan in any float field is rejected (a length, a speed,
    # a reward: none has a meaning there, and inf overflows math.ceil in the map sampler)
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def _ordered(v: tuple[float, float]) -> tuple[float, float]:
    if v[0] > v[1]:
        raise ValueError(f"range must be [low, high] with low <= high, got [{v[0]}, {v[1]}]")
    return v


class RoadSpec(_Strict):
    """Road geometry, each number a uniform range [low, high] sampled per map."""

    geometry: list[Geometry] = ["straight"]
    """Centreline shapes to draw from (uniformly): straight, one arc, or an S-bend."""
    length_m: tuple[Pos, Pos] = (140.0, 160.0)
    """Road length along the centreline [m]."""
    width_m: tuple[Pos, Pos] = (7.0, 7.5)
    """Nominal drivable width, kerb to kerb [m]."""
    width_variation_m: tuple[NonNeg, NonNeg] = (0.0, 0.0)
    """Amplitude of a slow sinusoidal width variation [m]."""
    bottleneck_depth_m: tuple[NonNeg, NonNeg] = (0.0, 0.0)
    """How much a smooth bottleneck in the middle third narrows the road [m]."""
    turn_deg: tuple[NonNeg, NonNeg] = (0.0, 0.0)
    """Arc: total heading change; S-bend: largest heading deviation [deg]."""
    point_spacing_m: Pos = 2.0
    """Spacing of the centreline and edge polylines [m]."""

    _check = field_validator(
        "length_m", "width_m", "width_variation_m", "bottleneck_depth_m", "turn_deg"
    )(_ordered)

    @field_validator("geometry")
    @classmethod
    def _nonempty(cls, v: list[str]) -> list[str]:
        if not v:
            raise ValueError("list at least one geometry: straight, arc or s_bend")
        return v

    @model_validator(mode="after")
    def _bounded_polylines(self) -> RoadSpec:
        points = math.ceil(self.length_m[1] / self.point_spacing_m) + 1
        if points > POINTS_MAX:
            raise ValueError(
                f"@point_spacing_m: {self.point_spacing_m} m along roads of up to "
                f"{self.length_m[1]} m makes {points} centreline points, over the limit of "
                f"{POINTS_MAX} (each environment holds every point of its map)"
            )
        return self


class ObstacleSpec(_Strict):
    """Obstacles (parked cars, skips, barriers) on alternating sides, blocking the centre line."""

    count: tuple[
        Annotated[int, _WHOLE, Field(ge=0, le=OBSTACLES_MAX)],
        Annotated[int, _WHOLE, Field(ge=0, le=OBSTACLES_MAX)],
    ] = (2, 2)
    """Number of obstacles per map (inclusive range; at most OBSTACLES_MAX = 100)."""
    length_m: tuple[Pos, Pos] = (4.5, 5.5)
    """Obstacle length along the road [m]."""
    free_width_m: tuple[Pos, Pos] = (3.2, 3.4)
    """Drivable width left beside an obstacle [m]: one car fits, two never do."""
    gap_m: tuple[Pos, Pos] = (44.0, 52.0)
    """Clear road between consecutive obstacles (the avoidance areas) [m]."""
    first_side: Literal["random", "left", "right"] = "random"
    """Side of the first obstacle, seen from the left car (then alternating)."""
    end_margin_m: Pos = 30.0
    """Obstacle-free road at each end, where cars spawn [m]."""

    _check = field_validator("count", "length_m", "free_width_m", "gap_m")(_ordered)


class SpawnSpec(_Strict):
    """Where, when and how fast cars enter, from each end."""

    agents_per_end: Annotated[int, _WHOLE, Field(ge=1, le=4)] = 1
    """Cars entering from each end (they queue behind one another; at most 4)."""
    offset_m: tuple[NonNeg, NonNeg] = (4.0, 12.0)
    """Distance of the first car's centre from its road end [m]."""
    spacing_m: Pos = 12.0
    """Gap between queued cars from the same end [m]."""
    speed_mps: tuple[NonNeg, NonNeg] = (3.0, 8.0)
    """Initial speed [m/s]."""
    delay_s: tuple[NonNeg, NonNeg] = (0.0, 1.5)
    """Start delay: the car stands at its spawn until then [s]."""
    lateral_jitter_m: NonNeg = 0.3
    """Uniform lateral offset around the lane centre, +- this [m]."""
    solo_prob: Annotated[float, Field(ge=0, le=1)] = 0.0
    """Probability that only one car (a random end) is on the road this episode."""

    _check = field_validator("offset_m", "speed_mps", "delay_s")(_ordered)


class LevelSpec(_Strict):
    """One difficulty level: distributions that a map seed is drawn from."""

    level: Annotated[int, _WHOLE, Field(ge=1, le=LEVEL_MAX)]
    """The level's number, 1 ... LEVEL_MAX = 1000 (it names directories and table rows)."""
    road: RoadSpec = RoadSpec()
    obstacles: ObstacleSpec = ObstacleSpec()
    spawn: SpawnSpec = SpawnSpec()
    horizon_steps: Annotated[int, _WHOLE, Field(ge=10, le=HORIZON_MAX)] = 400
    """Episode length limit (timeout) [steps of engine.dt_s], at most HORIZON_MAX = 10000: a
    recorded shard holds 256 episodes x (horizon + 1) steps x cars (~51 bytes each, with
    generation.lidar 4 per ray more)."""

    @model_validator(mode="after")
    def _solvable_layout(self) -> LevelSpec:
        problems = []
        r, o = self.road, self.obstacles
        if o.count[1] > 0:
            room = r.length_m[0] - 2 * o.end_margin_m
            need = o.count[1] * o.length_m[1] + (o.count[1] - 1) * o.gap_m[0]
            if need > room:
                problems.append(
                    f"@obstacles.count: {o.count[1]} obstacles of up to {o.length_m[1]} m with "
                    f"gaps of at least {o.gap_m[0]} m need {need:.1f} m, but the shortest road "
                    f"leaves {room:.1f} m between the end margins"
                )
            narrowest = r.width_m[0] - r.width_variation_m[1] - r.bottleneck_depth_m[1]
            if o.free_width_m[1] >= narrowest / 2:
                problems.append(
                    f"@obstacles.free_width_m: up to {o.free_width_m[1]} m free leaves the centre "
                    f"line open on the narrowest road ({narrowest:.2f} m): obstacles must block it"
                )
        if r.turn_deg[1] > 0:
            # sharpest bend: the inner edge must not fold over (edge segments stay < 1.5 x)
            rate = 2 * math.pi if "s_bend" in r.geometry else 1.0
            kappa = math.radians(r.turn_deg[1]) * rate / r.length_m[0]
            half = (r.width_m[1] + r.width_variation_m[1]) / 2
            if kappa * half > 0.4:
                problems.append(
                    f"@road.turn_deg: a {r.turn_deg[1]} deg turn over {r.length_m[0]} m bends "
                    f"to a radius of {1 / kappa:.1f} m, too sharp for a {2 * half:.1f} m road"
                )
        curved = any(g != "straight" for g in r.geometry)
        if not curved and r.turn_deg[1] > 0:
            problems.append("@road.turn_deg: only arc and s_bend geometries turn; set it to [0, 0]")
        if problems:
            raise ValueError("\n".join(problems))
        return self


class EngineSpec(_Strict):
    """The batched engine: vehicle model, sensors and episode rules."""

    dt_s: Pos = 0.1
    """Policy and integration step [s] (10 Hz, as recorded datasets use)."""
    v_max_mps: Pos = 12.0
    """Speed limit [m/s]."""
    v_min_mps: Annotated[float, Field(ge=-PHYSICAL_MAX, le=0)] = 0.0
    """Lowest speed [m/s]; negative allows reversing down to it."""
    accel_max: Pos = 5.0
    """Action 1.0 maps to this acceleration; -1.0 to its negative [m/s^2]."""
    steer_max_rad: Annotated[float, Field(gt=0, lt=1.5)] = 0.7853981633974483
    """Action 1.0 maps to this front-wheel angle [rad] (pi/4, as highway-env)."""
    car_length_m: Pos = 5.0
    """Car length; half of it is the bicycle model's wheelbase, as in highway-env [m]."""
    car_width_m: Pos = 2.0
    """Car width [m]."""
    lidar_rays: Annotated[int, _WHOLE, Field(ge=4, le=720)] = 72
    """Lidar rays in the observation (at most 720: 0.5 deg apart)."""
    lidar_range_m: Pos = 50.0
    route_points: Annotated[int, _WHOLE, Field(ge=1, le=32)] = 5
    """Centreline points ahead in the observation (at most 32)."""
    route_spacing_m: Pos = 5.0
    nearest_cars: Annotated[int, _WHOLE, Field(ge=1, le=8)] = 1
    """Other cars whose relative pose and velocity are in the observation (at most 8)."""
    car_sensing_range_m: Pos = 120.0
    """Other cars within this distance are in the observation (lidar or not: a car must see
    an oncoming car before a blind bend to decide in time whether to wait) [m]."""
    route_zones: Annotated[int, _WHOLE, Field(ge=0, le=8)] = 2
    """The next obstacle zones along the route in the observation, from the map (where each
    starts and ends, whether it blocks the car's own lane, how far the nearest oncoming car
    is from it). The lidar alone cannot see a zone behind a bend, and the car that must
    give way decides on exactly these distances. 0: the paper's observation. At most 8."""
    goal_margin_m: NonNeg = 6.0
    """A car reaches its goal this far before the far end of the road [m]."""
    deadlock_time_s: Annotated[float | None, Field(gt=0, le=PHYSICAL_MAX)] = 4.0
    """All cars in play moved less than deadlock_distance_m for this long: deadlock. null: off."""
    deadlock_distance_m: Pos = 1.0
    threads: Annotated[int, _WHOLE, Field(ge=1, le=256)] = 2
    """numba threads for the step kernel (at most 256)."""


class RewardSpec(_Strict):
    """Paper section 3.2: r_d = k1 progress + k2 v / v_max, terminal r_p, personality mixing."""

    k1_progress: Real = 0.1
    """Reward per metre of progress along the route."""
    k2_speed: Real = 0.05
    """Reward per step at full speed."""
    goal: Real = 20.0
    collision: Real = -30.0
    offroad: Real = -30.0
    timeout: Real = 0.0
    deadlock: Real = -10.0
    """Ours, not the paper's (paper-faithful: 0, with engine.deadlock_time_s null)."""
    coop_radius_m: Pos = 40.0
    """Other agents within this distance share their dense reward."""


class PersonalitySpec(_Strict):
    alphas: list[Annotated[float, Field(ge=0, le=1)]] = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    """Grid of alpha (selfishness) for the left and the right car."""

    @field_validator("alphas")
    @classmethod
    def _nonempty(cls, v: list[float]) -> list[float]:
        if not v:
            raise ValueError("list at least one alpha in [0, 1]")
        # shard, episode and job names print alpha with one decimal (build.Shard.tag,
        # rl.jobs.Job.name): two alphas that print alike would share their files
        seen: dict[str, int] = {}
        problems = []
        for i, a in enumerate(v):
            tag = f"{a:.1f}"
            j = seen.setdefault(tag, i)
            if j == i:
                continue
            if v[j] == a:
                problems.append(f"alpha {a} is listed twice (alphas[{j}] and alphas[{i}])")
            else:
                problems.append(
                    f"alphas {v[j]} (alphas[{j}]) and {a} (alphas[{i}]) both print as {tag} in "
                    "shard and job names, which give alpha one decimal: make them differ there"
                )
        if problems:
            raise ValueError("\n".join(problems))
        return v


class PPOSpec(_Strict):
    """PPO hyperparameters (shared by PeMN and the baselines)."""

    lr: Pos = 3e-4
    """Adam learning rate (the paper: 1e-4)."""
    lr_schedule: Literal["linear", "constant"] = "linear"
    gamma: Annotated[float, Field(gt=0, le=1)] = 0.99
    """Discount; 0.99 sees ~10 s ahead, a meeting takes 10-20 s (the paper: 0.9, ~1 s)."""
    gae_lambda: Annotated[float, Field(ge=0, le=1)] = 0.95
    clip: Pos = 0.2
    epochs: Annotated[int, _WHOLE, Field(ge=1, le=EPOCHS_MAX)] = 2
    """Passes over each rollout (2: the update is compute-bound on 2 cores, see README; at
    most EPOCHS_MAX = 200)."""
    minibatch: Annotated[int, _WHOLE, Field(ge=64, le=MINIBATCH_MAX)] = 16384
    """Samples (agent-steps) per gradient step (at most MINIBATCH_MAX = 2**20)."""
    rollout_steps: Annotated[int, _WHOLE, Field(ge=4, le=ROLLOUT_STEPS_MAX)] = 64
    """Engine steps per rollout; a rollout holds rollout_steps x num_envs x cars samples (at
    most ROLLOUT_STEPS_MAX = 4096; the rollout's observations are checked against
    MEMORY_MAX_BYTES)."""
    ent_coef: NonNeg = 0.0
    vf_coef: NonNeg = 0.5
    max_grad_norm: Pos = 0.5
    hidden: Annotated[
        list[Annotated[int, _WHOLE, Field(ge=4, le=HIDDEN_MAX)]],
        Field(min_length=1, max_length=HIDDEN_LAYERS_MAX),
    ] = [64, 64]
    """Hidden layer widths: 1 ... HIDDEN_LAYERS_MAX = 8 layers (the critics read hidden[0])
    of 4 ... HIDDEN_MAX = 4096 units."""
    init_log_std: Real = -2.0
    """Initial log standard deviation of the Gaussian policy (per action)."""
    value_warmup_iters: Annotated[int, _WHOLE, Field(ge=0, le=ITERS_MAX)] = 4
    """Iterations at the start that fit the critic only (protects a warm-started actor; at
    most ITERS_MAX = 10000)."""


ONCOMING_MIN_MPS = 0.5
"""The rule driver's floor on an oncoming car's speed when it times its arrival [m/s]."""


class RulePriorSpec(_Strict):
    """How each car's alpha shapes the rule driver that the personality-conditioned clone
    imitates (ours; see ``sim.rule.RuleConfig.personality``). With the paper's reward alone,
    PPO from the personality-blind clone drives every pair alike; the prior gives selfish cars
    a shorter give-way margin, a longer hold on their right of way and a higher cruise speed,
    and PPO then fine-tunes each pair under its own reward. strength 0: no prior (the paper:
    personality comes from the reward alone)."""

    strength: Annotated[float, Field(ge=0, le=1)] = 1.0
    margin_span_s: NonNeg = 6.0
    """Give-way margin lost at alpha 1 [s] (the base margin is 2 s)."""
    commit_span_m: NonNeg = 20.0
    """How much further an oncoming car must be into a zone before a car of alpha 1 yields
    its right of way [m]."""
    cruise_span: Annotated[float, Field(ge=0, le=1)] = 0.25
    """Cruise speed x (1 + cruise_span (alpha - 0.5))."""
    oncoming_min_mps: (
        Annotated[float, Field(ge=ONCOMING_MIN_MPS, le=PHYSICAL_MAX)]
        | dict[int, Annotated[float, Field(ge=ONCOMING_MIN_MPS, le=PHYSICAL_MAX)]]
    ) = ONCOMING_MIN_MPS
    """When a car that must give way times a moving oncoming car's arrival, the slowest speed
    it assumes that car keeps, at alpha 0 [m/s]; it falls linearly to 0.5 at alpha 1 (a
    cooperative car expects the oncoming car to keep coming, a selfish one bets that it is
    slow); 0.5: the car's current speed. One value, or {level: value} (a level not listed:
    0.5). On level 1 the cooperative car otherwise timed a car just leaving an obstacle at
    its swerving speed and cut in front of it (README "The rule-based driver")."""

    def oncoming_min(self, level: int) -> float:
        v = _at_level(self.oncoming_min_mps, level)
        return ONCOMING_MIN_MPS if v is None else float(v)


PairBudget = Annotated[int, _WHOLE, Field(ge=0, le=PAIR_BUDGET_MAX)]
"""Agent-steps of a pair's fine-tune, at most PAIR_BUDGET_MAX."""


class SelectSpec(_Strict):
    """Checkpoint selection on validation maps for the PeMN population (ours). The base keeps
    the snapshot (the clone, every ``every_iters`` PPO iterations, the last) with the highest
    mean success over the personality grid; each pair keeps the best of the base and its
    fine-tune's checkpoints on the pair's validation maps (a pair that falls short of its
    rule driver there may fine-tune longer: pair_max_budget_agent_steps). Success = every
    car reaches its goal. The test maps that the grid and Table 1 report are never used."""

    every_iters: Annotated[int, _WHOLE, Field(ge=1, le=ITERS_MAX)] = 10
    """PPO iterations between the base's snapshots (at most ITERS_MAX = 10000)."""
    episodes: Annotated[int, _WHOLE, Field(ge=1, le=EPISODES_MAX)] = 50
    """Validation episodes per personality pair for each base snapshot (at most
    EPISODES_MAX = 10000)."""
    pair_episodes: Annotated[int, _WHOLE, Field(ge=1, le=EPISODES_MAX)] = 200
    """Validation episodes for each of a pair's checkpoints (the base, each fine-tune chunk;
    at most EPISODES_MAX = 10000)."""
    pair_max_budget_agent_steps: PairBudget | None = None
    """A pair whose best checkpoint so far succeeds less often than the rule driver it was
    cloned from (with the personality prior, on the same validation maps, less
    rule_tolerance) fine-tunes another pair_budget_agent_steps, up to this total (at most
    PAIR_BUDGET_MAX = 40M); None: one chunk."""
    rule_tolerance: Annotated[float, Field(ge=0, le=1)] = 0.02


class TrainingSpec(_Strict):
    """Population training."""

    algorithms: list[Algorithm] = ["pemn", "ippo", "mappo", "mfpo"]
    """The policies to train and roll out, each once; none ([]) with ``generation.rule``."""
    budget_agent_steps: Annotated[int, _WHOLE, Field(ge=1, le=BUDGET_MAX)] = 4_000_000
    """Agent-steps for each level's personality-conditioned base policy and each baseline
    (after the behaviour-cloning warm start; at most BUDGET_MAX = 400M)."""
    pair_budget_agent_steps: PairBudget = 300_000
    """Agent-steps of each personality pair's fine-tune from the base policy (at most
    PAIR_BUDGET_MAX = 40M: a level fine-tunes one per pair)."""
    baseline_budget_agent_steps: Annotated[int, _WHOLE, Field(ge=1, le=BUDGET_MAX)] | None = None
    """Agent-steps of each baseline (IPPO, MAPPO, MFPO; at most BUDGET_MAX = 400M); None:
    budget_agent_steps."""
    num_envs: Annotated[int, _WHOLE, Field(ge=1, le=NUM_ENVS_MAX)] = 512
    """Parallel environments (at most NUM_ENVS_MAX = 16384; the rollout's observations are
    checked against MEMORY_MAX_BYTES)."""
    seed: Annotated[int, _WHOLE, Field(ge=0, lt=SEED_LIMIT)] = 0
    """Training seed, in [0, 2**24): it seeds the training engines' map streams (map_seed),
    with bc_candidates k as seed x k ... seed x k + k - 1."""
    threads: Annotated[int, _WHOLE, Field(ge=1, le=64)] = 2
    """torch and numba threads for training (at most 64)."""
    warm_start: Literal["rule_bc", "none"] = "rule_bc"
    """rule_bc: behaviour-clone the rule driver before PPO (ours); none: from scratch."""
    bc_samples: Annotated[int, _WHOLE, Field(ge=0, le=BC_SAMPLES_MAX)] = 1_000_000
    """Rule-driver agent-steps to clone (at most BC_SAMPLES_MAX = 40M; they are held in
    memory, an observation each: checked against MEMORY_MAX_BYTES)."""
    bc_samples_conditioned: (
        Annotated[int, Field(ge=0, le=BC_SAMPLES_MAX)]
        | dict[int, Annotated[int, Field(ge=0, le=BC_SAMPLES_MAX)]]
        | None
    ) = None
    """Agent-steps for the personality-conditioned (PeMN) clone, which imitates a rule driver
    that changes with alpha: one count for every level, or {level: count} (a level not
    listed uses bc_samples); None: bc_samples. At most BC_SAMPLES_MAX = 40M."""
    bc_rounds: Annotated[int, _WHOLE, Field(ge=1, le=BC_ROUNDS_MAX)] = 5
    """DAgger rounds: the first records the rule driver, the rest the clone driving (at most
    BC_ROUNDS_MAX = 100)."""
    bc_epochs: Annotated[int, _WHOLE, Field(ge=1, le=EPOCHS_MAX)] = 12
    """Passes over the collected samples after each DAgger round (2 underfits the rule's
    give-way decision: a level-3 clone pair then reaches its goals in 8 % of episodes, with
    12 in 88 %; at most EPOCHS_MAX = 200)."""
    bc_lr_schedule: Literal["constant", "cosine"] = "constant"
    """The clone's step size over each DAgger round's passes: constant 1e-3, or cosine-decayed
    1e-3 -> 1e-4 (about half the level-6 clone's error at the same cost)."""
    bc_over_accel_weight: (
        Annotated[float, Field(ge=1.0, le=PHYSICAL_MAX)]
        | dict[int, Annotated[float, Field(ge=1.0, le=PHYSICAL_MAX)]]
    ) = 1.0
    """Weight of a clone's squared acceleration error where it accelerates harder than the
    rule driver (1: plain mean squared error); one weight for every level, or {level:
    weight} (a level not listed: 1). A clone cannot fit the rule's brake-or-go step exactly,
    and an error toward going is a collision where one toward braking is a delay."""
    bc_prior: RulePriorSpec = RulePriorSpec()
    """The personality prior of the conditioned clone (the baselines' clones have none)."""
    bc_candidates: (
        Annotated[int, Field(ge=1, le=CANDIDATES_MAX)]
        | dict[int, Annotated[int, Field(ge=1, le=CANDIDATES_MAX)]]
    ) = 1
    """Personality-conditioned (PeMN) clones to fit for a level's base (ours; 1: one clone,
    the paper has none): with k, the clones of training.seed x k ... x k + k - 1 are fitted
    (and cached, each as with that seed) and the one with the highest mean episode success
    over the personality grid on this seed's validation maps is kept (ties: fewer
    collisions). One count for every level, or {level: count} (a level not listed: 1). The
    baselines' clones imitate one personality-blind driver and are fitted once. The
    conditioned clone's fit varies with its seed: three level-1 clones of 4M samples scored
    0.987 / 0.989 / 0.948 (README "Training"). At most CANDIDATES_MAX = 16 (each is a full
    behaviour-cloning run)."""
    bc_candidate_episodes: Annotated[int, _WHOLE, Field(ge=1, le=EPISODES_MAX)] = 100
    """Validation episodes a personality pair to score each clone candidate on (at most
    EPISODES_MAX = 10000)."""
    alpha_sampling: Literal["grid", "uniform"] = "grid"
    """Conditioned training draws each car's alpha per episode from the grid or U[0, 1]."""
    bc_anchor: NonNeg | dict[int, NonNeg] = 0.0
    """Weight of a penalty in each PPO update on the squared distance between the actor's
    mean action and its warm start's (the clone for a level's base and its baselines, the
    base for a pair's fine-tune), on the rollout's states (ours; 0: plain PPO, the paper);
    one weight for every level, or {level: weight} (a level not listed: 0)."""
    bc_anchor_target: Literal["warm_start", "rule"] = "warm_start"
    """What the anchor holds the actor's mean action near: ``warm_start`` (the actor the job
    started from) or ``rule`` (the action the rule driver the clone imitates takes in the
    rollout's own states: the conditioned prior for PeMN jobs, the personality-blind driver
    for the baselines), a teacher kept through PPO as in kickstarting (Schmitt et al., 2018)."""
    bc_anchor_decay_agent_steps: Annotated[int, _WHOLE, Field(ge=1, le=BUDGET_MAX)] | None = None
    """The anchor's weight falls linearly from ``bc_anchor`` to 0 over this many agent-steps
    of each job, then stays 0, so that PPO starts near the teacher and ends free of it
    (None: the weight stays ``bc_anchor``)."""
    reward_alpha: Annotated[float, Field(ge=0.0, le=1.0)] | None = None
    """An ablation: PPO computes every car's personality reward with this alpha instead of
    its own (the actor and the rule prior still see the car's own); None: its own (the
    paper). With 0.5, the cars' styles can come only from the prior."""
    ppo: PPOSpec = PPOSpec()
    select: SelectSpec | None = None
    """Checkpoint selection on validation maps for PeMN jobs; None: keep the last."""

    @field_validator("bc_samples_conditioned", "bc_candidates", mode="before")
    @classmethod
    def _whole_per_level(cls, v: object) -> object:
        # _whole_number on the count or each level's (here, not in the union's members: that
        # keeps the error paths' member names short, "constrained-int")
        if isinstance(v, dict):
            return {k: _whole_number(x) for k, x in v.items()}
        return None if v is None else _whole_number(v)

    @field_validator("algorithms")
    @classmethod
    def _algorithms_once(cls, v: list[str]) -> list[str]:
        twice = sorted({a for a in v if v.count(a) > 1})
        if twice:
            # a baseline's shards and jobs are named by the algorithm alone: they would collide
            raise ValueError(f"list each algorithm once; listed more than once: {twice}")
        return v

    def anchor_coef(self, level: int) -> float:
        """The PPO anchor's weight on a level (bc_anchor)."""
        w = _at_level(self.bc_anchor, level)
        return 0.0 if w is None else float(w)

    def clone_candidates(self, level: int) -> int:
        """How many clones a level's warm start chooses from (bc_candidates)."""
        k = _at_level(self.bc_candidates, level)
        return 1 if k is None else int(k)

    def over_accel_weight(self, level: int) -> float:
        """The clone's over-acceleration weight on a level (bc_over_accel_weight)."""
        w = _at_level(self.bc_over_accel_weight, level)
        return 1.0 if w is None else float(w)

    def clone_samples(self, conditioned: bool, level: int) -> int:
        """Agent-steps to clone on a level for a personality-conditioned or a plain actor."""
        n = _at_level(self.bc_samples_conditioned, level) if conditioned else None
        return self.bc_samples if n is None else n


def _observation_floats(engine: EngineSpec) -> int:
    """Floats in a car's observation: ``sim.kernels.obs_size`` of the engine's settings,
    restated here (the spec does not import the numba kernels; tests/test_spec.py checks
    that the two agree)."""
    e = engine
    return e.lidar_rays + 10 + 2 * e.route_points + 7 * e.nearest_cars + 4 * e.route_zones


_SHARD_EPISODES = 256
"""Episodes a shard records at once (``build.SHARD_EPISODES``; tests/test_spec.py checks)."""
_RECORD_BYTES = 51
"""Bytes a recorded step holds per car (``data.record``: 12 float32 and 3 bool columns)."""


def _at_level(value, level: int):
    """A per-level setting's value on a level: ``value`` itself, or from a {level: value}
    dict (None for a level it does not list)."""
    return value.get(level) if isinstance(value, dict) else value


class CounterfactualSpec(_Strict):
    """Counterfactual scenes: the same map and start state driven by every policy pair."""

    scenes: Annotated[int, _WHOLE, Field(ge=0)] = 0
    """Scenes per level (0: none). Each scene (a map with its spawn offsets, speeds, start
    delays and solo flag) is driven once by every pair the ordinary episodes have: every
    personality pair of the population and of the rule driver, and each baseline. Scene k
    draws map ``map_seed(split, generation.seed, SCENE_SEEDS + k)``, the upper half of the
    split's stream that ordinary episodes never reach (SCENE_SEEDS = 2**31 scenes at most)."""
    split: Split = "test"
    """The split whose map stream the scenes draw from and whose ``split`` value their rows
    carry; one of the splits of ``generation.episodes_per_pair``."""
    mcap: bool = True
    """Whether the scenes' shards get MCAP files when their split is one of
    ``generation.mcap``'s (false: never; ``pemn-datagen show DIR --scene`` views a scene's
    runs side by side from the tables, and ``pemn-datagen mcap`` writes one shard's file)."""

    @field_validator("scenes")
    @classmethod
    def _fits(cls, v: int) -> int:
        if v > SCENE_SEEDS:
            raise ValueError(
                f"{v:,} scenes do not fit the split's seed stream: scenes draw from its upper "
                f"half, {SCENE_SEEDS:,} map seeds"
            )
        return v


_SPLITS: tuple[Split, ...] = ("train", "val", "test")


def _mcap_choice(v: object) -> object:
    """``generation.mcap``: a split, a list of distinct splits, ``all`` or ``none``; a list
    becomes a tuple."""
    words = "a split (train, val, test), a list of splits, all or none"
    if isinstance(v, str):
        if v in (*_SPLITS, "all", "none"):
            return v
        raise ValueError(f"expected {words}; got {v!r}")
    if isinstance(v, list | tuple):
        bad = [s for s in v if s not in _SPLITS]
        if bad:
            raise ValueError(f"expected {words}; {bad[0]!r} in the list is no split")
        if len(set(v)) < len(v):
            raise ValueError(f"each split once, got {list(v)}")
        return tuple(v)
    raise ValueError(f"expected {words}; got {v!r}")


def _as_splits(v: str | tuple[Split, ...]) -> tuple[Split, ...]:
    return (v,) if isinstance(v, str) else v  # type: ignore[return-value]


McapSplits = Annotated[
    Literal["all", "none"] | Split | tuple[Split, ...], BeforeValidator(_mcap_choice)
]


class GenerationSpec(_Strict):
    """Rollouts written to the dataset."""

    episodes_per_pair: dict[Split, Annotated[int, _WHOLE, Field(ge=0, le=EPISODES_MAX)]] = {
        "train": 200,
        "val": 20,
        "test": 20,
    }
    """Episodes each policy pair writes per split (0 or a split left out: none), at most
    EPISODES_MAX = 10000; at least one split must write some."""
    seed: Annotated[int, _WHOLE, Field(ge=0, lt=SEED_LIMIT)] = 0
    """Seed of the dataset's map streams, in [0, 2**24) (map_seed packs it into 24 bits)."""
    lidar: bool = False
    """Also write each car's lidar ranges per step (the steps table's ``lidar`` column: about
    72 floats a row, several times the size of the rest)."""
    rule: bool = False
    """Also record the rule driver over the personality grid: every (alpha left, alpha right)
    pair as shards of policy ``rule``, each car's alpha shaping its driving through
    ``training.bc_prior`` (the driver the PeMN clones imitate). Needs no training: with
    ``training.algorithms: []`` a dataset of rule drivers alone builds in minutes."""
    counterfactual: CounterfactualSpec = CounterfactualSpec()
    """Counterfactual scenes (off with ``scenes: 0``): their episodes carry a ``scene_id``."""
    mcap: McapSplits = "test"
    """The splits whose shards also get an MCAP file (Foxglove): a split, a list of splits,
    ``all`` or ``none``; each one of ``episodes_per_pair``'s (left out: test, or none in a
    spec without a test split). An MCAP file takes about 3
    times the bytes of its shard's steps table, so by default only ``test`` (the split one
    views) has them; ``all`` writes one per shard. Counterfactual scenes follow their split."""

    @model_validator(mode="before")
    @classmethod
    def _default_mcap(cls, data: object) -> object:
        """``mcap`` left out: test, or none in a spec without a test split (resolved here,
        so that the dumped spec validates again as it is)."""
        if isinstance(data, dict) and "mcap" not in data:
            splits = data.get("episodes_per_pair", cls.model_fields["episodes_per_pair"].default)
            if isinstance(splits, dict) and "test" not in splits:
                return {**data, "mcap": "none"}
        return data

    def mcap_splits(self) -> tuple[Split, ...]:
        """The splits written to MCAP, in ``episodes_per_pair`` order."""
        if self.mcap == "all":
            return tuple(self.episodes_per_pair)
        chosen = () if self.mcap == "none" else _as_splits(self.mcap)
        return tuple(s for s in self.episodes_per_pair if s in chosen)

    @model_validator(mode="after")
    def _writes_something(self) -> GenerationSpec:
        if not any(self.episodes_per_pair.values()):
            raise ValueError(
                "@episodes_per_pair: no split writes an episode, the dataset would be empty: "
                "give at least one of train, val, test a positive count"
            )
        cf = self.counterfactual
        if cf.scenes and cf.split not in self.episodes_per_pair:
            have = ", ".join(self.episodes_per_pair)
            raise ValueError(
                f"@counterfactual.split: {cf.split!r} is not one of this spec's splits "
                f"(generation.episodes_per_pair has {have})"
            )
        if self.mcap not in ("all", "none"):
            have = ", ".join(self.episodes_per_pair)
            for s in _as_splits(self.mcap):
                if s not in self.episodes_per_pair:
                    raise ValueError(
                        f"@mcap: {s!r} is not one of this spec's splits "
                        f"(generation.episodes_per_pair has {have})"
                    )
        return self


_NAME = re.compile(r"[A-Za-z0-9._-]+")


class Spec(_Strict):
    name: str = "pemn"
    """The dataset's name, its directory datasets/<name>: 1 ... NAME_MAX = 100 letters,
    digits, '.', '_' or '-' (not '.' or '..')."""
    seed: int = 0
    engine: EngineSpec = EngineSpec()
    reward: RewardSpec = RewardSpec()
    levels: list[LevelSpec]
    """1 ... LEVELS_MAX = 100 levels, each number once."""
    personality: PersonalitySpec = PersonalitySpec()
    training: TrainingSpec = TrainingSpec()
    generation: GenerationSpec = GenerationSpec()

    @field_validator("name")
    @classmethod
    def _safe_name(cls, v: str) -> str:
        if not v:
            raise ValueError("give the dataset a name (it is the directory datasets/<name>)")
        if len(v) > NAME_MAX:
            raise ValueError(f"a name of at most {NAME_MAX} characters, got {len(v)}")
        if not _NAME.fullmatch(v) or v in (".", ".."):
            raise ValueError(
                f"{v!r} is not a safe directory name (datasets/<name>): use letters, digits, "
                "'.', '_' and '-' only (no '/', spaces or '..')"
            )
        return v

    @field_validator("levels")
    @classmethod
    def _some_levels(cls, v: list[LevelSpec]) -> list[LevelSpec]:
        if not v:
            raise ValueError("list at least one level: a spec without levels trains nothing")
        if len(v) > LEVELS_MAX:
            raise ValueError(f"at most {LEVELS_MAX} levels, got {len(v)}")
        return v

    @model_validator(mode="after")
    def _cross_checks(self) -> Spec:
        problems = []
        seen: dict[int, int] = {}
        car_w = self.engine.car_width_m
        for i, lv in enumerate(self.levels):
            if lv.level in seen:
                first = seen[lv.level]
                problems.append(
                    f"@levels[{i}].level: level {lv.level} is also defined at levels[{first}]"
                )
            seen.setdefault(lv.level, i)
            fw = lv.obstacles.free_width_m
            if lv.obstacles.count[1] > 0 and fw[0] < car_w + 0.6:
                problems.append(
                    f"@levels[{i}].obstacles.free_width_m: {fw[0]} m beside an obstacle is too "
                    f"narrow for a {car_w} m car (need at least {car_w + 0.6:.1f} m)"
                )
            if lv.obstacles.count[1] > 0 and fw[1] >= 2 * car_w:
                problems.append(
                    f"@levels[{i}].obstacles.free_width_m: {fw[1]} m would let two {car_w} m cars "
                    f"pass beside an obstacle (must stay under {2 * car_w} m)"
                )
            if lv.road.width_m[0] - lv.road.bottleneck_depth_m[1] - lv.road.width_variation_m[1] < (
                2 * car_w + 1.0
            ):
                problems.append(
                    f"@levels[{i}].road.width_m: the narrowest road is under {2 * car_w + 1.0} m, "
                    "too narrow for two cars to pass in the gaps"
                )
        per_level_fields = {
            "bc_samples_conditioned": self.training.bc_samples_conditioned,
            "bc_over_accel_weight": self.training.bc_over_accel_weight,
            "bc_anchor": self.training.bc_anchor,
            "bc_candidates": self.training.bc_candidates,
            "bc_prior.oncoming_min_mps": self.training.bc_prior.oncoming_min_mps,
        }
        for field, per_level in per_level_fields.items():
            for lv in per_level if isinstance(per_level, dict) else ():
                if lv not in seen:
                    problems.append(
                        f"@training.{field}: level {lv} is not one of the spec's "
                        f"levels {sorted(seen)}"
                    )
        tr = self.training
        if tr.bc_anchor_decay_agent_steps is not None and not any(
            tr.anchor_coef(lv.level) > 0 for lv in self.levels
        ):
            problems.append(
                "@training.bc_anchor_decay_agent_steps: decays an anchor that no level has "
                "(training.bc_anchor is 0 on every level): set bc_anchor, or leave this unset"
            )
        if not self.training.algorithms and not self.generation.rule:
            problems.append(
                "@training.algorithms: nothing to roll out: list at least one of pemn, ippo, "
                "mappo, mfpo, or set generation.rule: true"
            )
        problems += self._seed_problems() + self._memory_problems()
        if problems:
            raise ValueError("\n".join(problems))
        return self

    def _seed_problems(self) -> list[str]:
        tr = self.training
        if tr.warm_start != "rule_bc" or "pemn" not in tr.algorithms:
            return []
        k = max(tr.clone_candidates(lv.level) for lv in self.levels)
        last = tr.seed * k + k - 1
        if last < SEED_LIMIT:
            return []
        return [
            f"@training.seed: with bc_candidates {k} the clones' seeds run up to seed x {k} + "
            f"{k - 1} = {last}, past the largest map-stream seed {SEED_LIMIT - 1}"
        ]

    def _memory_problems(self) -> list[str]:
        """The largest arrays the spec implies, each against MEMORY_MAX_BYTES: a PPO
        rollout's observations, the behaviour-cloning samples, a recorded shard."""
        tr, e = self.training, self.engine
        obs = _observation_floats(e)
        cars = max(2 * lv.spawn.agents_per_end for lv in self.levels)
        limit = f"over the limit of {MEMORY_MAX_BYTES / 2**30:.0f} GiB"
        problems = []
        t1 = tr.ppo.rollout_steps + 1
        size = t1 * tr.num_envs * cars * obs * 4
        if size > MEMORY_MAX_BYTES:
            problems.append(
                f"@training.num_envs: a rollout of {t1} steps x {tr.num_envs} envs x {cars} cars "
                f"x {obs} observation floats takes {size / 2**30:.1f} GiB, {limit}: lower "
                "training.num_envs, training.ppo.rollout_steps or the observation's size"
            )
        if tr.warm_start == "rule_bc":
            counts = [("bc_samples", tr.bc_samples)]
            if "pemn" in tr.algorithms:
                counts += [
                    ("bc_samples_conditioned", tr.clone_samples(True, lv.level))
                    for lv in self.levels
                ]
            field, n = max(counts, key=lambda c: c[1])
            size = n * (obs + 3) * 4  # observation, label (2) and alpha of each sample
            if size > MEMORY_MAX_BYTES:
                problems.append(
                    f"@training.{field}: {n} samples of {obs} observation floats take "
                    f"{size / 2**30:.1f} GiB, {limit}: clone fewer samples or shrink the "
                    "observation"
                )
        per_step = _RECORD_BYTES + (4 * e.lidar_rays if self.generation.lidar else 0)
        gen = self.generation
        batch = min(
            _SHARD_EPISODES, max(*gen.episodes_per_pair.values(), gen.counterfactual.scenes)
        )
        for i, lv in enumerate(self.levels):
            a, t1 = 2 * lv.spawn.agents_per_end, lv.horizon_steps + 1
            size = batch * t1 * a * per_step
            if size > MEMORY_MAX_BYTES:
                problems.append(
                    f"@levels[{i}].horizon_steps: a recorded shard of {batch} episodes x {t1} "
                    f"steps x {a} cars x {per_step} bytes takes {size / 2**30:.1f} GiB, {limit}"
                )
        return problems

    def level(self, level: int) -> LevelSpec:
        for lv in self.levels:
            if lv.level == level:
                return lv
        known = ", ".join(str(lv.level) for lv in self.levels)
        raise ValueError(f"level: unknown level {level!r}; this spec defines levels {known}")

    def spec_hash(self) -> str:
        return spec_dict_hash(self.model_dump(mode="json"))


#: optional settings the hash leaves out while they are unset (None), so that a spec that
#: does not use one hashes the same whether or not its dump names it: a dataset built
#: without the setting stays the same spec's
UNSET_UNHASHED = (("training", "bc_anchor_decay_agent_steps"),)


def spec_dict_hash(spec_dict: object) -> str:
    """The spec hash of a resolved spec as plain data (``Spec.model_dump(mode="json")``):
    what ``Spec.spec_hash`` returns, and what a manifest's stored spec must hash to."""
    if isinstance(spec_dict, dict):
        spec_dict = copy.deepcopy(spec_dict)
        for section, name in UNSET_UNHASHED:
            part = spec_dict.get(section)
            if isinstance(part, dict) and name in part and part[name] is None:
                del part[name]
    return content_key(spec_dict, 16)


class SpecError(ValueError):
    """A spec that fails validation; ``problems`` lists (dotted path, message). One problem
    reads as one line (``spec.yaml: (file): not UTF-8 text ...``), several as a count and
    one indented line each."""

    def __init__(self, source: str, problems: list[tuple[str, str]]):
        self.source = source
        self.problems = problems
        if len(problems) == 1:
            lines = [f"{source}: {problems[0][0]}: {problems[0][1]}"]
        else:
            lines = [f"{source}: {len(problems)} problem(s)"]
            lines += [f"  {path}: {msg}" for path, msg in problems]
        super().__init__("\n".join(lines))


def _dotted(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def _problems(err: ValidationError) -> list[tuple[str, str]]:
    problems = []
    for e in err.errors():
        base = _dotted(e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        for line in msg.split("\n"):
            if line.startswith("@"):
                rel, _, text = line[1:].partition(": ")
                if rel.startswith("levels["):
                    path = rel
                else:
                    path = (base + "." if base != "(top level)" else "") + rel
                problems.append((path, text))
            else:
                problems.append((base, line))
    return problems


def parse_spec(data: object, source: str = "<spec>") -> Spec:
    if not isinstance(data, dict):
        got = "an empty document" if data is None else f"a {type(data).__name__}"
        raise SpecError(source, [("(top level)", f"a spec is a mapping of sections, got {got}")])
    try:
        return Spec.model_validate(data)
    except ValidationError as err:
        raise SpecError(source, _problems(err)) from None


OVERRIDE_HELP = (
    "PATH=VALUE, the value read as YAML; PATH names a field by its dotted path and a list "
    "item by its index, written either way: levels.0.horizon_steps=300 or "
    "levels[0].horizon_steps=300"
)
"""How ``--set`` overrides are written (the command line's help shows it)."""

_PATH_PART = re.compile(r"([A-Za-z_]\w*|\d+)((?:\[\d+\])*)")


def override_path(path: str) -> list[str | int] | None:
    """The keys of an override's path, a list index as an int: ``levels.0.x`` and
    ``levels[0].x`` both give ``["levels", 0, "x"]``. None when ``path`` is not such a path
    (an empty part, a stray character, or an index first)."""
    parts: list[str | int] = []
    for tok in path.split("."):
        m = _PATH_PART.fullmatch(tok)
        if not m:
            return None
        parts.append(int(m.group(1)) if m.group(1).isdigit() else m.group(1))
        parts += [int(i) for i in re.findall(r"\[(\d+)\]", m.group(2))]
    return parts if isinstance(parts[0], str) else None


def _set_at(data: dict, parts: list[str | int], value: object) -> str | None:
    """Set ``value`` at ``parts`` in ``data``, adding the mappings that the file leaves out;
    what is wrong when the spec has no such place, else None."""
    node: object = data
    for depth, key in enumerate(parts):
        where = _dotted(tuple(parts[:depth]))
        last = depth == len(parts) - 1
        if isinstance(node, list):
            if not isinstance(key, int):
                return f"{where} is a list: name an item by its index ({where}.0), not {key!r}"
            if key >= len(node):
                have = f"{len(node)} item(s) (0 to {len(node) - 1})" if node else "no items"
                return f"{where} has {have}, no item {key}"
        elif isinstance(node, dict):
            if isinstance(key, int) and key not in node and str(key) in node:
                key = str(key)
            if key not in node and not last:
                if isinstance(parts[depth + 1], int) and depth + 2 < len(parts):
                    here = _dotted(tuple(parts[: depth + 1]))
                    return (
                        f"{here} is not in the spec file, so it has no item to change; "
                        f"set the whole list ({here}=[...])"
                    )
                node[key] = {}
        else:
            return f"{where} is a value ({node!r}), not a section or a list"
        if last:
            node[key] = value  # type: ignore[index]
        else:
            node = node[key]  # type: ignore[index]
    return None


def apply_overrides(data: dict, overrides: list[str], source: str) -> dict:
    """Apply ``PATH=VALUE`` overrides (:data:`OVERRIDE_HELP`; values parsed as YAML) to a spec
    mapping, returning a new mapping. Each problem is reported under the path as written."""
    data = copy.deepcopy(data)
    problems = []
    for item in overrides:
        path, sep, raw = item.partition("=")
        path = path.strip()
        parts = override_path(path) if sep else None
        if parts is None:
            example = "levels.0.horizon_steps=300 or levels[0].horizon_steps=300"
            if sep and path:
                problems.append((path, f"not a spec path: write it like {example}"))
            else:
                problems.append(("--set", f"expected PATH=VALUE like {example}, got {item!r}"))
            continue
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as err:
            problems.append((path, f"not a valid YAML value: {getattr(err, 'problem', err)}"))
            continue
        except RecursionError:
            problems.append((path, f"not a valid YAML value: {_TOO_DEEP}"))
            continue
        wrong = _set_at(data, parts, value)
        if wrong:
            problems.append((path, wrong))
    if problems:
        raise SpecError(source, problems)
    return data


SPECS_DIR = Path(str(resources.files("pemn_datagen") / "specs"))
"""The specs shipped with the package, one ``<name>.yaml`` each (a checkout's ``specs/`` links
to this folder)."""

DEFAULT_SPEC_PATH = SPECS_DIR / "level1-6.yaml"
"""The six-level spec, ``level1-6`` by name: the default of the environments."""


def spec_names() -> list[str]:
    """The names of the packaged specs, sorted. Each one is accepted wherever a spec file is
    (``load_spec("smoke")``, ``pemn-datagen build level1-6``)."""
    return sorted(p.stem for p in SPECS_DIR.glob("*.yaml"))


def resolve_spec_path(path: str | Path) -> Path:
    """The spec file that ``path`` names: ``path`` itself when it is a file or written as a
    path (with a folder, ``./`` or a ``.yaml``/``.yml`` suffix); otherwise, a bare name, the
    packaged spec of that name (``level1-6`` is ``SPECS_DIR / "level1-6.yaml"``), even where
    a directory of that name is in the way.

    Raises :class:`SpecError`, listing the packaged names, when neither is there.
    """
    p = Path(path)
    if p.is_file() or str(path) != p.name or p.suffix in (".yaml", ".yml"):
        return p
    packaged = SPECS_DIR / f"{p.name}.yaml"
    if packaged.is_file():  # also past a directory of that name (a dataset called quick)
        return packaged
    if p.exists():
        return p
    raise SpecError(
        str(p), [("(file)", f"no such spec file, nor a packaged spec of that name {_known()}")]
    )


_TOO_DEEP = "nested too deeply to read (a spec nests a few levels)"
EXTENDS_MAX = 32  # specs in one extends chain (the packaged ones: 2)


def _known() -> str:
    return f"(packaged specs, by name: {', '.join(spec_names()) or 'none'})"


def load_spec(path: str | Path, overrides: list[str] | None = None) -> Spec:
    """Load and validate a spec file, with optional ``dotted.path=value`` overrides. ``path``
    may also be the bare name of a packaged spec (:func:`spec_names`), see
    :func:`resolve_spec_path`."""
    p = resolve_spec_path(path)
    if p.is_dir():
        raise SpecError(str(p), [("(file)", "is a directory, not a spec file")])
    if not p.is_file():
        raise SpecError(str(p), [("(file)", f"no such spec file {_known()}")])
    try:
        text = p.read_bytes().decode("utf-8")
    except UnicodeDecodeError as err:
        bad = f"byte {err.object[err.start]:#04x} at offset {err.start}"
        raise SpecError(str(p), [("(file)", f"not UTF-8 text: {bad}")]) from None
    except OSError as err:
        raise SpecError(str(p), [("(file)", f"cannot read it: {err.strerror or err}")]) from None
    try:
        data = _load_yaml(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark else "(file)"
        raise SpecError(
            str(p), [(where, f"not valid YAML: {getattr(err, 'problem', err)}")]
        ) from None
    except RecursionError:  # the YAML reader recurses once per level of nesting
        raise SpecError(str(p), [("(file)", _TOO_DEEP)]) from None
    if isinstance(data, dict) and "extends" in data:
        data = _extended(data, p, [p.resolve()])
    if overrides and isinstance(data, dict):
        data = apply_overrides(data, overrides, str(p))
    return parse_spec(data, str(p))


class _UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a mapping with a key twice (YAML keeps the last one
    silently, so a spec's first value would be lost without a word)."""

    def construct_mapping(self, node, deep=False):  # noqa: ANN001 (yaml's signature)
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} given twice in one mapping", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def _load_yaml(text: str) -> object:
    """A spec document, read safely (plain data only), every key given once."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 (a SafeLoader)


def _merged(base: object, over: object) -> object:
    """``over`` on top of ``base``: mappings merge key by key, anything else replaces."""
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for k, v in over.items():
            out[k] = _merged(base[k], v) if k in base else v
        return out
    return copy.deepcopy(over)


def _extended(data: dict, path: Path, chain: list[Path]) -> dict:
    """A spec that ``extends`` another (a packaged name, or a path relative to its own file)
    is that spec with its own keys merged on top (mappings key by key; a list, such as
    ``levels``, replaced whole)."""
    parent = data["extends"]
    if not isinstance(parent, str) or not parent:
        raise SpecError(str(path), [("extends", "name a spec: a packaged name or a file path")])
    near = path.parent / parent
    try:
        base_path = near if near.is_file() else resolve_spec_path(parent)
    except SpecError:
        raise SpecError(str(path), [("extends", f"no such spec {parent!r} {_known()}")]) from None
    if base_path.resolve() in chain:
        loop = " -> ".join(str(c) for c in [*chain, base_path.resolve()])
        raise SpecError(str(path), [("extends", f"specs extend each other in a loop: {loop}")])
    if len(chain) >= EXTENDS_MAX:
        raise SpecError(
            str(path),
            [("extends", f"more than {EXTENDS_MAX} specs extend one another from {chain[0]}: "
                         "shorten the chain")],
        )  # fmt: skip
    if not base_path.is_file():
        raise SpecError(str(path), [("extends", f"no such spec {parent!r} {_known()}")])
    try:
        base = _load_yaml(base_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        raise SpecError(str(path), [("extends", f"{base_path}: unreadable ({err})")]) from None
    except RecursionError:
        raise SpecError(str(path), [("extends", f"{base_path}: {_TOO_DEEP}")]) from None
    if not isinstance(base, dict):
        raise SpecError(str(path), [("extends", f"{base_path}: not a mapping of spec fields")])
    if "extends" in base:
        base = _extended(base, base_path, [*chain, base_path.resolve()])
    own = {k: v for k, v in data.items() if k != "extends"}
    return _merged(base, own)


def default_spec() -> Spec:
    """The six-level spec ``level1-6`` (:data:`DEFAULT_SPEC_PATH`), shipped with the package."""
    return load_spec(DEFAULT_SPEC_PATH)
