"""``pemn-datagen build``: train the population, roll it out into shards, write the
manifest last, render the report.

Stages: (1) population: every job of ``rl.jobs.plan`` (finished jobs are reused);
(2) rollouts: one shard per (level, split, policy pair, chunk of at most
``SHARD_EPISODES`` episodes) -> four Parquet tables, and one MCAP file for the splits of
``generation.mcap``, each written to a temp name and renamed, then the shard's record
``shards/level=<L>/<stem>.json`` (each file's size, sha256 and rows); a rerun reuses a
shard only when its files still match its record, and rebuilds it otherwise; (3)
``manifest.json`` with every file's sha256 (the shards' from their records), written last
and replaced atomically; (4) the dataset card ``README.md`` (``card``), from the manifest;
(5) ``report/``.

The memory the spec needs is estimated first and a build this machine cannot hold is
refused (``resources``); then the output directory is checked and locked (``outdir``): a
build writes only into an absent or empty directory or one of its own, one build at a
time. A ``--level`` build adds to the dataset: the manifest keeps the other levels' entries.

Shards run on an executor: ``local`` (a process pool, one thread per worker) or ``ray``
(the same function as Ray tasks). Every shard is a pure function of (spec, shard), so the
dataset does not depend on the executor, the worker count or interruptions.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import Spec
from ..config.spec import SCENE_SEEDS
from ..data.manifest import CARD, MANIFEST, DatasetError, entry_mismatch, file_entry, stage_label
from ..io import is_temp
from ..layout import MCAP, TABLES, Layout, level_of_data_folder
from ..resumable import ResumableDir, read_json
from ..rl.workers import (
    RayUnavailable,
    limit_threads,
    map_calls,
    process_pool,
    ray_env,
    ray_session,
    start_worker,
)
from ..sim.codes import OUTCOMES
from ..sim.engine import map_seed
from .outdir import (
    BUILD_FILE,
    BuildError,
    claim,
    locked,
    owner,
    temp_files,
    write_marker,
)

__all__ = [
    "BUILD_FILE",
    "MANIFEST",
    "BuildError",
    "build",
    "plan_shards",
    "policy_pairs",
    "scene_id",
    "shard_mcap",
    "shard_stem",
]

log = logging.getLogger(__name__)
SHARD_EPISODES = 256  # episodes per shard at most: one recorded batch


@dataclass(frozen=True)
class Shard:
    level: int
    split: str
    algo: str  # the policy kind: pemn, ippo, mappo, mfpo, rule
    alphas: tuple[float, float] | None  # the pair's personalities (None for baselines)
    first: int  # its first episode: global index within (level, split), or scene index
    count: int
    chunk: int = 0
    scenes: bool = False  # counterfactual scenes first ... first + count - 1
    mcap: bool = True  # also an MCAP file: its split is one of generation.mcap's

    @property
    def tag(self) -> str:
        if self.alphas is None:
            return self.algo
        return f"{self.algo}-{self.alphas[0]:.1f}-{self.alphas[1]:.1f}"

    @property
    def kind(self) -> str:
        """What the file names and episode ids put before the tag: "scene-" for scenes."""
        return "scene-" if self.scenes else ""

    @property
    def stem(self) -> str:
        return f"part-{self.split}-{self.kind}{self.tag}-{self.chunk:03d}"

    def files(self, root: Path) -> dict[str, Path]:
        at = Layout(root)
        tables = (*TABLES, MCAP) if self.mcap else TABLES
        return {t: at.shard_file(t, self.level, self.stem) for t in tables}

    def record(self, root: Path) -> Path:
        """The shard's record: its files' entries, written after them (before them, the
        same file lists their paths with ``"complete": false``)."""
        return Layout(root).record(self.level, self.stem)

    def indices(self) -> range:
        return range(self.first, self.first + self.count)

    def map_seeds(self, seed: int) -> list[int]:
        """The map seed of each episode: ordinary episode i draws the split's map i, scene k
        the split's map SCENE_SEEDS + k (``map_seed``)."""
        base = SCENE_SEEDS if self.scenes else 0
        return [map_seed(self.split, seed, base + i) for i in self.indices()]

    def episode_ids(self) -> list[str]:
        return [f"L{self.level}-{self.split}-{self.kind}{self.tag}-{i:06d}" for i in self.indices()]

    def scene_ids(self) -> list[str | None]:
        """The scene of each episode (None for ordinary episodes): :func:`scene_id`."""
        if not self.scenes:
            return [None] * self.count
        return [scene_id(self.level, self.split, k) for k in self.indices()]


