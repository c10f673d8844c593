"""The population's jobs: per level, an alpha-conditioned PeMN base policy, a short
fine-tune of it for every personality pair of the grid, and the IPPO, MAPPO and MFPO
baselines; each job's key and directory.

Each job lives in ``<root>/population/level=<L>/<name>-<key>/`` (see ``rl.checkpoints``). The
key hashes everything that produced the job (spec sections, job parameters, the parent's
key), so a rerun finds a finished job and a changed recipe trains a new one.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from ..config import ONCOMING_MIN_MPS, Spec
from ..io import content_key
from ..layout import Layout


@dataclass(frozen=True)
class Job:
    level: int
    algo: str  # pemn, ippo, mappo, mfpo
    alphas: tuple[float, float] | None  # None: personality-conditioned
    budget: int
    parent: str | None = None  # name of the job it warm-starts from (pair fine-tunes)

    @property
    def name(self) -> str:
        if self.algo != "pemn":
            return self.algo
        if self.alphas is None:
            return "pemn-base"
        return f"pemn-{self.alphas[0]:.1f}-{self.alphas[1]:.1f}"


def plan(spec: Spec, levels: list[int] | None = None, pairs=None, algos=None) -> list[Job]:
    """Jobs in dependency order: each level's base first, then its pairs and baselines."""
    tr = spec.training
    algos = algos or tr.algorithms
    jobs = []
    for lv in levels or [lv.level for lv in spec.levels]:
        spec.level(lv)
        if "pemn" in algos:
            jobs.append(Job(lv, "pemn", None, tr.budget_agent_steps))
            grid = spec.personality.alphas
            for al in pairs or [(a, b) for a in grid for b in grid]:
                jobs.append(Job(lv, "pemn", tuple(al), tr.pair_budget_agent_steps, "pemn-base"))
        for algo in algos:
            if algo != "pemn":
                jobs.append(baseline_job(spec, lv, algo))
    return jobs


def baseline_job(spec: Spec, level: int, algo: str) -> Job:
    tr = spec.training
    return Job(level, algo, None, tr.baseline_budget_agent_steps or tr.budget_agent_steps)


_PER_LEVEL = "bc_samples_conditioned"
_CONDITIONED_CLONE = {"bc_prior", _PER_LEVEL}
_OVER_ACCEL = "bc_over_accel_weight"
_ONCOMING = "oncoming_min_mps"  # of bc_prior, per level
_ANCHOR = "bc_anchor"
_CANDIDATES = "bc_candidates"
# settings added later: in a PeMN job's key only when in use, so older jobs keep their keys
_SELECT = "select"
_REWARD_ALPHA = "reward_alpha"
_DECAY = "bc_anchor_decay_agent_steps"
_BASE_SELECT = ("every_iters", "episodes")  # the rest of training.select concerns pairs


def job_key(spec: Spec, job: Job, parent_key: str | None) -> str:
    payload = {
        "engine": spec.engine.model_dump(mode="json"),
        "reward": spec.reward.model_dump(mode="json"),
        "level": spec.level(job.level).model_dump(mode="json"),
        "personality": spec.personality.model_dump(mode="json"),
        # the conditioned clone's settings concern PeMN jobs only: a baseline keeps its key
        "training": spec.training.model_dump(mode="json", exclude=_key_exclude(job.algo)),
        "job": asdict(job),
        "parent": parent_key,
        "recipe": 2,  # 2: observation statistics frozen for warm-started jobs
    }
    weight = spec.training.over_accel_weight(job.level)  # every clone: this level's only
    if weight != 1.0:
        payload["training"][_OVER_ACCEL] = weight
    # every job with a warm start to hold (run_job): this level's weight only
    anchor = spec.training.anchor_coef(job.level)
    if anchor and (job.parent is not None or spec.training.warm_start == "rule_bc"):
        payload["training"][_ANCHOR] = anchor
        if spec.training.bc_anchor_decay_agent_steps is not None:
            payload["training"][_DECAY] = spec.training.bc_anchor_decay_agent_steps
    if job.algo == "pemn":
        onc = spec.training.bc_prior.oncoming_min(job.level)
        if onc != ONCOMING_MIN_MPS:  # this level's only, as the weight above
            payload["training"]["bc_prior"][_ONCOMING] = onc
        # this level's count only (another level's count does not retrain this one), and
        # none when it is bc_samples (the key of a job from before the setting existed)
        n = spec.training.clone_samples(True, job.level)
        if n != spec.training.bc_samples:
            payload["training"][_PER_LEVEL] = n
        # the base's clone (a pair inherits it through the parent key): this level's only
        k = spec.training.clone_candidates(job.level)
        if k != 1 and job.parent is None and spec.training.warm_start == "rule_bc":
            payload["training"][_CANDIDATES] = [k, spec.training.bc_candidate_episodes]
        if spec.training.reward_alpha is not None:  # an ablation
            payload["training"][_REWARD_ALPHA] = spec.training.reward_alpha
        if spec.training.select is not None:  # the base: its own settings only
            sel = spec.training.select.model_dump(mode="json")
            keep = _BASE_SELECT if job.alphas is None else sel
            payload["training"][_SELECT] = {k: sel[k] for k in keep}
    return content_key(payload)


def _key_exclude(algo: str) -> dict:
    """The training settings a job's key leaves out of the dump (and adds per level)."""
    if algo != "pemn":  # the conditioned clone's settings concern PeMN jobs only
        drop = dict.fromkeys(_CONDITIONED_CLONE, True)
    else:
        drop = {_PER_LEVEL: True, "bc_prior": {_ONCOMING}}
    later = (
        _SELECT,
        _OVER_ACCEL,
        _ANCHOR,
        _CANDIDATES,
        "bc_candidate_episodes",
        _REWARD_ALPHA,
        _DECAY,
    )
    return drop | dict.fromkeys(later, True)


def job_dir(root: Path, job: Job, key: str) -> Path:
    return Layout(root).job(job.level, f"{job.name}-{key}")
