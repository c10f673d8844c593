"""Table 1 as a controlled comparison: every ego at the same budget and warm start, over
several training seeds, and the ablation that varies only the traffic an ego trains against.

A *run* is one ego policy to evaluate, of one level and one training seed ``s``:

- ``ippo`` / ``mappo`` / ``mfpo`` (mode ``self-play``): the population's baseline job,
  trained by self-play with ``training.seed`` s and ``budget`` agent-steps (the
  population's own checkpoint when those are the dataset's seed and baseline budget);
- ``ours`` and the ablation ``ego-<traffic>`` (mode ``replay`` or ``reactive``): the ego
  learner of :mod:`.train` trained against one training traffic
  (``traffic.train_traffic_names``): ``grid`` (ours: every personality pair), one
  personality (``0.4``: the pair (0.4, 0.4) only), ``rule`` (the rule driver over the
  grid) or a baseline's self-play traffic; ``budget`` ego agent-steps with
  ``training.seed`` s. Replay mode draws the same number of recorded episodes
  (``max_logs``) from every traffic, so that only their diversity differs;
- ``clone`` (mode ``warm-start``): the control, that warm start untrained (what training
  added to it).

Every run of seed s starts from the same warm start, the level's plain rule-driver clone
of ``training.seed`` s, and trains for the same number of agent-steps (the ego's own
transitions; self-play counts every car's, all of which train the one shared policy).
The self-play baselines keep the population's recipe, its anchor to the rule driver
included (``training.bc_anchor``); the egos have no anchor: they are there to adapt to
their traffic.

Evaluation: every run drives the ego against every evaluation partner, in groups
(``traffic.EVAL_GROUPS``): the training traffic ``grid`` (each personality of the grid) and
``baselines`` (each baseline: the dataset's own checkpoints, as in :func:`.table.run_cell`),
and the held-out partners that no run trained against (``traffic.HELD_OUT``: the base off
the grid, mixed personalities, perturbed rule drivers, an erratic driver, on request the
population of another seed; the study checks that none is among any run's training
partners, :func:`check_held_out`). ``episodes`` held-out test maps per cell and training
seed, seed i on its own maps (the same maps for every run of seed i). A row of the table
pools a cell's seeds: its success is the mean over seeds (the pooled rate),
``success_lo`` / ``success_hi`` the Wilson interval of the pooled episodes,
``success_seed_lo`` / ``success_seed_hi`` the t interval over the seeds' success rates
(the training noise included).

A harder evaluation (``eval_set``, :func:`evaluation_spec`): ``PATH=VALUE`` overrides of the
evaluated levels' scenario (``levels[i].road``, ``.obstacles``, ``.spawn``,
``.horizon_steps``; e.g. ``levels[0].obstacles.free_width_m=[2.8, 2.9]``), applied to the
evaluation's maps and engine only: every run trains on the dataset's levels as without
them (the same jobs, the same keys), and each row's ``evaluation`` column and the record's
``evaluation`` field say which evaluation it is (:func:`evaluation_name`).

Training and evaluation run as tasks on ``jobs`` worker processes, one thread each; every
trained job is cached by its key, so a rerun only evaluates.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import Spec, SpecError, apply_overrides, override_path, parse_spec
from ..rl.workers import map_calls, process_pool
from ..stats import t_interval, wilson
from .table import SELF_PLAY, WARM_START, CellResult, comparisons, run_cell
from .traffic import (
    BASELINES,
    DEFAULT_HELD_OUT,
    GRID,
    HELD_OUT,
    HELD_OUT_SEED,
    MODES,
    PAPER_LEVELS,
    EgoError,
    Traffic,
    _check_compatible,
    _check_root,
    _rule_id,
    check_train_traffic,
    held_out_population_jobs,
    held_out_population_spec,
    held_out_traffic,
    load_traffic,
    partner_id,
    population_spec,
    reactive_traffic,
    recorded_partner_ids,
    traffic_filter,
    train_traffic_names,
)
from .train import train_ego, train_episodes, warm_start_policy

SEEDS = (0, 1, 2)
EPISODES = 100  # held-out episodes per cell and training seed
MIDDLE = "0.4"  # the single personality of the ablation: the grid's middle pair


@dataclass(frozen=True)
class Run:
    """One policy to evaluate: a level's self-play baseline or ego, of one training seed."""

    level: int
    mode: str  # "self-play", "replay", "reactive" or "warm-start"
    traffic: str  # what it trained against: "self-play", "none", or a training traffic name
    seed: int
    algo: str = "mappo"  # self-play: the baseline; an ego is saved as a mappo policy

    @property
    def method(self) -> str:
        if self.mode == SELF_PLAY:
            return self.algo
        if self.mode == WARM_START:
            return "clone"
        return "ours" if self.traffic == GRID else f"ego-{self.traffic}"