def scene_id(level: int, split: str, k: int) -> str:
    """The id of counterfactual scene ``k`` of a level and split, ``L<level>-<split>-s<k>``
    with k in six digits: every pair's episode of the scene carries it."""
    return f"L{level}-{split}-s{k:06d}"


def policy_pairs(spec: Spec) -> list[tuple[str, tuple[float, float] | None]]:
    """The policy pairs that drive the spec's episodes, in shard order: every personality
    pair of the population, each baseline, every personality pair of the rule driver."""
    grid = spec.personality.alphas
    pairs: list[tuple[str, tuple[float, float] | None]] = []
    algos = spec.training.algorithms
    if "pemn" in algos:
        pairs += [("pemn", (a, b)) for a in grid for b in grid]
    pairs += [(a, None) for a in algos if a != "pemn"]
    if spec.generation.rule:
        pairs += [("rule", (a, b)) for a in grid for b in grid]
    return pairs


def plan_shards(spec: Spec, levels: list[int] | None = None) -> list[Shard]:
    """Every rollout shard of the spec, in a fixed order. Each (level, split) numbers its
    episodes 0, 1, ... across policy pairs, and episode i draws map ``map_seed(split,
    generation.seed, i)``: the splits' map streams are disjoint. Then, per level, the
    counterfactual scenes: every pair drives scenes 0 ... N - 1 of the scenes' split, scene
    k on map ``map_seed(split, generation.seed, SCENE_SEEDS + k)``, which no ordinary
    episode draws. A shard has an MCAP file when its split is one of ``generation.mcap``'s
    (a scenes' shard only with ``generation.counterfactual.mcap``)."""
    gen = spec.generation
    pairs = policy_pairs(spec)
    mcap = gen.mcap_splits()
    n_scenes, cf_split = gen.counterfactual.scenes, gen.counterfactual.split
    shards = []
    for lv in levels or [x.level for x in spec.levels]:
        for split, n in gen.episodes_per_pair.items():
            if n == 0:
                continue
            for p, (algo, alphas) in enumerate(pairs):
                for c in range(math.ceil(n / SHARD_EPISODES)):
                    count = min(SHARD_EPISODES, n - c * SHARD_EPISODES)
                    first = p * n + c * SHARD_EPISODES
                    shards.append(
                        Shard(lv, split, algo, alphas, first, count, c, mcap=split in mcap)
                    )
        for algo, alphas in pairs:
            for c in range(math.ceil(n_scenes / SHARD_EPISODES)):
                count = min(SHARD_EPISODES, n_scenes - c * SHARD_EPISODES)
                first = c * SHARD_EPISODES
                shards.append(Shard(lv, cf_split, algo, alphas, first, count, c, scenes=True,
                                    mcap=cf_split in mcap and gen.counterfactual.mcap))  # fmt: skip
    return shards


@dataclass
class ShardResult:
    shard: Shard
    entries: list[dict]  # the manifest entries of its files (data.manifest.file_entry)
    episodes: int
    agent_steps: int
    outcomes: dict[str, int]
    seconds: dict[str, float] = field(default_factory=dict)


