"""The population: per level, an alpha-conditioned PeMN base policy, a short fine-tune of it
for every personality pair of the grid, and the IPPO, MAPPO and MFPO baselines.

Each job writes ``<out>/population/level=<L>/<name>-<key>/`` with ``policy.pt`` (a state
dict, loaded with ``weights_only=True``), ``curve.parquet`` (one row per PPO iteration) and
``job.json`` (written last: a job with it is finished and is skipped on a rerun). The key
hashes everything that produced the job (spec sections, job parameters, the parent's key).
"""

from __future__ import annotations

import copy
import json
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import torch

from ..io import atomic_dir, atomic_output, atomic_write_text, content_key
from ..spec import ONCOMING_MIN_MPS, Spec
from .ppo import IterStats, Policy, Trainer, behaviour_clone

log = logging.getLogger(__name__)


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
    later = (_SELECT, _OVER_ACCEL, _ANCHOR, _CANDIDATES, "bc_candidate_episodes")
    return drop | dict.fromkeys(later, True)


def job_dir(out: Path, job: Job, key: str) -> Path:
    return out / "population" / f"level={job.level}" / f"{job.name}-{key}"


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded; the message names the file and why."""


def save_policy(policy: Policy, path: Path) -> None:
    with atomic_output(path, durable=False) as tmp:
        torch.save(policy.state_dict(), tmp)


def load_state(path: Path) -> dict:
    """A checkpoint's state dict, loaded safely (plain tensors only, ``weights_only``);
    :class:`CheckpointError` naming the file when it cannot be."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many kinds for a damaged or foreign file
        why = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"{path}: cannot load the checkpoint ({why[:300]})") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: not a state dict (a {type(state).__name__})")
    return state


def load_policy(job_path: str | Path) -> Policy:
    """A finished job's policy (safe load: plain tensors only); :class:`CheckpointError`
    naming the file when its ``job.json`` or ``policy.pt`` cannot be read."""
    d = Path(job_path)
    meta_file = d / "job.json"
    if not meta_file.is_file():
        raise FileNotFoundError(f"{d}: no job.json: not a finished population job")
    try:
        meta = json.loads(meta_file.read_text())["policy"]
        pol = Policy(meta["algo"], meta["obs_dim"], meta["n_agents"], meta["hidden"],
                     meta["conditioned"], 0.0)  # fmt: skip
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"{meta_file}: unreadable job description ({err!r})") from None
    state = load_state(d / "policy.pt")
    try:
        pol.load_state_dict(state)
    except (RuntimeError, ValueError, TypeError) as err:
        why = str(err).strip().splitlines()[0]
        raise CheckpointError(f"{d / 'policy.pt'}: does not fit the policy ({why[:300]})") from None
    pol.eval()
    return pol


def clone_dir(spec: Spec, level: int, policy: Policy, out: Path) -> Path:
    """Where the warm start of this level and actor kind is cached, keyed by what it fits."""
    tr = spec.training
    kind = "conditioned" if policy.conditioned else "plain"
    samples = tr.clone_samples(policy.conditioned, level)
    payload = {
        "engine": spec.engine.model_dump(mode="json"),
        "level": spec.level(level).model_dump(mode="json"),
        "personality": spec.personality.model_dump(mode="json"),
        "bc": [samples, tr.bc_epochs, tr.bc_rounds, tr.seed, tr.num_envs, tr.threads],
        "net": [policy.obs_dim, policy.hidden, policy.conditioned, tr.ppo.init_log_std],
    }
    if policy.conditioned:
        payload["prior"] = tr.bc_prior.model_dump(mode="json", exclude={_ONCOMING})
        onc = tr.bc_prior.oncoming_min(level)
        if onc != ONCOMING_MIN_MPS:  # in the key only when set, as the weight below
            payload["prior"][_ONCOMING] = onc
    weight = tr.over_accel_weight(level)
    if weight != 1.0:  # in the key only when set: clones from before the setting keep theirs
        payload["over_accel_weight"] = weight
    key = content_key(payload)
    return out / "population" / f"level={level}" / f"bc-{kind}-{key}"


