"""The paper's Table 1: each method driving the ego against each traffic on held-out maps,
with success (Wilson interval), safety and efficiency; CSV and Markdown output."""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import Spec
from ..io import atomic_output, atomic_write_text
from ..rl.ppo import Policy
from ..scenario import RoadMap
from ..sim import codes
from ..sim.engine import NarrowRoadEngine
from ..sim.rollout import held_out_maps
from ..stats import wilson
from .traffic import (
    BASELINES,
    PAPER_LEVELS,
    EgoError,
    MixedDriver,
    Traffic,
    _check_compatible,
    _check_root,
    _first_of_end,
    load_traffic,
    population_spec,
)
from .train import load_ego

CSV_COLUMNS = (
    "level", "traffic", "method", "episodes", "success", "success_lo", "success_hi", "safety",
    "efficiency", "collision", "offroad", "deadlock", "timeout", "ego_minutes", "seed",
    "method_checkpoint", "traffic_checkpoint",
)  # fmt: skip


# ---------------------------------------------------------------------------- evaluation
@dataclass
class CellResult:
    """Ego outcome counts of one (level, traffic, method) cell."""

    episodes: int
    counts: dict[str, int]  # goal, collision, offroad, deadlock, timeout
    ego_seconds: float  # summed time the ego was on the road (entry to outcome) [s]

    def row(self) -> dict[str, float | int]:
        n = self.episodes
        goal = self.counts["goal"]
        lo, hi = wilson(goal, n)
        minutes = self.ego_seconds / 60.0
        return {
            "episodes": n,
            "success": goal / n,
            "success_lo": lo,
            "success_hi": hi,
            "safety": 1.0 - self.counts["collision"] / n,
            "efficiency": (goal - (n - goal)) / minutes if minutes > 0 else math.nan,
            **{k: self.counts[k] / n for k in ("collision", "offroad", "deadlock", "timeout")},
            "ego_minutes": minutes,
        }


def run_cell(
    spec: Spec,
    level: int,
    maps: Sequence[RoadMap],
    ego_policy: Policy,
    traffic: Traffic,
    threads: int | None = 1,
) -> CellResult:
    """One episode per map, all in one engine: the ego car (the first car of the left end in
    even episodes, of the right end in odd ones) driven by ``ego_policy``, every other car
    by the traffic. Steps until every ego's episode has ended."""
    E = len(maps)
    eng = NarrowRoadEngine(spec, level, E, autoreset=False, threads=threads)
    eng.reset(maps=list(maps))
    envs = np.arange(E)
    ego_car = np.array([_first_of_end(eng, e, left=e % 2 == 0) for e in range(E)])
    ego = np.zeros((E, eng.num_agents), np.bool_)
    ego[envs, ego_car] = True
    eng.alpha[...] = traffic.alpha
    eng.alpha[ego] = 1.0  # unused: no method's ego takes a personality input
    who = np.where(ego, 0, 1)
    driver = MixedDriver([ego_policy, traffic.policy], who)
    while True:
        st = eng.status[envs, ego_car]
        if not ((st == codes.IN_PLAY) | (st == codes.PENDING)).any():
            break
        driver.who = np.where(eng.status == codes.IN_PLAY, who, -1)  # only moving cars act
        eng.step(driver(eng))
    st = eng.status[envs, ego_car]
    counts = {codes.OUTCOME_NAMES[c]: int((st == c).sum()) for c in codes.ENDED}
    on_road = eng.outcome_step[envs, ego_car] - eng.start_step[envs, ego_car]
    seconds = float(np.clip(on_road, 0, None).sum()) * spec.engine.dt_s
    return CellResult(E, counts, seconds)