def _driver(spec: Spec, rootp: Path, shard: Shard) -> tuple[list, Callable, np.ndarray, str]:
    """What a shard's rollout needs: its maps, the cars' actor, each car's alpha (NaN for a
    baseline) and the checkpoint it came from ("" for the rule driver)."""
    from ..rl.evaluate import policy_fn, population_policy
    from ..scenario import sample_map
    from ..sim.rule import prior_config

    lv = spec.level(shard.level)
    maps = [sample_map(lv, spec.engine, m) for m in shard.map_seeds(spec.generation.seed)]
    n_end = lv.spawn.agents_per_end
    n_agents = 2 * n_end
    if shard.algo == "rule":  # the rule driver, its personality from the spec's prior
        actor = policy_fn(["rule"] * n_agents, prior_config(spec.training.bc_prior, shard.level))
        ckpt = ""
    else:
        pol, ckpt = population_policy(rootp, spec, shard.level, shard.algo, shard.alphas)
        actor = policy_fn([pol] * n_agents)
    if shard.alphas is None:
        alphas = np.full(n_agents, np.nan, np.float32)
    else:
        alphas = np.array([shard.alphas[0]] * n_end + [shard.alphas[1]] * n_end, np.float32)
    return maps, actor, alphas, ckpt


def _record_shard(spec: Spec, shard: Shard, driver: tuple, threads: int):
    """The shard's episodes (an ``EpisodeBatch``), rolled out by ``driver`` (:func:`_driver`)."""
    from ..data.record import record

    maps, actor, alphas, ckpt = driver
    n = len(alphas)
    return record(
        spec, shard.level, shard.split, maps, actor, alphas[None], [shard.algo] * n,
        [ckpt] * n, shard.episode_ids(), threads=threads, lidar=spec.generation.lidar,
        scene_ids=shard.scene_ids(),
    )  # fmt: skip


def run_shard(spec_dict: dict, root: str, shard: Shard, threads: int = 1) -> ShardResult:
    """Roll one shard out and write its four tables and, if ``shard.mcap``, its MCAP file
    (each atomically). Pure in (spec, shard)."""
    from ..data.mcap_writer import write_mcap
    from ..data.tables import batch_tables, write_parquet
    from ..sim import kernels as K

    limit_threads(threads)
    spec = Spec.model_validate(spec_dict)
    rootp = Path(root)
    t0 = time.perf_counter()
    driver = _driver(spec, rootp, shard)
    files = shard.files(rootp)
    rels = [p.relative_to(rootp).as_posix() for p in files.values()]
    _write_record(shard.record(rootp), [{"path": r} for r in rels], complete=False)
    t1 = time.perf_counter()
    batch = _record_shard(spec, shard, driver, threads)
    t2 = time.perf_counter()
    for t, table in batch_tables(batch).items():
        files[t].parent.mkdir(parents=True, exist_ok=True)
        write_parquet(table, files[t])
    t3 = time.perf_counter()
    if shard.mcap:
        files["mcap"].parent.mkdir(parents=True, exist_ok=True)
        write_mcap(batch, files["mcap"])
    entries = [file_entry(rootp, p) for p in files.values()]
    _write_record(shard.record(rootp), entries, complete=True)
    t4 = time.perf_counter()
    present = batch.present
    outcomes = {K.OUTCOME_NAMES[c]: int(((batch.outcome == c) & present).sum()) for c in K.ENDED}
    return ShardResult(
        shard=shard,
        entries=entries,
        episodes=batch.num_episodes,
        agent_steps=batch.agent_steps(),
        outcomes=outcomes,
        seconds={"setup": t1 - t0, "rollout": t2 - t1, "parquet": t3 - t2, "mcap": t4 - t3},
    )


def shard_stem(part: str) -> str:
    """The stem of a shard's file name (``part-train-rule-0.0-0.2-000``), without its
    ``.parquet``, ``.mcap`` or ``.json``."""
    name = Path(part).name
    for suffix in (".parquet", ".mcap", ".json"):
        name = name.removesuffix(suffix)
    return name