def seed_spec(spec: Spec, seed: int, budget: int) -> Spec:
    """``spec`` with ``training.seed`` ``seed`` and the baselines' budget ``budget``: the
    settings every run of that seed trains with (its clone, its PPO)."""
    tr = spec.training
    update: dict = {"seed": seed}
    if budget != (tr.baseline_budget_agent_steps or tr.budget_agent_steps):
        update["baseline_budget_agent_steps"] = budget  # else as it is: the same job keys
    return spec.model_copy(update={"training": tr.model_copy(update=update)})


EVAL_SET = "--eval-set"  # where an evaluation override's problem is reported
EVAL_FIELDS = ("road", "obstacles", "spawn", "horizon_steps")  # of a level: its scenario
ORDINARY = "ordinary"  # the evaluation on the dataset's own levels


def evaluation_spec(spec: Spec, overrides: Sequence[str], levels: Sequence[int] = ()) -> Spec:
    """``spec`` with the evaluation's overrides (``PATH=VALUE``, as ``--set`` writes them)
    applied: each must change the scenario of a level (``levels[i].`` followed by one of
    :data:`EVAL_FIELDS`), of one of ``levels`` when given (the levels evaluated); the
    engine, rewards and training stay the dataset's, so that its policies drive as they
    trained. :class:`~pemn_datagen.config.SpecError` with each problem's dotted path."""
    if not overrides:
        return spec
    problems = []
    for item in overrides:
        path = item.partition("=")[0].strip()
        parts = override_path(path)
        if parts is None:
            continue  # apply_overrides says what is wrong with it
        if (len(parts) < 3 or parts[0] != "levels" or not isinstance(parts[1], int)
                or parts[2] not in EVAL_FIELDS):  # fmt: skip
            problems.append((path, "an evaluation changes only a level's scenario: "
                             f"levels[i].{{{','.join(EVAL_FIELDS)}}}"))  # fmt: skip
        elif levels and parts[1] < len(spec.levels):
            lv = spec.levels[parts[1]].level
            if lv not in levels:
                driven = ", ".join(map(str, levels))
                problems.append((path, f"levels[{parts[1]}] is level {lv}, which this "
                                 f"evaluation does not drive (levels {driven})"))  # fmt: skip
    if problems:
        raise SpecError(EVAL_SET, problems)
    return parse_spec(apply_overrides(spec.model_dump(mode="json"), list(overrides), EVAL_SET),
                      EVAL_SET)  # fmt: skip


def evaluation_name(overrides: Sequence[str]) -> str:
    """Which evaluation a table is: ``ordinary`` (the dataset's levels), else ``eval-set``
    and its overrides (``eval-set levels[0].obstacles.free_width_m=[2.8, 2.9]``)."""
    if not overrides:
        return ORDINARY
    return "eval-set " + "; ".join(o.strip() for o in overrides)


def evaluation_maps(
    spec: Spec,
    level: int,
    episodes: int,
    seed: int,
    index: int,
    overrides: Sequence[str] = (),
) -> list:
    """The held-out test maps of the training seed of ``index`` (its own ``episodes``), drawn
    from ``level`` of :func:`evaluation_spec`."""
    from ..sim.rollout import held_out_maps

    ev = evaluation_spec(spec, overrides)
    maps = held_out_maps(ev, level, episodes * (index + 1), seed=seed, split="test")
    return maps[episodes * index :]


