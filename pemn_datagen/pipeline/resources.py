"""The memory a build needs, estimated from its spec before anything runs, against the
memory this machine has available: a build that cannot fit is refused with both figures,
before any training (``build --force-resources`` goes ahead anyway).

A build's stages run one after another, so its peak is the larger of two: the population
(``jobs`` training processes side by side, each a PPO job or a behaviour-cloning fit) and
the rollouts (``workers`` processes, each recording one shard). The figures per process
were measured with ``ru_maxrss`` on the smoke spec (2 cars, 107 observation floats):

- a process with torch, numba and the engine loaded: 366 MiB, and 71 KiB more per
  environment (146 MiB for 2048 envs);
- a PPO iteration: 5.7 (IPPO), 6.3 (MAPPO) and 7.1 (PeMN) times the rollout's observations
  ((rollout_steps + 1) x num_envs x cars x observation floats x 4 bytes): the rollout
  buffers, the normalised copy, the critic's inputs (the other cars' observations for
  each car) and the actor's inputs;
- behaviour cloning: 1.08 times its samples' observations, labels and alphas.

Disk is not estimated: the tables' size depends on how long the episodes last (a
collision ends one), which only the rollouts tell.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from ..config import Spec
from ..sim.codes import obs_size
from .outdir import BuildError

__all__ = ["Estimate", "ResourceError", "available_memory", "check_memory", "estimate_memory"]

PROCESS_BYTES = 400 * 2**20  # a worker with torch, numba and the engine loaded (366 MiB)
ENGINE_BYTES_PER_ENV = 72 * 2**10  # the engine's state and maps, per environment (71 KiB)
PPO_COPIES = 5.0  # a PPO iteration's peak, in rollout observations, with one car ...
PPO_COPIES_PER_OTHER_CAR = 2.0  # ... and this many more per other car (7.1 with 2 cars)
CLONE_COPIES = 1.25  # behaviour cloning's peak, in its samples (1.08 measured)
# a recorded shard, its four tables and its MCAP messages (a shard of a split without MCAP,
# generation.mcap, holds less: the estimate stays an upper bound for it)
RECORD_COPIES = 4.0
CLONE_ENVS_MAX = 256  # the clone's environments at most (rl.clone.fit_clone)


class ResourceError(BuildError):
    """A build that this machine cannot hold; the message gives both figures."""


@dataclass(frozen=True)
class Estimate:
    """One stage's memory: ``processes`` side by side, each up to ``per_process`` bytes."""

    stage: str
    processes: int
    per_process: int
    detail: str  # what the largest process holds

    @property
    def total(self) -> int:
        return self.processes * self.per_process


def _obs_floats(spec: Spec) -> int:
    e = spec.engine
    return obs_size(e.lidar_rays, e.route_points, e.nearest_cars, e.route_zones)


def _gib(n: float) -> str:
    return f"{n / 2**30:,.1f} GiB"


def _ppo_bytes(spec: Spec, cars: int) -> tuple[int, str]:
    tr = spec.training
    obs = (tr.ppo.rollout_steps + 1) * tr.num_envs * cars * _obs_floats(spec) * 4
    copies = PPO_COPIES + PPO_COPIES_PER_OTHER_CAR * (cars - 1)
    size = PROCESS_BYTES + tr.num_envs * ENGINE_BYTES_PER_ENV + int(copies * obs)
    what = (f"a PPO job's rollout of {tr.ppo.rollout_steps + 1} steps x {tr.num_envs} envs x "
            f"{cars} cars ({_gib(obs)} of observations, about {copies:g} copies at its "
            "update)")  # fmt: skip
    return size, what


def _clone_bytes(spec: Spec, level: int, cars: int) -> tuple[int, str]:
    tr = spec.training
    envs = min(tr.num_envs, CLONE_ENVS_MAX)
    samples = max(tr.clone_samples(False, level), tr.clone_samples(True, level))
    cap = samples + tr.bc_rounds * envs * cars
    held = cap * (_obs_floats(spec) + 3) * 4
    size = PROCESS_BYTES + envs * ENGINE_BYTES_PER_ENV + int(CLONE_COPIES * held)
    return size, f"behaviour cloning {samples} samples ({_gib(held)})"