def shard_mcap(root: Path, part: str, out: Path, threads: int = 1) -> tuple[Path, Shard]:
    """Write the MCAP file of one shard of the finished dataset at ``root`` to ``out``, for a
    shard the build wrote none for (``generation.mcap``). ``part`` names the shard by any of
    its files (``steps/level-1/part-train-rule-0.0-0.0-000.parquet``) or as
    ``level-1/part-train-rule-0.0-0.0-000``. The shard is rolled out again from the spec in
    the manifest (and the population's checkpoints): a pure function of (spec, shard), its
    steps table is checked to equal the dataset's before the MCAP file is written. Raises
    :class:`BuildError` naming what is wrong."""
    from ..data.dataset import Dataset
    from ..data.mcap_writer import write_mcap
    from ..data.tables import read_table, steps_table

    root = Path(root)
    try:
        spec = Spec.model_validate(Dataset(root, schema=False).spec_dict)
    except (DatasetError, KeyError, ValueError) as err:
        raise BuildError(f"{root}: not a finished dataset ({err})") from None
    parts = Path(part).parts
    level = level_of_data_folder(parts[-2]) if len(parts) >= 2 else None
    stem = shard_stem(part)
    if level is None:
        raise BuildError(
            f"{part}: name a shard as level-<L>/<file stem> or by one of its files "
            "(steps/level-1/part-train-rule-0.0-0.0-000.parquet)"
        )
    levels = [lv.level for lv in spec.levels]
    found = [s for s in plan_shards(spec, [level]) if s.stem == stem] if level in levels else []
    if not found:
        raise BuildError(f"{part}: no shard {stem!r} of level {level} in the dataset's spec")
    shard = found[0]
    steps = shard.files(root)["steps"]
    limit_threads(threads)
    batch = _record_shard(spec, shard, _driver(spec, root, shard), threads)
    try:
        same = read_table(steps, table="steps").equals(steps_table(batch))
    except DatasetError as err:
        raise BuildError(str(err)) from None
    if not same:
        raise BuildError(
            f"{steps}: the shard rolled out again differs from this file (built by another "
            "pemn-datagen?); no MCAP file written"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    write_mcap(batch, out)
    return out, shard


def _write_record(path: Path, entries: list[dict], complete: bool) -> None:
    doc = {"complete": complete, "files": entries}
    ResumableDir.write_record(path, json.dumps(doc, sort_keys=True, indent=1) + "\n", durable=True)


def check_shard(root: Path, shard: Shard, known: dict[str, dict]) -> tuple[list[dict] | None, str]:
    """The entries of a finished shard whose files (``Shard.files``) match what was recorded
    when they were written (its record, or else the entries ``known`` from the previous
    manifest of the same spec), re-hashed now; else (None, why it must be rebuilt: "" when
    it was never finished)."""
    want = [p.relative_to(root).as_posix() for p in shard.files(root).values()]
    rec = shard.record(root)
    doc = None
    if rec.is_file():
        doc = read_json(rec)
        if doc is None:
            return None, f"{rec.relative_to(root).as_posix()}: unreadable shard record"
    if isinstance(doc, dict) and doc.get("complete") is True:
        recorded = {e.get("path"): e for e in doc.get("files", []) if isinstance(e, dict)}
    elif all(r in known for r in want) and doc is None:
        recorded = {r: known[r] for r in want}  # a dataset written before shard records
    else:
        return None, ""
    entries = []
    for rel in want:
        e = recorded.get(rel)
        if e is None:
            return None, f"{rel}: not in the shard's record"
        if (why := entry_mismatch(root, e, "shard record")) is not None:
            return None, why
        entries.append(e)
    if doc is None:
        _write_record(rec, entries, complete=True)
    return entries, ""


# ---------------------------------------------------------------------------- executors
def run_local(
    spec: Spec, root: Path, shards: list[Shard], workers: int,
    on_done: Callable[[ShardResult], None],
) -> None:  # fmt: skip
    """Shards on a process pool of ``workers`` processes, one thread each (in this process
    when workers == 1)."""
    spec_dict = spec.model_dump(mode="json")
    calls = [(spec_dict, str(root), s, 1) for s in shards]
    if workers <= 1:
        map_calls(None, run_shard, calls, lambda i, res: on_done(res))
        return
    with process_pool(workers, 1) as pool:
        map_calls(pool, run_shard, calls, lambda i, res: on_done(res))


def run_ray(
    spec: Spec, root: Path, shards: list[Shard], workers: int,
    on_done: Callable[[ShardResult], None], address: str | None = None,
) -> None:  # fmt: skip
    """The same shards as Ray tasks (one CPU each); ``address`` joins a running cluster,
    else a local Ray instance with ``workers`` CPUs is started. Every node must see
    ``root`` (a shared file system) for the checkpoints it reads and the files it writes."""
    try:
        with ray_session(workers, address) as ray:
            opts = {"num_cpus": 1, "runtime_env": {"env_vars": ray_env(1)}}
            task = ray.remote(**opts)(_ray_shard)
            spec_dict = spec.model_dump(mode="json")
            pending = [task.remote(spec_dict, str(root), s) for s in shards]
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    on_done(ray.get(ref))
    except RayUnavailable as err:
        raise BuildError(str(err)) from None


def _ray_shard(spec_dict: dict, root: str, shard: Shard) -> ShardResult:
    start_worker(1)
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
    shards_rebuilt: list[str] = field(default_factory=list)  # why each damaged one was
    stage_seconds: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)  # what the build left undone, and why
    bytes: dict[str, int] = field(default_factory=dict)


