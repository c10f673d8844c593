"""``pemn-datagen build``: train the population, roll it out into shards, write the
manifest last, render the report.

Stages: (1) population: every job of ``rl.population.plan`` (finished jobs are reused);
(2) rollouts: one shard per (level, split, policy pair, chunk of at most
``SHARD_EPISODES`` episodes) -> four Parquet tables and one MCAP file, each written to a
temp name and renamed; a shard whose five files exist is finished and skipped on a rerun;
(3) ``manifest.json`` with every file's sha256, written last; (4) ``report/``.

Shards run on an executor: ``local`` (a process pool, one thread per worker) or ``ray``
(the same function as Ray tasks). Every shard is a pure function of (spec, shard), so the
dataset does not depend on the executor, the worker count or interruptions.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .sim.engine import map_seed
from .spec import Spec

TABLES = ("steps", "agents", "episodes", "maps")
SHARD_EPISODES = 256  # episodes per shard at most: one recorded batch
BUILD_FILE = "build.json"  # written first: which spec this directory is being built for
MANIFEST = "manifest.json"


class BuildError(Exception):
    """A build that cannot go on, with a message naming the path at fault."""


@dataclass(frozen=True)
class Shard:
    level: int
    split: str
    algo: str  # pemn, ippo, mappo, mfpo
    alphas: tuple[float, float] | None  # the pair's personalities (None for baselines)
    first: int  # global episode index (within level and split) of its first episode
    count: int
    chunk: int = 0

    @property
    def tag(self) -> str:
        if self.alphas is None:
            return self.algo
        return f"{self.algo}-{self.alphas[0]:.1f}-{self.alphas[1]:.1f}"

    @property
    def stem(self) -> str:
        return f"part-{self.split}-{self.tag}-{self.chunk:03d}"

    def files(self, root: Path) -> dict[str, Path]:
        out = {t: root / t / f"level={self.level}" / f"{self.stem}.parquet" for t in TABLES}
        out["mcap"] = root / "mcap" / f"level={self.level}" / f"{self.stem}.mcap"
        return out

    def done(self, root: Path) -> bool:
        return all(p.is_file() for p in self.files(root).values())

    def episode_ids(self) -> list[str]:
        return [
            f"L{self.level}-{self.split}-{self.tag}-{i:06d}"
            for i in range(self.first, self.first + self.count)
        ]


def plan_shards(spec: Spec, levels: list[int] | None = None) -> list[Shard]:
    """Every rollout shard of the spec, in a fixed order. Each (level, split) numbers its
    episodes 0, 1, ... across policy pairs, and episode i draws map ``map_seed(split,
    generation.seed, i)``: the splits' map streams are disjoint."""
    gen = spec.generation
    grid = spec.personality.alphas
    pairs: list[tuple[str, tuple[float, float] | None]] = []
    algos = spec.training.algorithms
    if "pemn" in algos:
        pairs += [("pemn", (a, b)) for a in grid for b in grid]
    pairs += [(a, None) for a in algos if a != "pemn"]
    shards = []
    for lv in levels or [x.level for x in spec.levels]:
        for split, n in gen.episodes_per_pair.items():
            if n == 0:
                continue
            for p, (algo, alphas) in enumerate(pairs):
                for c in range(math.ceil(n / SHARD_EPISODES)):
                    count = min(SHARD_EPISODES, n - c * SHARD_EPISODES)
                    first = p * n + c * SHARD_EPISODES
                    shards.append(Shard(lv, split, algo, alphas, first, count, c))
    return shards


@dataclass
class ShardResult:
    shard: Shard
    files: dict[str, str]  # table -> path relative to root
    episodes: int
    agent_steps: int
    outcomes: dict[str, int]
    seconds: dict[str, float] = field(default_factory=dict)


def _limit_threads(n: int) -> None:
    import numba
    import torch

    torch.set_num_threads(n)
    numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))


