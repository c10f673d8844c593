"""The population as a dependency graph: per level, the warm-start clone fits (one node per
clone, shared by the jobs that start from it, so that nothing fits it twice or at once),
then the PeMN base and the baselines, then the pair fine-tunes of the base. Levels are
independent. ``rl.population.run_node`` runs one node wherever an executor
(``rl.schedule``) puts it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..config import Spec
from ..layout import state_level
from .jobs import Job, job_dir, job_key

CONDITIONED, PLAIN = "bc-conditioned", "bc-plain"


@dataclass(frozen=True)
class Node:
    """One unit of work: a clone fit (``job`` None) or a population job."""

    name: str  # "level=<L>/<job name>", "level=<L>/bc-conditioned[-<candidate>]", ...
    level: int
    algo: str  # a clone's: the algorithm of the policy it is fitted for
    job: Job | None = None
    key: str | None = None  # a job's key (rl.jobs.job_key)
    parent: str | None = None  # a pair's: its base's directory, relative to the root
    candidate: int | None = None  # a clone candidate's index (training.bc_candidates)
    deps: tuple[str, ...] = ()
    weight: float = 1.0  # its expected cost, in agent-steps (or cloned samples): for the ETA

    @property
    def is_clone(self) -> bool:
        return self.job is None

    def done(self, root: Path) -> bool:
        """A finished job (its ``job.json`` exists); a clone is never known done up front."""
        return self.job is not None and (self.dir(root) / "job.json").is_file()

    def dir(self, root: Path) -> Path:
        return job_dir(root, self.job, self.key)


def population_graph(spec: Spec, jobs: list[Job]) -> list[Node]:
    """The nodes of the planned ``jobs`` (in ``rl.jobs.plan`` order: a pair after its base)
    and the clone fits they need, each node after its dependencies."""
    tr = spec.training
    nodes: dict[str, Node] = {}
    for job in jobs:
        parent_key = parent = None
        deps: tuple[str, ...] = ()
        if job.parent:
            base = nodes.get(f"{state_level(job.level)}/{job.parent}")
            if base is None:
                raise RuntimeError(f"{job.name}: plan its base {job.parent} before it")
            parent_key, deps = base.key, (base.name,)
            parent = base.dir(Path(".")).as_posix()
        elif tr.warm_start == "rule_bc":
            deps = _clone_nodes(spec, job, nodes)
        key = job_key(spec, job, parent_key)
        name = f"{state_level(job.level)}/{job.name}"
        nodes[name] = Node(name, job.level, job.algo, job, key, parent, deps=deps,
                           weight=float(job.budget))  # fmt: skip
    return list(nodes.values())


def _clone_nodes(spec: Spec, job: Job, nodes: dict[str, Node]) -> tuple[str, ...]:
    """The clone nodes ``job`` starts from, added to ``nodes`` when new: the conditioned clone
    (or each of its candidates) for a PeMN job, the plain one for a baseline."""
    tr = spec.training
    conditioned = job.algo == "pemn"
    weight = float(tr.clone_samples(conditioned, job.level) * max(tr.bc_rounds, 1))
    k = tr.clone_candidates(job.level) if conditioned else 1
    stem = f"{state_level(job.level)}/{CONDITIONED if conditioned else PLAIN}"
    names = []
    for i in range(k) if k > 1 else [None]:
        name = stem if i is None else f"{stem}-{i}"
        if name not in nodes:
            nodes[name] = Node(name, job.level, job.algo, candidate=i, weight=weight)
        names.append(name)
    return tuple(names)