def study_runs(
    spec: Spec,
    levels: Sequence[int],
    modes: Sequence[str] = MODES,
    traffics: Sequence[str] | None = None,
    seeds: Sequence[int] = SEEDS,
) -> list[Run]:
    """Every run of the study: per level and seed the self-play baselines of the
    population, the warm start untrained (when there is one, ``training.warm_start``
    ``rule_bc``), then the egos of each mode and training traffic (default: ``grid``, the
    middle personality, ``rule`` if the dataset recorded it, and each baseline)."""
    baselines = [b for b in BASELINES if b in spec.training.algorithms]
    if traffics is None:
        middle = [MIDDLE] if MIDDLE in train_traffic_names(spec) else []
        rule = ["rule"] if spec.generation.rule else []  # replay needs its recorded episodes
        traffics = [GRID, *middle, *rule, *baselines]
    for t in traffics:
        check_train_traffic(spec, t)
    for m in modes:
        if m not in MODES:
            raise EgoError(f"mode: unknown mode {m!r}; use {' or '.join(MODES)}")
    runs = []
    for lv in levels:
        for s in seeds:
            runs += [Run(lv, SELF_PLAY, SELF_PLAY, s, b) for b in baselines]
            if spec.training.warm_start == "rule_bc":
                runs.append(Run(lv, WARM_START, "none", s))
            runs += [Run(lv, m, t, s) for m in modes for t in traffics]
    return runs


# ---------------------------------------------------------------------------- tasks
def _train_self_play(spec_dict: dict, root: str, level: int, algos: list[str]) -> dict[str, str]:
    """The self-play baselines of a level for a seed spec (its clone first): algo -> dir."""
    from ..rl.jobs import baseline_job
    from ..rl.population import train_population

    spec = Spec.model_validate(spec_dict)
    jobs = [baseline_job(spec, level, a) for a in algos]
    dirs = train_population(spec, Path(root), jobs)
    return {j.algo: str(dirs[f"level{level}/{j.name}"]) for j in jobs}


def _train_held_out_population(spec_dict: dict, root: str, level: int) -> list[str]:
    """The ``other-seed`` population of a level (``spec_dict``: its spec): its job dirs."""
    from ..rl.population import train_population

    spec = Spec.model_validate(spec_dict)
    dirs = train_population(spec, Path(root), held_out_population_jobs(spec, level))
    return [str(d) for d in dirs.values()]


def _train_ego(spec_dict: dict, root: str, run: Run, budget: int, max_logs: int) -> str:
    spec = Spec.model_validate(spec_dict)
    d = train_ego(root, spec, run.level, run.mode, budget, run.seed, None, max_logs,
                  traffic=run.traffic)  # fmt: skip
    return str(d)


def _evaluate(
    spec_dict: dict,
    root: str,
    level: int,
    run_dir: str | None,
    episodes: int,
    seed: int,
    index: int,
    held_out: Sequence[str] = DEFAULT_HELD_OUT,
    eval_set: Sequence[str] = (),
) -> list[tuple[str, str, str, dict[str, int], float]]:
    """One run (its job directory; None: the warm start of ``spec``'s seed) against every
    evaluation partner on the maps of its seed's index (:func:`evaluation_maps`, driven on
    :func:`evaluation_spec`): (group, traffic, traffic checkpoint, outcome counts, ego
    seconds) per partner."""
    from ..rl.checkpoints import load_policy

    spec, root = Spec.model_validate(spec_dict), Path(root)
    maps = evaluation_maps(spec, level, episodes, seed, index, eval_set)
    policy = load_policy(run_dir) if run_dir else warm_start_policy(root, spec, level)[0]
    ev = evaluation_spec(spec, eval_set)
    out = []
    for group, tr in eval_partners(root, level, held_out):
        res = run_cell(ev, level, maps, policy, tr, 1)
        out.append((group, tr.name, tr.checkpoint, res.counts, res.ego_seconds))
    return out


def eval_partners(
    root: str | os.PathLike[str], level: int, held_out: Sequence[str] = DEFAULT_HELD_OUT
) -> list[tuple[str, Traffic]]:
    """Every evaluation partner of ``level`` as (group, :class:`~.traffic.Traffic`): the
    grid's personalities (``grid``), the baselines (``baselines``), then the held-out
    groups asked for."""
    pop = population_spec(root)
    base = [b for b in BASELINES if b in pop.training.algorithms]
    out = [("grid" if tr.name not in BASELINES else "baselines", tr)
           for tr in load_traffic(root, pop, level, [*pop.personality.alphas, *base])]  # fmt: skip
    return out + held_out_traffic(root, pop, level, held_out)