def run_shard(spec_dict: dict, root: str, shard: Shard, threads: int = 1) -> ShardResult:
    """Roll one shard out and write its five files (each atomically). Pure in (spec, shard)."""
    from .data.mcap_writer import write_mcap
    from .data.record import record
    from .data.tables import batch_tables, write_parquet
    from .rl.evaluate import policy_fn, population_policy
    from .scenario import sample_map
    from .sim import kernels as K

    _limit_threads(threads)
    spec = Spec.model_validate(spec_dict)
    rootp = Path(root)
    t0 = time.perf_counter()
    lv = spec.level(shard.level)
    maps = [
        sample_map(lv, spec.engine, map_seed(shard.split, spec.generation.seed, i))
        for i in range(shard.first, shard.first + shard.count)
    ]
    pol, ckpt = population_policy(rootp, spec, shard.level, shard.algo, shard.alphas)
    n_end = lv.spawn.agents_per_end
    n_agents = 2 * n_end
    if shard.alphas is None:
        alphas = np.full(n_agents, np.nan, np.float32)
    else:
        alphas = np.array([shard.alphas[0]] * n_end + [shard.alphas[1]] * n_end, np.float32)
    t1 = time.perf_counter()
    batch = record(
        spec, shard.level, shard.split, maps, policy_fn([pol] * n_agents), alphas[None],
        [shard.algo] * n_agents, [ckpt] * n_agents, shard.episode_ids(), threads=threads,
        lidar=spec.generation.lidar,
    )  # fmt: skip
    t2 = time.perf_counter()
    files = shard.files(rootp)
    for t, table in batch_tables(batch).items():
        files[t].parent.mkdir(parents=True, exist_ok=True)
        write_parquet(table, files[t])
    t3 = time.perf_counter()
    files["mcap"].parent.mkdir(parents=True, exist_ok=True)
    write_mcap(batch, files["mcap"])
    t4 = time.perf_counter()
    present = batch.present
    outcomes = {
        K.OUTCOME_NAMES[c]: int(((batch.outcome == c) & present).sum())
        for c in (K.GOAL, K.COLLISION, K.OFFROAD, K.DEADLOCK, K.TIMEOUT)
    }
    return ShardResult(
        shard=shard,
        files={k: p.relative_to(rootp).as_posix() for k, p in files.items()},
        episodes=batch.num_episodes,
        agent_steps=batch.agent_steps(),
        outcomes=outcomes,
        seconds={"setup": t1 - t0, "rollout": t2 - t1, "parquet": t3 - t2, "mcap": t4 - t3},
    )


# ---------------------------------------------------------------------------- executors
def _worker_init(threads: int) -> None:
    _limit_threads(threads)  # the environment is worker_env's, set when the worker started


def worker_env(threads: int) -> dict[str, str]:
    """The environment a shard worker process must start with. numba launches its OpenMP
    team of NUMBA_NUM_THREADS threads (default: every core) on its first parallel kernel,
    whatever ``set_num_threads`` says later, and the idle team spins after every engine
    step, starving torch's policy inference in the same process: one level-3 shard, 200
    episodes, inference 2.3 s with the default team of 2, 0.37 s with NUMBA_NUM_THREADS=1."""
    n = str(threads)
    return {"NUMBA_NUM_THREADS": n, "OMP_NUM_THREADS": n, "MKL_NUM_THREADS": n}


@contextmanager
def _environ(env: dict[str, str]):
    """``os.environ`` updated with ``env`` inside the block (child processes started in it
    inherit it), restored after."""
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run_local(
    spec: Spec, root: Path, shards: list[Shard], workers: int,
    on_done: Callable[[ShardResult], None],
) -> None:  # fmt: skip
    """Shards on a process pool of ``workers`` processes, one thread each (in this process
    when workers == 1)."""
    spec_dict = spec.model_dump(mode="json")
    if workers <= 1:
        for s in shards:
            on_done(run_shard(spec_dict, str(root), s, 1))
        return
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with (
        _environ(worker_env(1)),
        ProcessPoolExecutor(
            workers, mp_context=ctx, initializer=_worker_init, initargs=(1,)
        ) as pool,
    ):
        pending = {pool.submit(run_shard, spec_dict, str(root), s, 1) for s in shards}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                on_done(f.result())


def run_ray(
    spec: Spec, root: Path, shards: list[Shard], workers: int,
    on_done: Callable[[ShardResult], None], address: str | None = None,
) -> None:  # fmt: skip
    """The same shards as Ray tasks (one CPU each); ``address`` joins a running cluster,
    else a local Ray instance with ``workers`` CPUs is started. Every node must see
    ``root`` (a shared file system) for the checkpoints it reads and the files it writes."""
    try:
        import ray
    except ImportError as err:
        raise BuildError("--executor ray: Ray is not installed (pip install 'ray')") from err
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        started = True
    try:
        task = ray.remote(num_cpus=1, runtime_env={"env_vars": worker_env(1)})(_ray_shard)
        spec_dict = spec.model_dump(mode="json")
        pending = [task.remote(spec_dict, str(root), s) for s in shards]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                on_done(ray.get(ref))
    finally:
        if started:
            ray.shutdown()