def ego_table(
    root: str | os.PathLike[str],
    spec: Spec | None = None,
    levels: Sequence[int] = PAPER_LEVELS,
    episodes: int = 200,
    seed: int = 0,
    mode: str = "replay",
    budget: int | None = None,
    train_seed: int = 0,
    max_logs: int | None = 2048,
    threads: int | None = 1,
    progress: Callable[[int, int, str], None] | None = None,
) -> list[dict]:
    """The paper's Table 1 on the dataset at ``root``: one row per (level, traffic, method)
    cell with the columns of :data:`CSV_COLUMNS` (see the module docstring).

    ``episodes`` held-out maps per level (test split, drawn with ``seed``), the same for
    every cell; ``ours`` is the ego job of ``mode``, ``budget`` and ``train_seed`` (see
    :func:`train_ego`). Every checkpoint is looked up before any episode runs, so a missing
    one fails at once (:class:`EgoError`, naming its path)."""
    if episodes < 1:
        raise EgoError(f"episodes: need at least 1, got {episodes}")
    root = _check_root(Path(root))
    pop = population_spec(root, spec)
    spec = spec or pop
    for lv in levels:
        _check_compatible(spec, pop, lv)
    algos = pop.training.algorithms
    if "pemn" not in algos:
        raise EgoError(f"{root}: the dataset has no PeMN population to draw traffic from")
    baselines = [a for a in BASELINES if a in algos]
    kinds: list[float | str] = [*pop.personality.alphas, *baselines]
    plan = []
    for lv in levels:
        traffic = load_traffic(root, pop, lv, kinds)
        methods = [(t.name, t.policy, t.checkpoint) for t in load_traffic(root, pop, lv, baselines)]
        ours, d = load_ego(root, spec, lv, mode, budget, train_seed, max_logs)
        methods.append(("ours", ours, d.name))
        plan.append((lv, traffic, methods))
    total = sum(len(t) * len(m) for _, t, m in plan)
    rows: list[dict] = []
    for lv, traffic, methods in plan:
        maps = held_out_maps(spec, lv, episodes, seed=seed, split="test")
        for name, pol, ckpt in methods:
            for tr in traffic:
                res = run_cell(spec, lv, maps, pol, tr, threads)
                rows.append({"level": lv, "traffic": tr.name, "method": name, **res.row(),
                             "seed": seed, "method_checkpoint": ckpt,
                             "traffic_checkpoint": tr.checkpoint})  # fmt: skip
                if progress:
                    progress(len(rows), total, f"level {lv} {name} vs {tr.name}")
    return rows


# ---------------------------------------------------------------------------- output
METRICS = {
    "success": "success rate of the ego (reached its goal)",
    "safety": "safety of the ego (1 - collision rate)",
    "efficiency": "efficiency of the ego: (N_success - N_failure) / T, T the ego's summed "
    "driving time [min]",
}


def _is_personality(traffic: str) -> bool:
    return traffic not in BASELINES


def markdown(rows: Sequence[dict], metric: str = "success") -> str:
    """One Markdown table per level: rows the ego's method, columns the background traffic
    (the personalities, their mean, then the baselines)."""
    if metric not in METRICS:
        raise EgoError(f"metric: unknown metric {metric!r}; use one of {', '.join(METRICS)}")
    out = []
    for lv in sorted({r["level"] for r in rows}):
        sub = [r for r in rows if r["level"] == lv]
        traffic = list(dict.fromkeys(r["traffic"] for r in sub))
        pers = [t for t in traffic if _is_personality(t)]
        base = [t for t in traffic if not _is_personality(t)]
        cols = [*pers, "mean", *base]
        n = sorted({r["episodes"] for r in sub})
        per_cell = "/".join(map(str, n))
        out.append(f"Level {lv}: {METRICS[metric]}; {per_cell} held-out episodes per cell; "
                   "columns: background traffic (mean: over the personalities)\n")  # fmt: skip
        out.append("| method | " + " | ".join(cols) + " |")
        out.append("|---|" + "---:|" * len(cols))
        for m in dict.fromkeys(r["method"] for r in sub):
            cell = {r["traffic"]: r[metric] for r in sub if r["method"] == m}
            vals = [cell.get(t, math.nan) for t in pers]
            mean = float(np.mean(vals)) if vals else math.nan
            line = [*(f"{cell.get(t, math.nan):.2f}" for t in pers), f"{mean:.2f}",
                    *(f"{cell.get(t, math.nan):.2f}" for t in base)]  # fmt: skip
            out.append(f"| {m} | " + " | ".join(line) + " |")
        out.append("")
    return "\n".join(out)


def table_markdown(rows: Sequence[dict]) -> str:
    """The success, safety and efficiency tables of every level."""
    head = (
        "# Ego policy against background traffic of diverse personalities (Table 1 protocol)\n\n"
        "Rows: the policy driving the ego car (ippo / mappo / mfpo: the baseline's self-play "
        "checkpoint; ours: the ego trained against the PeMN traffic). Columns: the background "
        "car (a personality alpha: the PeMN policy of the pair (alpha, alpha); a baseline: its "
        "checkpoint). The ego enters from the left in even episodes, from the right in odd "
        "ones. Failure: any outcome but the goal (collision, off road, deadlock, timeout); T: "
        "the ego's summed time on the road, from its entry to its outcome, in minutes.\n"
    )
    parts = [head]
    for metric in METRICS:
        parts.append(f"## {metric}\n")
        parts.append(markdown(rows, metric))
    return "\n".join(parts)


def write_table(rows: Sequence[dict], path: str | os.PathLike[str]) -> tuple[Path, Path]:
    """The rows as CSV at ``path`` (columns :data:`CSV_COLUMNS`) and Markdown beside it
    (same name, ``.md``); each written to a temp name and renamed. Returns both paths."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    md = path.with_suffix(".md")
    with atomic_output(path) as tmp, tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(CSV_COLUMNS), extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    atomic_write_text(md, table_markdown(rows))
    return path, md