def _remove_temp_files(root: Path) -> None:
    """Files and population job directories an interrupted build left half-written (names
    of the exact form ``io.temp_path`` makes, and nothing else)."""
    for p in temp_files(root):
        p.unlink()
    for d in Layout(root).jobs():
        if is_temp(d):
            shutil.rmtree(d, ignore_errors=True)


def _previous_manifest(root: Path, spec: Spec) -> dict | None:
    """The manifest a previous build of this spec left in ``root`` (None: none, another
    spec's, or unreadable: then nothing of it is trusted)."""
    from ..data.manifest import read_manifest

    try:
        doc = read_manifest(root)
    except DatasetError:
        return None
    return doc if doc.get("spec_hash") == spec.spec_hash() else None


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
    jobs: int = 1,
    force_resources: bool = False,
) -> BuildSummary:
    """Build the dataset of ``spec`` into ``root`` (resuming an interrupted build).
    ``progress(stage, done, total, text)`` is called as work finishes. ``executor`` runs
    the population's jobs and the rollout shards: ``local`` (``jobs`` population jobs side
    by side, ``workers`` shard processes) or ``ray`` (the cluster at ``address``, else a
    local Ray instance of ``workers`` CPUs). A build that this machine's memory cannot
    hold (``resources.check_memory``) is refused before anything runs, unless
    ``force_resources``; on a Ray cluster the memory is the cluster's and is not checked."""
    if executor not in ("local", "ray"):
        raise BuildError(f"--executor: unknown executor {executor!r}; use local or ray")
    workers = workers or os.cpu_count() or 1
    root = Path(root).absolute()  # shard paths are joined to it; manifest paths are relative
    owner(root)  # a foreign directory is refused before anything is written into it
    if not force_resources and not (executor == "ray" and address):
        from .resources import check_memory

        # a local Ray instance runs the population as ``workers`` tasks
        pop_workers = jobs if executor == "local" else workers
        check_memory(spec, plan_shards(spec, levels), levels, pop_workers, workers, root)
    root.mkdir(parents=True, exist_ok=True)
    with locked(root):
        claim(root, spec.spec_hash(), overwrite)
        if executor != "ray":
            return _build(spec, root, executor, workers, address, levels, progress, report, jobs)
        try:
            with ray_session(workers, address):  # one connection for both stages
                return _build(spec, root, executor, workers, address, levels, progress, report,
                              jobs)  # fmt: skip
        except RayUnavailable as err:
            raise BuildError(str(err)) from None