def _ray_shard(spec_dict: dict, root: str, shard: Shard) -> ShardResult:
    _worker_init(1)
    return run_shard(spec_dict, root, shard, 1)


# ---------------------------------------------------------------------------- the build
@dataclass
class BuildSummary:
    root: Path
    episodes: int = 0
    agent_steps: int = 0
    outcomes: dict[str, int] = field(default_factory=dict)
    shards_run: int = 0
    shards_skipped: int = 0
    stage_seconds: dict[str, float] = field(default_factory=dict)
    bytes: dict[str, int] = field(default_factory=dict)


def check_root(root: Path, spec: Spec, overwrite: bool) -> None:
    """Refuse a directory that holds (or is being built for) a dataset of another spec."""
    for name in (MANIFEST, BUILD_FILE):
        f = root / name
        if not f.is_file():
            continue
        try:
            other = json.loads(f.read_text()).get("spec_hash")
        except (OSError, ValueError) as err:
            raise BuildError(f"{f}: unreadable ({err}); use --overwrite to replace it") from err
        if other != spec.spec_hash():
            if not overwrite:
                raise BuildError(
                    f"{root}: holds a dataset of another spec (hash {other}, this spec "
                    f"{spec.spec_hash()}); choose another --out or pass --overwrite"
                )
            clear_dataset(root)
            return


def clear_dataset(root: Path) -> None:
    """Remove a dataset's data (tables, MCAP, report, manifest); trained population jobs
    are keyed by their config hash and stay reusable."""
    for name in (*TABLES, "mcap", "report"):
        shutil.rmtree(root / name, ignore_errors=True)
    for name in (MANIFEST, BUILD_FILE):
        (root / name).unlink(missing_ok=True)


def _remove_temp_files(root: Path) -> None:
    """Files (and population job directories) an interrupted build left half-written."""
    for name in (*TABLES, "mcap", "report"):
        d = root / name
        if d.is_dir():
            for p in d.rglob("*.tmp*"):
                if p.is_file():
                    p.unlink()
    for d in (root / "population").glob("level=*/*.tmp"):
        shutil.rmtree(d, ignore_errors=True)