def estimate_memory(
    spec: Spec, shards: Sequence, levels: list[int] | None = None, jobs: int = 1,
    workers: int = 1, root: Path | None = None, planned: list | None = None,
) -> list[Estimate]:  # fmt: skip
    """The population's and the rollouts' memory: ``jobs`` training processes, ``workers``
    rollout processes recording ``shards`` (``build.plan_shards``), each stage's processes
    at most its tasks. The population is ``planned`` (``rl.jobs.plan``; default: every job
    of ``levels``); with ``root``, its jobs already finished there are left out (a resumed
    build trains only the others)."""
    from ..data.record import BOOL_COLUMNS, FLOAT_COLUMNS
    from ..rl.graph import population_graph
    from ..rl.jobs import plan

    lvs = [spec.level(x) for x in levels] if levels else list(spec.levels)
    out = []
    nodes = population_graph(spec, planned or plan(spec, [lv.level for lv in lvs]))
    todo = [n for n in nodes if n.job is not None and not (root and n.done(root))]
    if todo:
        worst = (0, "")
        for lv in sorted({n.level for n in todo}):
            lv = spec.level(lv)
            cars = 2 * lv.spawn.agents_per_end
            worst = max(worst, _ppo_bytes(spec, cars))
            if spec.training.warm_start == "rule_bc":
                worst = max(worst, _clone_bytes(spec, lv.level, cars))
        out.append(Estimate("population", max(1, min(jobs, len(todo))), worst[0], worst[1]))
    if not shards:
        return out
    per_step = 4 * len(FLOAT_COLUMNS) + len(BOOL_COLUMNS)  # bytes a recorded step holds per car
    per_step += 4 * spec.engine.lidar_rays if spec.generation.lidar else 0
    worst = (0, "")
    for level in sorted({sh.level for sh in shards}):
        lv = spec.level(level)
        batch = max(sh.count for sh in shards if sh.level == level)  # episodes recorded at once
        cars = 2 * lv.spawn.agents_per_end
        held = batch * (lv.horizon_steps + 1) * cars * per_step
        size = PROCESS_BYTES + batch * ENGINE_BYTES_PER_ENV + int(RECORD_COPIES * held)
        worst = max(worst, (size, f"a recorded shard of {batch} episodes ({_gib(held)})"))
    out.append(Estimate("rollouts", max(1, min(workers, len(shards))), worst[0], worst[1]))
    return out


def available_memory() -> int | None:
    """Bytes of memory this machine can give without swapping: ``MemAvailable`` of
    /proc/meminfo (Linux), else the free physical pages (``os.sysconf``), capped by a cgroup
    v2 limit when one is set; None when neither can be read."""
    avail = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
                break
    except (OSError, ValueError, IndexError):
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, AttributeError):
            return None
    cg = Path("/sys/fs/cgroup")
    try:
        limit = (cg / "memory.max").read_text().strip()
        if limit != "max":
            avail = min(avail, int(limit) - int((cg / "memory.current").read_text()))
    except (OSError, ValueError):
        pass
    return avail


def check_memory(
    spec: Spec, shards: Sequence, levels: list[int] | None = None, jobs: int = 1,
    workers: int = 1, root: Path | None = None, available: int | None = None,
    planned: list | None = None,
) -> list[Estimate]:  # fmt: skip
    """:class:`ResourceError` with the needed and the available figures when a stage's
    estimate (:func:`estimate_memory`) exceeds ``available`` (default:
    :func:`available_memory`; nothing is checked when it cannot be read); else the
    estimates."""
    est = estimate_memory(spec, shards, levels, jobs, workers, root, planned)
    have = available_memory() if available is None else available
    if have is None:
        return est
    for e in est:
        if e.total > have:
            procs = f"{e.processes} processes x {_gib(e.per_process)}, " if e.processes > 1 else ""
            raise ResourceError(
                f"memory: the {e.stage} stage needs about {_gib(e.total)} ({procs}{e.detail}); "
                f"this machine has {_gib(have)} available. Lower training.num_envs or "
                "training.ppo.rollout_steps (or --jobs / --workers), or pass --force-resources "
                "to go ahead anyway. Nothing was written"
            )
    return est