def _build(
    spec: Spec, root: Path, executor: str, workers: int, address: str | None,
    levels: list[int] | None, progress: Callable[[str, int, int, str], None] | None,
    report: bool, jobs: int = 1,
) -> BuildSummary:  # fmt: skip
    from ..data.manifest import write_manifest
    from ..rl.checkpoints import CheckpointError
    from ..rl.jobs import plan
    from ..rl.population import train_population
    from ..rl.schedule import Progress

    previous = _previous_manifest(root, spec)  # kept in place until the new one replaces it
    known = {e["path"]: e for e in previous["files"] if isinstance(e, dict)} if previous else {}
    # a --level build adds to the dataset: the levels it does not rebuild keep the entries
    # the previous manifest gave them, checked before anything is written
    kept = _other_levels(root, spec, levels, known)
    write_marker(root, spec.spec_hash())
    _remove_temp_files(root)
    summary = BuildSummary(root)
    say = progress or (lambda *a: None)

    # 1. population
    t0 = time.perf_counter()
    plan_jobs = plan(spec, levels)

    def on_progress(p: Progress) -> None:
        say("population", p.done, p.total, p.line())

    limit_threads(spec.training.threads)
    try:
        # on Ray the population's workers are tasks of training.threads CPUs; locally
        # ``jobs`` processes side by side
        pop_workers = workers if executor == "ray" else jobs
        job_dirs = list(train_population(spec, root, plan_jobs, executor=executor,
                                         workers=pop_workers, address=address,
                                         on_progress=on_progress).values())  # fmt: skip
    except CheckpointError as err:
        raise BuildError(f"{err}; nothing of the dataset was deleted") from None
    except RayUnavailable as err:
        raise BuildError(str(err)) from None
    # a job file that the previous manifest lists with other bytes is refused here, before
    # any rollout loads it
    population_entries = _population_entries(root, job_dirs, known)
    summary.stage_seconds["population"] = time.perf_counter() - t0

    # 2. rollouts
    t0 = time.perf_counter()
    shards = plan_shards(spec, levels)
    entries: dict[Shard, list[dict]] = {}
    todo = []
    for s in shards:
        found, why = check_shard(root, s, known)
        if found is not None:
            entries[s] = found
            continue
        if why:
            log.warning("%s: damaged (%s); rebuilding the shard", s.stem, why)
            say("rollouts", len(entries), len(shards), f"rebuilding {s.stem}: {why}")
            summary.shards_rebuilt.append(why)
        todo.append(s)
    summary.shards_skipped = len(shards) - len(todo)
    part_seconds: dict[str, float] = {}

    def on_done(r: ShardResult) -> None:
        entries[r.shard] = r.entries
        summary.shards_run += 1
        summary.episodes += r.episodes
        summary.agent_steps += r.agent_steps
        for k, v in r.outcomes.items():
            summary.outcomes[k] = summary.outcomes.get(k, 0) + v
        for k, v in r.seconds.items():
            part_seconds[k] = part_seconds.get(k, 0.0) + v
        done = summary.shards_skipped + summary.shards_run
        say("rollouts", done, len(shards), f"{r.shard.stem} (level {r.shard.level})")

    try:
        if executor == "ray":
            run_ray(spec, root, todo, workers, on_done, address)
        else:
            run_local(spec, root, todo, workers, on_done)
    except CheckpointError as err:
        raise BuildError(f"{err}; nothing of the dataset was deleted") from None
    summary.stage_seconds["rollouts"] = time.perf_counter() - t0
    summary.stage_seconds.update({f"rollouts.{k}": v for k, v in part_seconds.items()})

    # 3. manifest, last of the data
    t0 = time.perf_counter()
    shard_entries = [e for s in shards for e in entries[s]]
    files = shard_entries + population_entries + kept
    files += [file_entry(root, s.record(root)) for s in shards]
    counts = _counts(root, files)
    summary.episodes, summary.agent_steps = counts["episodes"], counts["agent_steps"]
    summary.outcomes = counts["outcomes"]
    for e in files:
        kind = e["path"].split("/")[0]
        summary.bytes[kind] = summary.bytes.get(kind, 0) + e["bytes"]
    summary.stage_seconds["manifest"] = time.perf_counter() - t0
    run = {"shards": len(shards), "executor": executor, "workers": workers}
    timings, extra = dict(summary.stage_seconds), dict(run)
    if previous is not None:
        # the stage timings stay those of the build that wrote the dataset; each rerun's
        # are added after them
        timings = previous.get("timings") or timings
        extra = {k: v for k, v in (previous.get("extra") or {}).items() if k != "reruns"}
        reruns = list((previous.get("extra") or {}).get("reruns") or [])
        reruns.append(run | {"shards_run": summary.shards_run,
                             "shards_rebuilt": len(summary.shards_rebuilt),
                             "timings": dict(summary.stage_seconds)})  # fmt: skip
        extra["reruns"] = reruns
    write_manifest(
        root,
        spec.model_dump(mode="json"),
        spec.spec_hash(),
        files,
        {k: v for k, v in counts.items() if k != "outcomes"} | {"outcomes": counts["outcomes"]},
        timings,
        extra,
    )
    # 4. the dataset card (README.md), from the manifest and the tables it lists; a
    # README.md of the user's is left as it is, and the build goes on to the report
    from .card import is_card, write_card

    if (root / CARD).exists() and not is_card(root / CARD):
        note = f"card not written: {root / CARD} is not a pemn-datagen card (yours, left as it is)"
        summary.notes.append(f"{note}; move it away and run pemn-datagen card")
        log.warning(summary.notes[-1])
    else:
        try:
            write_card(root)
        except DatasetError as err:
            raise BuildError(f"{err}; the dataset itself is complete (manifest)") from None
    # 5. the report, after the manifest: a report that fails loses no data
    if report:
        from .report import render_report

        t1 = time.perf_counter()
        try:
            render_report(root, lambda d, n, what: say("report", d, n, what))
        except Exception as err:
            msg = f"the report failed ({err!r}); the dataset itself is complete (manifest)"
            raise BuildError(f"{root / 'report'}: {msg}") from err
        summary.stage_seconds["report"] = time.perf_counter() - t1
    return summary


