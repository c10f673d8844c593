"""Training the population: one job (``run_job``), warm-started from the rule driver's clone or
from its parent and written atomically to its job directory; one node of the population
graph (``run_node``: a job or a clone fit); and the whole graph (``train_population``) on
an executor of ``rl.schedule``, finished jobs skipped."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

from ..config import Spec
from .checkpoints import load_policy, write_job
from .clone import fit_candidate, fit_clone, warm_start
from .graph import Node, population_graph
from .jobs import Job, job_dir
from .ppo import IterStats, Trainer
from .schedule import InProcess, LocalPool, Progress, RayTasks, run_graph
from .workers import ray_session

log = logging.getLogger(__name__)


def run_job(
    spec: Spec, job: Job, root: Path, parent_dir: Path | None, key: str,
    on_iter: Callable[[IterStats], None] | None = None,
) -> Path:  # fmt: skip
    """Train one job and write its directory atomically (a temp dir, renamed when done)."""
    final = job_dir(root, job, key)
    t0 = time.perf_counter()
    tr = spec.training
    trainer = Trainer(spec, job.level, job.algo, alphas=job.alphas, seed=tr.seed)
    bc_mse = clones = None
    if parent_dir is not None:
        trainer.policy.load_state_dict(load_policy(parent_dir).state_dict())
    elif tr.warm_start == "rule_bc":
        bc_mse, clones = warm_start(spec, job.level, trainer.policy, root)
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


def run_node(spec: Spec | dict, root: str | Path, node: Node, on_iter=None) -> dict:
    """Run one node (a job already finished is skipped) and return what the scheduler
    needs: ``{"name", "status", "dir", "seconds"}``. Pure in (spec, node): where it runs
    changes no byte of what it writes."""
    if isinstance(spec, dict):
        spec = Spec.model_validate(spec)
    root = Path(root)
    t0 = time.perf_counter()
    tr = spec.training
    if node.is_clone:
        # the policy the first job starting from this clone is built with (the clone itself
        # starts from a fresh actor of the clone's seed: see rl.clone.fit_clone)
        policy = Trainer(spec, node.level, node.algo, seed=tr.seed).policy
        if node.candidate is None:
            fit_clone(spec, node.level, policy, root)
        else:
            fit_candidate(spec, node.level, policy, root, node.candidate)
        return {"name": node.name, "status": "fitted", "dir": None,
                "seconds": time.perf_counter() - t0}  # fmt: skip
    d = node.dir(root)
    if (d / "job.json").is_file():
        return {"name": node.name, "status": "skipped (done)", "dir": str(d), "seconds": 0.0}
    parent_dir = root / node.parent if node.parent else None
    d = run_job(spec, node.job, root, parent_dir, node.key, on_iter)
    return {"name": node.name, "status": "trained", "dir": str(d),
            "seconds": time.perf_counter() - t0}  # fmt: skip


def train_population(
    spec: Spec, root: Path, jobs: list[Job],
    on_job: Callable[[Job, str], None] | None = None,
    on_iter: Callable[[IterStats], None] | None = None,
    executor: str = "local", workers: int = 1, address: str | None = None,
    on_progress: Callable[[Progress], None] | None = None,
) -> dict[str, Path]:  # fmt: skip
    """Run the jobs and the clone fits they need as a dependency graph (``rl.graph``),
    skipping finished jobs; returns ``"level<L>/<name>"`` -> directory for every job.

    ``executor``: ``local`` runs ``workers`` nodes side by side in processes of their own
    (in this process when 1, where ``on_iter`` sees every PPO iteration); ``ray`` runs each
    as a Ray task of ``training.threads`` CPUs on the cluster at ``address`` (else on a
    local Ray instance of ``workers`` x threads CPUs); every node must see ``root``.
    ``on_job(job, status)``: "training" when a job starts, then "trained" or "skipped
    (done)"; ``on_progress``: every change, with the counts and an ETA."""
    root = Path(root).absolute()  # the workers join it to their paths
    threads = spec.training.threads
    nodes = population_graph(spec, jobs)

    def report(p: Progress) -> None:
        if on_job and p.node.job is not None:
            on_job(p.node.job, "training" if p.status == "started" else p.status)
        if on_progress:
            on_progress(p)

    if executor == "ray":
        with ray_session(workers * threads, address) as ray:
            results = run_graph(nodes, root, RayTasks(ray, spec, root, run_node, threads), report)
    elif executor == "local":
        if workers <= 1:
            runner = InProcess(spec, root, run_node, on_iter)
        else:
            runner = LocalPool(spec, root, run_node, workers, threads)
        results = run_graph(nodes, root, runner, report)
    else:
        raise ValueError(f"executor: unknown executor {executor!r}; use local or ray")
    return {f"level{n.level}/{n.job.name}": Path(results[n.name]["dir"])
            for n in nodes if n.job is not None}  # fmt: skip