def warm_start(
    spec: Spec, level: int, policy: Policy, out: Path
) -> tuple[list[float], dict | None]:
    """Behaviour-clone the rule driver into the policy's actor and normaliser, once per level
    and actor kind: the clone is cached (``bc-<kind>-<key>/``) and shared by every job that
    starts from it (the PeMN base and the three baselines). For the personality-conditioned
    clone with ``training.bc_candidates`` k > 1 on this level, k clones are fitted (seeds
    training.seed x k + i, each cached as with that seed) and the best on validation maps is
    kept. Returns the kept clone's mean squared error by DAgger round and, with candidates,
    the record of their scores and the choice."""
    tr = spec.training
    k = tr.clone_candidates(level) if policy.conditioned else 1
    if k == 1:
        return _fit_clone(spec, level, policy, out), None
    from .evaluate import clone_score

    episodes = tr.bc_candidate_episodes
    cands, best = [], None
    for i in range(k):
        seed = tr.seed * k + i
        cspec = spec.model_copy(update={"training": tr.model_copy(update={"seed": seed})})
        cand = copy.deepcopy(policy)
        mse = _fit_clone(cspec, level, cand, out)
        d = clone_dir(cspec, level, cand, out)
        # on this seed's validation maps, the same for every candidate
        score_file = d / f"val-seed{tr.seed}-episodes{episodes}.json"
        if score_file.is_file():
            score = json.loads(score_file.read_text())
        else:
            score = clone_score(spec, level, cand, episodes, tr.seed)
            atomic_write_text(score_file, json.dumps(score))
        cands.append({"clone": d.name, "seed": seed, **score})
        log.info("clone candidate %s (seed %d): success %.3f, collision %.3f", d.name, seed,
                 score["success"], score["collision"])  # fmt: skip
        rank = (score["success"], -score["collision"])
        if best is None or rank > best[0]:
            best = (rank, cand, mse, d.name)
    policy.load_state_dict(best[1].state_dict())
    record = {"split": "val", "seed": tr.seed, "episodes_per_pair": episodes,
              "score": "mean success (ties: collision)", "candidates": cands,
              "chosen": best[3]}  # fmt: skip
    return best[2], record


def _fit_clone(spec: Spec, level: int, policy: Policy, out: Path) -> list[float]:
    """Load the level's cached clone of ``spec`` into the policy, fitting and caching it
    first if there is none; returns its mean squared error by DAgger round."""
    tr = spec.training
    d = clone_dir(spec, level, policy, out)
    # what cloning fits: the normaliser and the actor's mean; the policy keeps its own log_std
    keep = ("norm.", "actor.mean.")
    if not (d / "bc.json").is_file():
        # the fit starts from the actor a Trainer of the clone's seed starts with, whatever
        # policy it is loaded into: a candidate of another seed's base is that seed's clone
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(tr.seed)
            start = Policy(policy.algo, policy.obs_dim, policy.n_agents, policy.hidden,
                           policy.conditioned, tr.ppo.init_log_std)  # fmt: skip
        samples = tr.clone_samples(policy.conditioned, level)
        mse = behaviour_clone(
            spec, level, start, samples, tr.bc_epochs, seed=tr.seed,
            num_envs=min(tr.num_envs, 256), rounds=tr.bc_rounds,
            over_accel_weight=tr.over_accel_weight(level),
        )  # fmt: skip
        state = {k: v for k, v in start.state_dict().items() if k.startswith(keep)}
        with atomic_dir(d) as tmp:
            torch.save(state, tmp / "actor.pt")
            (tmp / "bc.json").write_text(json.dumps({"mse": mse, "samples": samples}))
    state = load_state(d / "actor.pt")
    policy.load_state_dict({k: v for k, v in state.items() if k.startswith(keep)}, strict=False)
    return json.loads((d / "bc.json").read_text())["mse"]


def run_job(
    spec: Spec, job: Job, out: Path, parent_dir: Path | None, key: str,
    on_iter: Callable[[IterStats], None] | None = None,
) -> Path:  # fmt: skip
    """Train one job and write its directory atomically (a temp dir, renamed when done)."""
    final = job_dir(out, job, key)
    t0 = time.perf_counter()
    tr = spec.training
    trainer = Trainer(spec, job.level, job.algo, alphas=job.alphas, seed=tr.seed)
    bc_mse = clones = None
    if parent_dir is not None:
        trainer.policy.load_state_dict(load_policy(parent_dir).state_dict())
    elif tr.warm_start == "rule_bc":
        bc_mse, clones = warm_start(spec, job.level, trainer.policy, out)
    # A warm-started actor keeps the observation statistics it was fitted with: letting PPO's
    # rollouts move them changes the actor's function without a gradient step. Level 2's
    # clone pair reached both goals in 97 % of held-out episodes; after 4M steps of PPO with
    # the statistics updating, 12 %; with them frozen, 99.5 % after 1.2M steps.
    warm = parent_dir is not None or tr.warm_start == "rule_bc"
    trainer.update_norm = not warm
    if warm:
        trainer.set_anchor()  # training.bc_anchor: held near its warm start
    selection = None
    if tr.select is not None and job.algo == "pemn":
        rows, selection = _train_selected(spec, job, trainer, parent_dir, on_iter)
    else:
        rows = trainer.train(job.budget, on_iter)
    meta = {
        "job": asdict(job),
        "name": job.name,
        "key": key,
        "parent": parent_dir.name if parent_dir else None,
        "policy": trainer.policy.meta(),
        "agent_steps": trainer.agent_steps,
        "bc_mse": bc_mse,
        "clone_selection": clones,
        "seconds": time.perf_counter() - t0,
        "final": rows[-1] if rows else None,
        "selection": selection,
    }
    return write_job(final, trainer.policy, rows, meta)