_CLONE_SCORE = re.compile(r"^val-seed\d+-episodes\d+\.json$")  # rl.clone.fit_candidate's


def _population_entries(root: Path, job_dirs: list[Path], known: dict[str, dict]) -> list[dict]:
    """Manifest entries of the planned population jobs' files and the warm-start caches of
    their levels (a job of another spec or recipe left in population/ is not part of the
    dataset). Each file is vouched for by the previous manifest of this spec (its entry,
    checked), or else by its directory's own record (a job's ``job.json``, a clone's
    ``bc.json``: the size and sha256 of every file written before it), checked; the record
    itself and a clone's validation scores (JSON read as data) are hashed now. A file that
    neither vouches for (damaged, planted, or of a job that records no hashes) is refused,
    never hashed into the new manifest."""
    from ..rl.checkpoints import read_record

    levels = {d.parent for d in job_dirs}
    dirs = list(job_dirs) + [b for lv in levels for b in lv.glob("bc-*") if b.is_dir()]
    out = []
    for d in dirs:
        if is_temp(d):
            continue
        clone = d.name.startswith("bc-")
        record_file = d / ("bc.json" if clone else "job.json")
        record = read_record(record_file)
        retrain = f"remove its job directory {d} to retrain it. Nothing was deleted"
        for p in sorted(q for q in d.rglob("*") if q.is_file()):
            old = known.get(p.relative_to(root).as_posix())
            if old is not None:  # the previous manifest vouches for its bytes
                if (why := entry_mismatch(root, old)) is not None:
                    raise BuildError(f"{root}/{why} (damaged or replaced); {retrain}")
                out.append(old)
                continue
            try:
                e = file_entry(root, p)
            except DatasetError as err:
                raise BuildError(f"{err}; {retrain}") from None
            name = p.relative_to(d).as_posix()
            if p == record_file or (clone and _CLONE_SCORE.match(name)):
                out.append(e)
                continue
            if record is None:
                raise BuildError(
                    f"{p}: no record of its bytes (no manifest of this spec lists it, and "
                    f"{record_file.name} records no file hashes); {retrain}"
                )
            want = record.get(name)
            if want is None:
                raise BuildError(
                    f"{p}: not a file of the job ({record_file.name} does not list it; planted "
                    f"or left by another program): remove it, or {retrain}"
                )
            if (e["bytes"], e["sha256"]) != (want.get("bytes"), want.get("sha256")):
                raise BuildError(
                    f"{p}: altered: its size or sha256 differs from {record_file.name} (damaged "
                    f"or replaced); {retrain}"
                )
            out.append(e)
    return out