def training_partner_ids(
    root: str | os.PathLike[str], pop: Spec, run: Run, run_dir: str | os.PathLike[str]
) -> set[str]:
    """The :func:`~.traffic.partner_id` of every partner that ``run`` (its job directory
    ``run_dir``) met in training: the plain rule driver its warm start imitated (every run
    starts from that clone), and then a self-play baseline itself (its own checkpoint), a
    reactive ego the policies of its traffic, a replay ego every car of its traffic's
    recorded train-split episodes."""
    from ..sim.rule import RuleDriver

    ids = {_rule_id(RuleDriver(), "")}  # the plain clone's teacher (personality 0: no alpha)
    if run.mode == SELF_PLAY:
        ids.add(Path(run_dir).name)
    elif run.mode == "reactive":
        ids |= {partner_id(t) for t in reactive_traffic(root, pop, run.level, run.traffic)}
    elif run.mode == "replay":
        ids |= recorded_partner_ids(root, pop, run.level, run.traffic)
    return ids


def check_held_out(
    root: str | os.PathLike[str],
    pop: Spec,
    runs: Sequence[Run],
    dirs: dict[Run, str],
    held_out: Sequence[str] = DEFAULT_HELD_OUT,
) -> dict[int, dict[str, list[str]]]:
    """:class:`EgoError` if a held-out partner is among the training partners of any run
    (:func:`training_partner_ids`); else, per level, each held-out group's partner ids."""
    out: dict[int, dict[str, list[str]]] = {}
    for lv in sorted({r.level for r in runs}):
        seen: dict[str, str] = {}
        for r in runs:
            if r.level == lv:
                for pid in training_partner_ids(root, pop, r, dirs[r]):
                    seen.setdefault(pid, f"{r.method} ({r.mode}) seed {r.seed}")
        groups: dict[str, list[str]] = {}
        for group, tr in held_out_traffic(root, pop, lv, held_out):
            pid = partner_id(tr)
            if pid in seen:
                raise EgoError(f"held-out partner {tr.name!r} ({group}) of level {lv} is a "
                               f"training partner of {seen[pid]}: {pid}")  # fmt: skip
            groups.setdefault(group, []).append(pid)
        out[lv] = groups
    return out