def build(
    spec: Spec,
    root: Path,
    executor: str = "local",
    workers: int | None = None,
    overwrite: bool = False,
    address: str | None = None,
    levels: list[int] | None = None,
    progress: Callable[[str, int, int, str], None] | None = None,
    report: bool = True,
) -> BuildSummary:
    """Build the dataset of ``spec`` into ``root`` (resuming an interrupted build).
    ``progress(stage, done, total, text)`` is called as work finishes."""
    from .data.manifest import write_manifest
    from .rl.population import plan, train_population

    if executor not in ("local", "ray"):
        raise BuildError(f"--executor: unknown executor {executor!r}; use local or ray")
    workers = workers or os.cpu_count() or 1
    root = Path(root).absolute()  # shard paths are joined to it; manifest paths are relative
    check_root(root, spec, overwrite)
    root.mkdir(parents=True, exist_ok=True)
    from .data.manifest import atomic_write_text

    atomic_write_text(root / BUILD_FILE, json.dumps({"spec_hash": spec.spec_hash()}) + "\n")
    (root / MANIFEST).unlink(missing_ok=True)  # the manifest is rewritten last
    _remove_temp_files(root)
    summary = BuildSummary(root)
    say = progress or (lambda *a: None)

    # 1. population
    t0 = time.perf_counter()
    jobs = plan(spec, levels)
    n_done = [0]

    def on_job(job, status):
        if status != "training":
            n_done[0] += 1
        say("population", n_done[0], len(jobs), f"level {job.level} {job.name}: {status}")

    _limit_threads(spec.training.threads)
    job_dirs = list(train_population(spec, root, jobs, on_job).values())
    summary.stage_seconds["population"] = time.perf_counter() - t0

    # 2. rollouts
    t0 = time.perf_counter()
    shards = plan_shards(spec, levels)
    todo = [s for s in shards if not s.done(root)]
    summary.shards_skipped = len(shards) - len(todo)
    part_seconds: dict[str, float] = {}

    def on_done(r: ShardResult) -> None:
        summary.shards_run += 1
        summary.episodes += r.episodes
        summary.agent_steps += r.agent_steps
        for k, v in r.outcomes.items():
            summary.outcomes[k] = summary.outcomes.get(k, 0) + v
        for k, v in r.seconds.items():
            part_seconds[k] = part_seconds.get(k, 0.0) + v
        done = summary.shards_skipped + summary.shards_run
        say("rollouts", done, len(shards), f"{r.shard.stem} (level {r.shard.level})")

    if executor == "ray":
        run_ray(spec, root, todo, workers, on_done, address)
    else:
        run_local(spec, root, todo, workers, on_done)
    summary.stage_seconds["rollouts"] = time.perf_counter() - t0
    summary.stage_seconds.update({f"rollouts.{k}": v for k, v in part_seconds.items()})

    # 3. manifest, last of the data
    t0 = time.perf_counter()
    files = sorted(_dataset_files(root, shards, job_dirs))
    counts = _counts(root, shards)
    summary.episodes, summary.agent_steps = counts["episodes"], counts["agent_steps"]
    summary.outcomes = counts["outcomes"]
    for p in files:
        kind = p.relative_to(root).parts[0]
        summary.bytes[kind] = summary.bytes.get(kind, 0) + p.stat().st_size
    summary.stage_seconds["manifest"] = time.perf_counter() - t0
    write_manifest(
        root,
        spec.model_dump(mode="json"),
        spec.spec_hash(),
        files,
        {k: v for k, v in counts.items() if k != "outcomes"} | {"outcomes": counts["outcomes"]},
        dict(summary.stage_seconds),
        {"shards": len(shards), "executor": executor, "workers": workers},
    )
    # 4. the report, after the manifest: a report that fails loses no data
    if report:
        from .report import render_report

        t1 = time.perf_counter()
        try:
            render_report(root)
        except Exception as err:
            msg = f"the report failed ({err!r}); the dataset itself is complete (manifest)"
            raise BuildError(f"{root / 'report'}: {msg}") from err
        summary.stage_seconds["report"] = time.perf_counter() - t1
    return summary


def _dataset_files(root: Path, shards: Iterable[Shard], job_dirs: list[Path]) -> list[Path]:
    """The shards' files, the planned population jobs' files and the warm-start caches of
    their levels (a job of an older recipe left in population/ is not part of the dataset)."""
    files = [p for s in shards for p in s.files(root).values()]
    levels = {d.parent for d in job_dirs}
    dirs = list(job_dirs) + [b for lv in levels for b in lv.glob("bc-*") if b.is_dir()]
    for d in dirs:
        if ".tmp" not in d.name:
            files += [p for p in d.rglob("*") if p.is_file()]
    return files


def _counts(root: Path, shards: list[Shard]) -> dict:
    """Episode, agent-step and outcome totals read back from the written agents tables."""
    import polars as pl

    agents = [str(s.files(root)["agents"]) for s in shards]
    steps = [str(s.files(root)["steps"]) for s in shards]
    if not agents:
        return {"episodes": 0, "agent_steps": 0, "outcomes": {}}
    a = pl.scan_parquet(agents).select("episode_id", "outcome").collect()
    n_steps = pl.scan_parquet(steps).select(pl.col("valid").sum()).collect().item()
    oc = a.drop_nulls("outcome").group_by("outcome").len().sort("outcome")
    return {
        "episodes": a["episode_id"].n_unique(),
        "agent_steps": int(n_steps),
        "outcomes": dict(zip(oc["outcome"].to_list(), oc["len"].to_list(), strict=True)),
    }


def summary_rows(summary: BuildSummary) -> list[tuple[str, str]]:
    agents = max(sum(summary.outcomes.values()), 1)
    rows = [
        ("episodes", f"{summary.episodes:,}"),
        ("agent-steps", f"{summary.agent_steps:,}"),
        ("shards run / reused", f"{summary.shards_run} / {summary.shards_skipped}"),
    ]
    for k in ("goal", "collision", "offroad", "deadlock", "timeout"):
        rows.append((f"outcome {k}", f"{summary.outcomes.get(k, 0) / agents:.3f}"))
    for k, v in sorted(summary.bytes.items()):
        rows.append((f"bytes {k}", f"{v / 2**20:,.1f} MiB"))
    for k, v in summary.stage_seconds.items():
        rows.append((f"time {k}", f"{v:,.1f} s"))
    return rows