def _train_selected(
    spec: Spec, job: Job, trainer: Trainer, parent_dir: Path | None,
    on_iter: Callable[[IterStats], None] | None,
) -> tuple[list[dict], dict]:  # fmt: skip
    """Train a PeMN job and leave the trainer's policy at the checkpoint that
    ``training.select`` keeps, judged on validation maps (see ``SelectSpec``); returns the
    curve and a record of the candidates' scores and the choice."""
    from .evaluate import pair_success

    sel = spec.training.select
    seed = spec.training.seed
    if job.alphas is None:  # the base: snapshots over the whole grid
        grid = spec.personality.alphas
        pairs = [(a, b) for a in grid for b in grid]
        rows, cands, chosen = _keep_best(
            trainer, job.budget, on_iter,
            score=lambda: float(pair_success(spec, job.level, trainer.policy, pairs,
                                             sel.episodes, seed).mean()),
            due=lambda: trainer.iteration % sel.every_iters == 0,
        )  # fmt: skip
        return rows, {
            "split": "val", "episodes_per_pair": sel.episodes, "score": "mean success",
            "candidates": cands, "chosen_agent_steps": chosen,
        }  # fmt: skip
    # a pair: the best of the base it starts from and a checkpoint every job.budget steps of
    # one fine-tune (one learning-rate schedule over the longest), which stops early once
    # its best matches the rule driver

    def pair_score(driver) -> float:
        return float(pair_success(spec, job.level, driver, [job.alphas], sel.pair_episodes,
                                  seed)[0])  # fmt: skip

    rule = pair_score("rule")
    start = trainer.agent_steps
    next_check = start + job.budget

    def due() -> bool:
        nonlocal next_check
        if trainer.agent_steps < next_check:
            return False
        next_check += job.budget
        return True

    budget = max(sel.pair_max_budget_agent_steps or 0, job.budget) if job.budget else 0
    rows, cands, chosen = _keep_best(
        trainer, budget, on_iter, score=lambda: pair_score(trainer.policy), due=due,
        target=rule - sel.rule_tolerance,
    )  # fmt: skip
    return rows, {
        "split": "val", "episodes": sel.pair_episodes, "score": "success", "rule_score": rule,
        "candidates": cands, "chosen_agent_steps": chosen,
        "chosen": "base" if chosen == start else "fine-tune",
    }  # fmt: skip


def _keep_best(
    trainer: Trainer,
    budget: int,
    on_iter: Callable[[IterStats], None] | None,
    score: Callable[[], float],
    due: Callable[[], bool],
    target: float | None = None,
) -> tuple[list[dict], list[dict], int]:
    """Train ``budget`` agent-steps, scoring the policy before, whenever ``due()`` after an
    iteration, and at the end; stop early once the best score reaches ``target``. Leaves
    the trainer's policy at the best-scoring checkpoint (ties: the later one). Returns the
    curve, the candidates ({agent_steps, score}) and the chosen one's agent_steps."""
    cands: list[dict] = []
    best: tuple[float, dict, int] | None = None
    start = trainer.agent_steps

    def consider() -> None:
        nonlocal best
        cands.append({"agent_steps": trainer.agent_steps, "score": score()})
        if best is None or cands[-1]["score"] >= best[0]:
            state = {k: v.detach().clone() for k, v in trainer.policy.state_dict().items()}
            best = (cands[-1]["score"], state, trainer.agent_steps)

    def hook(st: IterStats) -> None:
        if on_iter:
            on_iter(st)
        if due() or trainer.agent_steps - start >= budget:
            consider()
            trainer.stop = target is not None and best[0] >= target

    consider()  # the starting point: the warm start, or a pair's base
    rows = trainer.train(budget, hook) if budget else []
    trainer.policy.load_state_dict(best[1])
    return rows, cands, best[2]


def write_job(final: Path, policy: Policy, rows: list[dict], meta: dict) -> Path:
    """A finished job's directory, written atomically: ``policy.pt``, ``curve.parquet`` and
    ``job.json`` (last) in a temp directory, then renamed to ``final``."""
    with atomic_dir(final) as tmp:
        save_policy(policy, tmp / "policy.pt")
        if rows:
            pq.write_table(pa.Table.from_pylist(rows), tmp / "curve.parquet", compression="zstd")
        (tmp / "job.json").write_text(json.dumps(meta, indent=2))
    return final


def train_population(
    spec: Spec, out: Path, jobs: list[Job],
    on_job: Callable[[Job, str], None] | None = None,
    on_iter: Callable[[IterStats], None] | None = None,
) -> dict[str, Path]:  # fmt: skip
    """Run the jobs in order, skipping finished ones; returns name -> directory."""
    done: dict[tuple[int, str], str] = {}
    dirs: dict[str, Path] = {}
    for job in jobs:
        parent_key = parent_dir = None
        if job.parent:
            if (job.level, job.parent) not in done:
                raise RuntimeError(f"{job.name}: plan its base {job.parent} before it")
            parent_key = done[(job.level, job.parent)]
            parent_dir = dirs[f"level{job.level}/{job.parent}"]
        key = job_key(spec, job, parent_key)
        d = job_dir(out, job, key)
        if (d / "job.json").is_file():
            status = "skipped (done)"
        else:
            if on_job:
                on_job(job, "training")
            d = run_job(spec, job, out, parent_dir, key, on_iter)
            status = "trained"
        if on_job:
            on_job(job, status)
        done[(job.level, job.name)] = key
        dirs[f"level{job.level}/{job.name}"] = d
    return dirs