# ---------------------------------------------------------------------------- the study
def ego_study(
    root: str | os.PathLike[str],
    spec: Spec | None = None,
    levels: Sequence[int] = PAPER_LEVELS,
    modes: Sequence[str] = MODES,
    traffics: Sequence[str] | None = None,
    seeds: Sequence[int] = SEEDS,
    budget: int | None = None,
    episodes: int = EPISODES,
    max_logs: int | None = None,
    eval_seed: int = 0,
    jobs: int = 2,
    progress: Callable[[str], None] | None = None,
    held_out: Sequence[str] = DEFAULT_HELD_OUT,
    eval_set: Sequence[str] = (),
) -> tuple[list[dict], dict]:
    """Train every run of the study that is not trained yet (see the module docstring),
    evaluate them all, and return the table rows (one per level, method, mode and
    evaluation traffic, seeds pooled) and a record of the study (budget, warm start,
    seeds, logs, seconds per stage).

    ``budget``: agent-steps of every run (default: the population's baseline budget, so that
    the seed-0 baselines are the dataset's own); ``max_logs``: recorded episodes an ego
    replays (default: the fewest that any training traffic has, so that each has as many);
    ``held_out``: the held-out partner groups to evaluate against besides the training
    traffic (``traffic.HELD_OUT``; none: Table 1's partners only; ``other-seed`` trains a
    population of seed ``traffic.HELD_OUT_SEED`` first, reused when finished); ``eval_set``:
    the overrides of a harder evaluation (:func:`evaluation_spec`; the runs are the same)."""
    if episodes < 1:
        raise EgoError(f"episodes: need at least 1, got {episodes}")
    if not seeds:
        raise EgoError("seeds: need at least one training seed")
    for g in held_out:
        if g not in HELD_OUT:
            raise EgoError(f"held-out: unknown partner group {g!r}; use {', '.join(HELD_OUT)}")
    root = _check_root(Path(root))
    pop = population_spec(root, spec)
    spec = spec or pop
    for lv in levels:
        _check_compatible(spec, pop, lv)
    eval_set = [o.strip() for o in eval_set]
    evaluation_spec(spec, eval_set, levels)  # a bad override fails before any training
    if "pemn" not in pop.training.algorithms:
        raise EgoError(f"{root}: the dataset has no PeMN population to draw traffic from")
    from ..rl.jobs import baseline_job

    budget = budget or baseline_job(pop, levels[0], "ippo").budget
    if "other-seed" in held_out and HELD_OUT_SEED in {*seeds, pop.training.seed}:
        raise EgoError(f"seeds: {HELD_OUT_SEED} is the held-out population's training seed; "
                       "train the study on others")  # fmt: skip
    runs = study_runs(pop, levels, modes, traffics, seeds)
    if max_logs is None:
        replayed = sorted({r.traffic for r in runs if r.mode == "replay"})
        max_logs = _fewest_logs(root, levels, replayed)
    say = progress or (lambda text: None)

    def report(names: list[str], what: str) -> Callable[[int, object], None]:
        done = [0]  # map_calls' on_done: "<name>: <what> (k/n)" as each call ends

        def on_done(i: int, _result: object) -> None:
            done[0] += 1
            say(f"{names[i]}: {what} ({done[0]}/{len(names)})")

        return on_done

    def name(r: Run) -> str:
        return f"level {r.level} {r.method} ({r.mode}) seed {r.seed}"

    t0 = time.perf_counter()
    dirs: dict[Run, str] = {}
    with ExitStack() as stack:
        pool = stack.enter_context(process_pool(jobs, 1)) if jobs > 1 else None
        # 1. self-play baselines, one task per (level, seed): their clone, then each baseline
        groups: dict[tuple[int, int], list[Run]] = {}
        for r in runs:
            if r.mode == SELF_PLAY:
                groups.setdefault((r.level, r.seed), []).append(r)
        keys = list(groups)
        calls = [(seed_spec(spec, s, budget).model_dump(mode="json"), str(root), lv,
                  [r.algo for r in groups[(lv, s)]]) for lv, s in keys]  # fmt: skip
        names = [f"self-play level {lv} seed {sd}" for lv, sd in keys]
        got = map_calls(pool, _train_self_play, calls, report(names, "trained"))
        for key, res in zip(keys, got, strict=True):
            for r in groups[key]:
                dirs[r] = res[r.algo]
        t_self = time.perf_counter() - t0
        pop_dirs: list[list[str]] = []
        # the held-out population of another seed, one task per level (nothing else needs it)
        if "other-seed" in held_out:
            calls = [(held_out_population_spec(pop).model_dump(mode="json"), str(root), lv)
                     for lv in levels]  # fmt: skip
            names = [f"held-out population level {lv} seed {HELD_OUT_SEED}" for lv in levels]
            pop_dirs = map_calls(pool, _train_held_out_population, calls,
                                 report(names, "trained"))  # fmt: skip
        t_pop = time.perf_counter() - t0 - t_self
        # 2. the egos (their warm start, the same clone of the seed, is fitted by now)
        egos = [r for r in runs if r.mode in MODES]
        calls = [(seed_spec(spec, r.seed, budget).model_dump(mode="json"), str(root), r,
                  budget, max_logs) for r in egos]  # fmt: skip
        got = map_calls(pool, _train_ego, calls, report([name(r) for r in egos], "trained"))
        dirs.update(zip(egos, got, strict=True))
        for r in runs:  # the warm start: its clone (fitted with the self-play baselines)
            if r.mode == WARM_START:
                dirs[r] = str(warm_start_policy(root, seed_spec(spec, r.seed, budget), r.level)[1])
        t_ego = time.perf_counter() - t0 - t_self - t_pop
        # 3. every run against every evaluation partner, once no held-out one is found
        # among the runs' training partners
        held_ids = check_held_out(root, pop, runs, dirs, held_out)
        index = {s: i for i, s in enumerate(seeds)}
        calls = [(seed_spec(spec, r.seed, budget).model_dump(mode="json"), str(root), r.level,
                  None if r.mode == WARM_START else dirs[r], episodes, eval_seed,
                  index[r.seed], list(held_out), eval_set) for r in runs]  # fmt: skip
        got = map_calls(pool, _evaluate, calls, report([name(r) for r in runs], "evaluated"))
    t_eval = time.perf_counter() - t0 - t_self - t_pop - t_ego
    cells: dict[tuple, list[tuple[Run, CellResult, str]]] = {}
    for r, res in zip(runs, got, strict=True):
        for group, name, ckpt, counts, seconds in res:
            cells.setdefault((r.level, r.method, r.mode, group, name), []).append(
                (r, CellResult(episodes, counts, seconds), ckpt)
            )
    evaluation = evaluation_name(eval_set)
    rows = [{**_row(key, parts, budget, dirs, eval_seed), "evaluation": evaluation}
            for key, parts in cells.items()]  # fmt: skip
    record = {
        "evaluation": {"name": evaluation, "overrides": eval_set},
        "levels": list(levels), "modes": list(modes), "seeds": list(seeds),
        "budget_agent_steps": budget, "max_logs": max_logs, "episodes_per_seed": episodes,
        "eval_seed": eval_seed, "jobs": jobs,
        "warm_start": f"the level's plain rule-driver clone of training.seed s "
                      f"(warm_start: {spec.training.warm_start})",
        "anchor": {"self-play": spec.training.bc_anchor, "ego": 0.0},
        "seconds": {"self_play": t_self, "held_out_population": t_pop, "egos": t_ego,
                    "eval": t_eval,
                    "total": time.perf_counter() - t0},
        "held_out": {str(lv): g for lv, g in held_ids.items()},
        "held_out_population": [str(Path(d).relative_to(root)) for ds in pop_dirs for d in ds],
        "comparisons": comparisons(rows),
        "runs": [{"level": r.level, "method": r.method, "mode": r.mode, "seed": r.seed,
                  "traffic": r.traffic,
                  "dir": str(Path(dirs[r]).relative_to(root))} for r in runs],
    }  # fmt: skip
    return rows, record