def _counts(root: Path, entries: list[dict]) -> dict:
    """Episode, agent-step and outcome totals read back from the tables the manifest's
    ``entries`` list."""
    from ..data.manifest import table_counts, table_files

    return table_counts(table_files(root, entries, "agents"), table_files(root, entries, "steps"))


_LEVEL_PATH = re.compile(r"^[a-z]+/level[-=](?P<level>\d+)/")  # steps/level-1/, shards/level=1/


def entry_level(rel: str) -> int | None:
    """The level a manifest path belongs to (``steps/level-1/...``, ``population/level=1/...``,
    ``shards/level=1/...``); None for a path of no level."""
    m = _LEVEL_PATH.match(rel)
    return None if m is None else int(m["level"])


def _other_levels(
    root: Path, spec: Spec, levels: list[int] | None, known: dict[str, dict]
) -> list[dict]:
    """The previous manifest's entries of the spec's levels that a ``--level`` build does not
    rebuild, each file checked against its entry: they stay in the new manifest. A file no
    longer as listed is refused (the manifest must neither vouch for it nor drop it)."""
    if not levels:
        return []
    others = {lv.level for lv in spec.levels} - set(levels)
    kept = [e for rel, e in sorted(known.items()) if entry_level(rel) in others]
    bad = [(entry_level(e["path"]), why) for e in kept if (why := entry_mismatch(root, e))]
    if bad:
        lv, why = bad[0]
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        raise BuildError(
            f"{root}/{why}{more}: level {lv} is not rebuilt by this --level build; rebuild it "
            f"with --level {lv} or without --level. Nothing was changed"
        )
    return kept


def summary_rows(summary: BuildSummary) -> list[tuple[str, str]]:
    agents = max(sum(summary.outcomes.values()), 1)
    rows = [
        ("episodes", f"{summary.episodes:,}"),
        ("agent-steps", f"{summary.agent_steps:,}"),
        ("shards run / reused", f"{summary.shards_run} / {summary.shards_skipped}"),
    ]
    if summary.shards_rebuilt:
        rows.append(("shards rebuilt (damaged)", f"{len(summary.shards_rebuilt)}"))
    for k in OUTCOMES:
        rows.append((f"outcome {k}", f"{summary.outcomes.get(k, 0) / agents:.3f}"))
    for k, v in sorted(summary.bytes.items()):
        rows.append((f"bytes {k}", f"{v / 2**20:,.1f} MiB"))
    for k, v in summary.stage_seconds.items():
        rows.append((f"time {stage_label(k)}", f"{v:,.1f} s"))
    rows += [("note", n) for n in summary.notes]
    return rows