def _fewest_logs(root: Path, levels: Sequence[int], traffics: list[str]) -> int:
    """The fewest train-split episodes that any (level, training traffic) has."""
    import polars as pl

    fewest = None
    for lv in levels:
        for t in traffics:
            n = train_episodes(root, lv).filter(traffic_filter(t)).select(pl.len()).collect().item()
            if n == 0:
                raise EgoError(f"{root}: level {lv} has no recorded train-split episodes of "
                               f"traffic {t!r} to replay")  # fmt: skip
            fewest = n if fewest is None else min(fewest, n)
    return fewest or 1


def _row(key: tuple, parts: list, budget: int, dirs: dict, eval_seed: int) -> dict:
    level, method, mode, group, traffic = key
    n = sum(c.episodes for _, c, _ in parts)
    counts = {k: sum(c.counts[k] for _, c, _ in parts) for k in parts[0][1].counts}
    pooled = CellResult(n, counts, sum(c.ego_seconds for _, c, _ in parts)).row()
    per_seed = [c.counts["goal"] / c.episodes for _, c, _ in parts]
    lo, hi = wilson(counts["goal"], n)
    slo, shi = t_interval(per_seed)
    run = parts[0][0]
    return {
        "level": level, "traffic": traffic, "method": method, **pooled, "group": group,
        "success": float(np.mean(per_seed)), "success_lo": lo, "success_hi": hi,
        "seeds": len(parts), "budget_agent_steps": budget, "train_traffic": run.traffic,
        "mode": mode, "success_seed_lo": slo, "success_seed_hi": shi,
        "success_seed_sd": float(np.std(per_seed, ddof=1)) if len(parts) > 1 else math.nan,
        "success_by_seed": " ".join(repr(x) for x in per_seed),
        "seed": eval_seed, "train_seeds": " ".join(str(r.seed) for r, _, _ in parts),
        "method_checkpoint": " ".join(Path(dirs[r]).name for r, _, _ in parts),
        "traffic_checkpoint": parts[0][2],
    }  # fmt: skip
