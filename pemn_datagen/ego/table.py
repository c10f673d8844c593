"""The paper's Table 1: one ego policy driving against one background traffic on held-out
maps (a cell), with success (Wilson interval), safety and efficiency; the study's CSV and
Markdown output (:mod:`.study` runs the cells)."""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import Spec
from ..io import atomic_output, atomic_write_text
from ..rl.ppo import Policy
from ..scenario import RoadMap
from ..sim import codes
from ..sim.engine import NarrowRoadEngine
from ..sim.rule import RuleDriver
from ..stats import wilson
from .traffic import (
    BASELINES,
    HELD_OUT,
    MODES,
    EgoError,
    ErraticDriver,
    MixedDriver,
    Traffic,
    _first_of_end,
)

WARM_START = "warm-start"  # the study's control row: the warm start, not trained
SELF_PLAY = "self-play"  # the mode of the baselines' rows: trained by self-play

CSV_COLUMNS = (
    "level", "traffic", "method", "episodes", "success", "success_lo", "success_hi", "safety",
    "efficiency", "seeds", "budget_agent_steps", "train_traffic", "mode", "success_seed_lo",
    "success_seed_hi", "success_seed_sd", "success_by_seed", "collision", "offroad",
    "deadlock", "timeout", "ego_minutes", "seed", "train_seeds", "method_checkpoint",
    "traffic_checkpoint", "group", "evaluation",
)  # fmt: skip
"""A row per (level, method, mode, evaluation traffic), the training seeds pooled: see
:mod:`.study` for each column's meaning."""

# The paper's Table 1 (success of the ego driven by each method against each traffic):
# level -> method -> the six personalities 0.0 ... 1.0, then IPPO, MAPPO, MFPO traffic (the
# paper gives those for Ours only)
PAPER_TABLE1: dict[int, dict[str, list[float | None]]] = {
    1: {"ippo": [0.61, 0.43, 0.32, 0.36, 0.02, 0.98, None, None, None],
        "mappo": [0.99, 0.95, 0.57, 0.52, 0.33, 0.89, None, None, None],
        "mfpo": [0.01, 0.0, 0.48, 0.49, 0.92, 0.05, None, None, None],
        "ours": [0.85, 0.95, 0.80, 0.93, 0.92, 0.68, 0.58, 0.83, 0.97]},
    3: {"ippo": [0.01, 0.29, 0.36, 0.27, 0.29, 0.38, None, None, None],
        "mappo": [0.51, 0.59, 0.59, 0.57, 0.70, 0.15, None, None, None],
        "mfpo": [0.0, 0.04, 0.05, 0.05, 0.36, 0.21, None, None, None],
        "ours": [0.26, 0.6, 0.85, 0.76, 0.65, 0.60, 0.70, 0.42, 0.78]},
    6: {"ippo": [0.01, 0.32, 0.27, 0.02, 0.10, 0.03, None, None, None],
        "mappo": [0.06, 0.13, 0.16, 0.14, 0.28, 0.03, None, None, None],
        "mfpo": [0.39, 0.53, 0.52, 0.67, 0.57, 0.17, None, None, None],
        "ours": [0.48, 0.69, 0.70, 0.48, 0.35, 0.46, 0.49, 0.43, 0.44]},
}  # fmt: skip
PAPER_TRAFFIC = ("0.0", "0.2", "0.4", "0.6", "0.8", "1.0", "ippo", "mappo", "mfpo")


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
    by the traffic (a policy or a rule driver, each background car given the traffic's
    alpha, or an alpha drawn in its ``alpha_range`` from the maps' seeds, the same draw for
    every ego). Steps until every ego's episode has ended."""
    E = len(maps)
    eng = NarrowRoadEngine(spec, level, E, autoreset=False, threads=threads)
    eng.reset(maps=list(maps))
    envs = np.arange(E)
    ego_car = np.array([_first_of_end(eng, e, left=e % 2 == 0) for e in range(E)])
    ego = np.zeros((E, eng.num_agents), np.bool_)
    ego[envs, ego_car] = True
    eng.alpha[...] = traffic.alpha
    if traffic.alpha_range is not None:  # drawn from the maps' seeds: alike for every ego
        rng = np.random.default_rng([0xA1FA, *(int(m.seed) for m in maps)])
        eng.alpha[...] = rng.uniform(*traffic.alpha_range, size=eng.alpha.shape)
    eng.alpha[ego] = 1.0  # unused: no method's ego takes a personality input
    who = np.where(ego, 0, 1)
    rule = isinstance(traffic.policy, RuleDriver)
    if isinstance(traffic.policy, ErraticDriver):
        traffic.policy.reset()
    driver = MixedDriver([ego_policy] if rule else [ego_policy, traffic.policy], who)
    while True:
        st = eng.status[envs, ego_car]
        if not ((st == codes.IN_PLAY) | (st == codes.PENDING)).any():
            break
        moving = eng.status == codes.IN_PLAY  # only moving cars act
        driver.who = np.where(moving, who, -1)
        acts = driver(eng)
        if rule:
            bg = moving & ~ego
            acts[bg] = traffic.actions(eng, bg)
        eng.step(acts)
    st = eng.status[envs, ego_car]
    counts = {codes.OUTCOME_NAMES[c]: int((st == c).sum()) for c in codes.ENDED}
    on_road = eng.outcome_step[envs, ego_car] - eng.start_step[envs, ego_car]
    seconds = float(np.clip(on_road, 0, None).sum()) * spec.engine.dt_s
    return CellResult(E, counts, seconds)


# ---------------------------------------------------------------------------- output
METRICS = {
    "success": "success rate of the ego (reached its goal)",
    "safety": "safety of the ego (1 - collision rate)",
    "efficiency": "efficiency of the ego: (N_success - N_failure) / T, T the ego's summed "
    "driving time [min]",
}


def is_personality(traffic: str) -> bool:
    """An evaluation traffic of the personality grid ("0.2"), not a baseline's nor a
    held-out partner's ("base 0.5", "rule timid", ...)."""
    try:
        float(traffic)
    except ValueError:
        return False
    return True


def label(method: str, mode: str) -> str:
    """A table row's name: ``ours (replay)``, ``ego-0.4 (reactive)``, ``ippo (self-play)``."""
    return f"{method} ({mode})"


def seed_means(rows: Sequence[dict], metric: str = "success") -> list[float]:
    """Per training seed, the mean of ``metric`` over the personality traffic of ``rows``
    (one method and mode of one level); success per seed comes from ``success_by_seed``,
    the other metrics only pooled (one value)."""
    pers = [r for r in rows if is_personality(str(r["traffic"]))]
    if not pers:
        return []
    if metric != "success":
        return [float(np.mean([float(r[metric]) for r in pers]))]
    by_seed = np.array([[float(x) for x in str(r["success_by_seed"]).split()] for r in pers])
    return by_seed.mean(0).tolist()


def _fmt(x: float | None) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"


def _mean_cell(vals: list[float], difference: bool = False) -> str:
    """The mean of per-seed values with their t interval; ``difference``: of differences
    of rates (signed, in [-1, 1])."""
    from ..stats import t_interval

    if not vals:
        return "–"
    lo, hi = t_interval(vals, bounds=(-1.0, 1.0) if difference else (0.0, 1.0))
    f = "{:+.2f}" if difference else "{:.2f}"
    mean = f.format(float(np.mean(vals)))
    return mean if math.isnan(lo) else f"{mean} [{f.format(lo)}, {f.format(hi)}]"


def _paired(ours: list[dict] | None, rs: list[dict]) -> str:
    """Ours' success over the personalities minus ``rs``', seed by seed (the same warm start
    and held-out maps), with the t interval of the differences; "–" for ours itself, or
    when the two did not train on the same seeds."""
    if not ours or ours is rs or ours[0]["train_seeds"] != rs[0]["train_seeds"]:
        return "–"
    diff = np.subtract(seed_means(ours), seed_means(rs))
    return _mean_cell(diff.tolist(), difference=True)


def _groups(sub: Sequence[dict]) -> dict[tuple[str, str], list[dict]]:
    out: dict[tuple[str, str], list[dict]] = {}
    for r in sub:
        out.setdefault((str(r["method"]), str(r["mode"])), []).append(r)
    return out


@dataclass(frozen=True)
class TextTable:
    """One table of the study's output as text cells, for Markdown (:meth:`markdown`) and
    the HTML report alike; its first ``names`` columns are names, the rest numbers."""

    level: int
    caption: str
    headers: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    names: int = 1

    def markdown(self) -> str:
        align = "|" + "---|" * self.names + "---:|" * (len(self.headers) - self.names)
        lines = [f"{self.caption}\n", "| " + " | ".join(self.headers) + " |", align]
        lines += ["| " + " | ".join(r) + " |" for r in self.rows]
        return "\n".join([*lines, ""])


def table1_tables(rows: Sequence[dict], metric: str = "success") -> list[TextTable]:
    """Table 1 per level: rows the ego's method and mode, columns the evaluation traffic
    (the personalities, their mean over seeds with the t interval over seeds, then the
    baselines), and, for success, the paper's rows beside ours."""
    if metric not in METRICS:
        raise EgoError(f"metric: unknown metric {metric!r}; use one of {', '.join(METRICS)}")
    out = []
    for lv in sorted({int(r["level"]) for r in rows}):
        sub = [r for r in rows if int(r["level"]) == lv]
        traffic = list(dict.fromkeys(str(r["traffic"]) for r in sub))
        pers = [t for t in traffic if is_personality(t)]
        base = [t for t in traffic if t in BASELINES]
        eps = sorted({int(r["episodes"]) for r in sub})
        seeds = sorted({int(r["seeds"]) for r in sub})
        caption = (f"Level {lv}: {METRICS[metric]}; {'/'.join(map(str, eps))} held-out "
                   f"episodes per cell over {'/'.join(map(str, seeds))} training seeds; mean: "
                   "over the personalities, with the 95 % t interval over seeds")  # fmt: skip
        lines = []
        for (m, mode), rs in _groups(sub).items():
            cell = {str(r["traffic"]): float(r[metric]) for r in rs}
            lines.append((label(m, mode), *(_fmt(cell.get(t)) for t in pers),
                          _mean_cell(seed_means(rs, metric)),
                          *(_fmt(cell.get(t)) for t in base)))  # fmt: skip
        if metric == "success" and lv in PAPER_TABLE1:
            for m, vals in PAPER_TABLE1[lv].items():
                paper = dict(zip(PAPER_TRAFFIC, vals, strict=True))
                pv = [paper[t] for t in PAPER_TRAFFIC[:6]]
                mean = f"{np.mean(pv):.2f}"
                lines.append((f"paper: {m}", *(_fmt(paper.get(t)) for t in pers), mean,
                              *(_fmt(paper.get(t)) for t in base)))  # fmt: skip
        out.append(TextTable(lv, caption, ("method", *pers, "mean", *base), tuple(lines)))
    return out


def ablation_tables(rows: Sequence[dict]) -> list[TextTable]:
    """Per level and mode, every ego learner row (same learner, budget and warm start) by
    what it trained against, then the warm start untrained (the control: what training
    added): success over the personalities (mean over seeds, t interval), ours' success
    minus it seed by seed (:func:`_paired`), success over the baselines' traffic, safety
    and efficiency over the personalities."""
    out = []
    for lv in sorted({int(r["level"]) for r in rows}):
        groups = _groups([r for r in rows if int(r["level"]) == lv])  # in the study's order
        warm = groups.get(("clone", WARM_START))
        lines = []
        for mode in MODES:
            learners = [rs for (_, m), rs in groups.items() if m == mode]
            for rs in learners + ([warm] if learners and warm else []):
                base = [float(r["success"]) for r in rs if str(r["traffic"]) in BASELINES]
                lines.append((
                    "nothing: the warm start" if rs is warm else str(rs[0]["train_traffic"]),
                    mode, _mean_cell(seed_means(rs)), _paired(groups.get(("ours", mode)), rs),
                    _fmt(float(np.mean(base)) if base else None),
                    _fmt(seed_means(rs, "safety")[0]), _fmt(seed_means(rs, "efficiency")[0]),
                    str(rs[0]["seeds"]),
                ))  # fmt: skip
        if not lines:
            continue
        headers = ("trained against", "mode", "success (personalities)",
                   "ours minus it, paired by seed", "success (baselines)", "safety",
                   "efficiency", "seeds")  # fmt: skip
        out.append(TextTable(lv, f"Level {lv}", headers, tuple(lines), names=2))
    return out


# ---------------------------------------------------------------------------- cross-play
def _by_seed(r: dict) -> list[float]:
    return [float(x) for x in str(r["success_by_seed"]).split()]


def group_scores(rs: Sequence[dict], groups: Sequence[str]) -> tuple[list[str], np.ndarray]:
    """The partners of ``groups`` that one row (a method and mode of a level: ``rs``, one
    dict per partner) met, sorted by name, and their success per training seed, (seeds,
    partners)."""
    got = sorted((str(r["traffic"]), _by_seed(r)) for r in rs if r.get("group") in groups)
    if not got:
        return [], np.zeros((0, 0))
    return [n for n, _ in got], np.array([v for _, v in got]).T


def held_out_seed_means(rs: Sequence[dict]) -> np.ndarray:
    """Per training seed, the held-out success of one row: the mean over the held-out
    groups it met of each group's mean over its partners (each group weighs the same,
    however many partners it has); empty if it met none."""
    per_group = [group_scores(rs, [g])[1].mean(1) for g in HELD_OUT
                 if any(r.get("group") == g for r in rs)]  # fmt: skip
    return np.mean(per_group, 0) if per_group else np.zeros(0)


def comparisons(rows: Sequence[dict], delta: float = 0.05) -> list[dict]:
    """Ours (each mode) against every other row of its level on the held-out partners (the
    egos of its mode, the self-play baselines and the untrained warm start),
    paired by training seed (the same warm start and maps): the mean difference of
    :func:`held_out_seed_means` with its t interval, the paired t test's p, Holm's p over
    the level's comparisons (every mode studied), the probability of improvement P(ours > it) over
    the held-out cells (seeds x partners) with its paired stratified bootstrap interval,
    the differences' standard deviation, the seeds needed to detect ``delta`` at 80 %
    power (:func:`~pemn_datagen.stats.seeds_needed`) and the smallest difference the study's
    seeds detect at 80 % power."""
    from ..stats import (
        detectable_difference,
        holm,
        paired_t_pvalue,
        probability_of_improvement_batch,
        seeds_needed,
        stratified_bootstrap,
        t_interval,
    )

    out: list[dict] = []
    for lv in sorted({int(r["level"]) for r in rows}):
        groups = _groups([r for r in rows if int(r["level"]) == lv])
        level_rows: list[dict] = []
        for mode in MODES:
            ours = groups.get(("ours", mode))
            if not ours or not len(held_out_seed_means(ours)):
                continue
            names, xo = group_scores(ours, HELD_OUT)
            for (m, md), rs in groups.items():
                if rs is ours or md not in (mode, SELF_PLAY, WARM_START):
                    continue  # the other mode's rows are compared with the other mode's ours
                if rs[0]["train_seeds"] != ours[0]["train_seeds"]:
                    continue
                names_r, xr = group_scores(rs, HELD_OUT)
                if names_r != names:
                    continue
                d = held_out_seed_means(ours) - held_out_seed_means(rs)
                n = len(d)
                sd = float(np.std(d, ddof=1)) if n > 1 else math.nan
                lo, hi = t_interval(d, bounds=(-1.0, 1.0))
                poi, plo, phi = stratified_bootstrap(probability_of_improvement_batch, xo, xr)
                level_rows.append({
                    "level": lv, "ours": label("ours", mode), "other": label(m, md),
                    "seeds": n, "difference": float(d.mean()), "difference_lo": lo,
                    "difference_hi": hi, "p": paired_t_pvalue(d),
                    "poi": poi, "poi_lo": plo, "poi_hi": phi, "sd_difference": sd,
                    "seeds_for_delta": seeds_needed(sd, delta) if n > 1 else None,
                    "delta": delta,
                    "detectable": detectable_difference(sd, n) if n > 1 else math.nan,
                })  # fmt: skip
        for row, p_holm in zip(level_rows, holm([r["p"] for r in level_rows]), strict=True):
            row["p_holm"] = p_holm
        out += level_rows
    # None for what one seed cannot give (the record is JSON, which has no NaN)
    return [{k: None if isinstance(v, float) and math.isnan(v) else v for k, v in c.items()}
            for c in out]  # fmt: skip


def cross_play_tables(rows: Sequence[dict]) -> list[TextTable]:
    """Per level, every row (what it trained against, its mode) against every evaluation
    partner group: the held-out mean first (the headline: mean over seeds of
    :func:`held_out_seed_means`, with the t interval over seeds), the interquartile mean of
    the held-out cells (seeds x partners) with its stratified bootstrap interval, then each
    group's success (mean over its partners and seeds)."""
    from ..stats import iqm_batch, stratified_bootstrap

    out = []
    for lv in sorted({int(r["level"]) for r in rows}):
        sub = [r for r in rows if int(r["level"]) == lv]
        present = [g for g in ("grid", "baselines", *HELD_OUT)
                   if any(r.get("group") == g for r in sub)]  # fmt: skip
        if not any(g in HELD_OUT for g in present):
            continue
        lines = []
        for (m, mode), rs in _groups(sub).items():
            held = held_out_seed_means(rs)
            _, x = group_scores(rs, HELD_OUT)
            v, lo, hi = stratified_bootstrap(iqm_batch, x)
            iq = _fmt(v) if lo == hi else f"{v:.2f} [{lo:.2f}, {hi:.2f}]"
            cells = [_fmt(float(group_scores(rs, [g])[1].mean())) for g in present]
            lines.append((label(m, mode), str(rs[0]["train_traffic"]),
                          _mean_cell(held.tolist()), iq, *cells, str(rs[0]["seeds"])))  # fmt: skip
        seeds = sorted({int(r["seeds"]) for r in sub})
        caption = (f"Level {lv}: success against each evaluation partner group (rows: what the "
                   f"ego trained against; held out: "
                   f"{', '.join(g for g in present if g in HELD_OUT)}, never a training "
                   "partner of any row). Held-out mean: the mean of the held-out groups' "
                   "means, over seeds, with the 95 % t interval over "
                   f"{'/'.join(map(str, seeds))} seeds; IQM: the interquartile mean of the "
                   "held-out cells (seeds x partners) with its 95 % stratified bootstrap "
                   "interval")  # fmt: skip
        headers = ("method", "trained against", "held-out mean", "held-out IQM", *present,
                   "seeds")  # fmt: skip
        out.append(TextTable(lv, caption, headers, tuple(lines), names=2))
    return out


def comparison_tables(rows: Sequence[dict], comps: Sequence[dict] | None = None) -> list[TextTable]:
    """:func:`comparisons` as a table per level."""
    comps = comparisons(rows) if comps is None else comps
    out = []
    for lv in sorted({int(c["level"]) for c in comps}):
        lines = []
        for c in (c for c in comps if int(c["level"]) == lv):
            diff = "{:+.2f}".format(c["difference"])
            if c["difference_lo"] is not None:
                diff += " [{:+.2f}, {:+.2f}]".format(c["difference_lo"], c["difference_hi"])
            poi = _fmt(c["poi"]) if c["poi_lo"] == c["poi_hi"] else (
                f"{c['poi']:.2f} [{c['poi_lo']:.2f}, {c['poi_hi']:.2f}]")  # fmt: skip
            need = "–" if c["seeds_for_delta"] is None else str(c["seeds_for_delta"])
            lines.append((c["ours"], c["other"], diff, _p(c["p"]), _p(c["p_holm"]), poi,
                          _fmt(c["sd_difference"]), need, _fmt(c["detectable"]),
                          str(c["seeds"])))  # fmt: skip
        delta = comps[0]["delta"]
        caption = (f"Level {lv}: ours minus each row on the held-out partners, paired by seed "
                   "and maps (mean difference with its 95 % t interval; p: paired t test, "
                   "two-sided; Holm: adjusted over this level's comparisons); P(ours > it): "
                   "probability of improvement over the held-out cells with its 95 % paired "
                   "stratified bootstrap interval; sd: of the per-seed differences; seeds "
                   f"needed to detect {delta:.2f} at 80 % power (paired t, alpha 0.05), and "
                   "the smallest difference these seeds detect so")  # fmt: skip
        headers = ("ours", "against", "ours minus it (held-out)", "p", "p (Holm)",
                   "P(ours > it)", "sd", f"seeds for {delta:.2f}", "detectable",
                   "seeds")  # fmt: skip
        out.append(TextTable(lv, caption, headers, tuple(lines), names=2))
    return out


def _p(p: float) -> str:
    return "–" if p is None or math.isnan(p) else (f"{p:.3f}" if p >= 0.001 else "<0.001")


def markdown(rows: Sequence[dict], metric: str = "success") -> str:
    """:func:`table1_tables` as Markdown."""
    return "\n".join(t.markdown() for t in table1_tables(rows, metric))


def ablation_markdown(rows: Sequence[dict]) -> str:
    """:func:`ablation_tables` as Markdown."""
    return "\n".join(t.markdown() for t in ablation_tables(rows))


def table_markdown(rows: Sequence[dict], record: dict | None = None) -> str:
    """Table 1 (success, safety, efficiency) and the ablation, with what every row had."""
    budget = sorted({int(r["budget_agent_steps"]) for r in rows})
    evaluation = sorted({str(r.get("evaluation") or "ordinary") for r in rows})
    title = "# Ego policies against background traffic of diverse personalities (Table 1 protocol)"
    if evaluation != ["ordinary"]:
        title += f", evaluation {' / '.join(evaluation)}"
    head = (
        f"{title}\n\nRows: the policy driving the ego car. ippo / mappo / mfpo (self-play): the "
        "baseline trained by self-play; ours: the ego learner trained against the whole "
        "personality grid of the dataset (replay: its recorded episodes; reactive: its "
        "policies); ego-X: the same learner trained against X only (a personality's pair, "
        "the rule driver, a baseline's self-play traffic); clone (warm-start): the warm start "
        "itself, untrained (the control: what training added). Every row trained for "
        f"{'/'.join(f'{b:,}' for b in budget)} agent-steps from the same warm start (the "
        "level's plain rule-driver clone of the training seed); the self-play baselines keep "
        "the population's anchor to the rule driver, the egos have none. Columns: the background "
        "car's traffic (a personality alpha: the PeMN policy of the pair (alpha, alpha); a "
        "baseline: its checkpoint). The ego enters from the left in even episodes, from the "
        "right in odd ones. Failure: any outcome but the goal; T: the ego's summed time on "
        "the road in minutes. Paper rows: the paper's Table 1, on its simulator.\n"
    )
    if evaluation != ["ordinary"]:
        head += (
            "\nEvaluation maps: the dataset's levels with the overrides of the title "
            "(`ego eval --eval-set`); every row trained on the dataset's own levels.\n"
        )
    if record:
        sec = record.get("seconds", {})
        head += (f"\nSeeds {record.get('seeds')}, {record.get('episodes_per_seed')} episodes "
                 f"per cell and seed, {record.get('max_logs')} recorded episodes per replay "
                 f"ego; took {sec.get('total', math.nan):.0f} s.\n")  # fmt: skip
    parts = [head]
    for metric in METRICS:
        parts.append(f"## {metric}\n")
        parts.append(markdown(rows, metric))
    parts.append("## Ablation: what the ego trained against\n")
    parts.append(ablation_markdown(rows))
    cross = cross_play_tables(rows)
    if cross:
        parts.append("## Cross-play: training traffic against held-out partners\n")
        parts += [t.markdown() for t in cross]
        comps = (record or {}).get("comparisons")
        parts += [t.markdown() for t in comparison_tables(rows, comps)]
    return "\n".join(parts)


def write_table(
    rows: Sequence[dict], path: str | os.PathLike[str], record: dict | None = None
) -> tuple[Path, Path]:
    """The rows as CSV at ``path`` (columns :data:`CSV_COLUMNS`), Markdown beside it (same
    name, ``.md``) and the study's record as JSON (``.json``); each written to a temp name
    and renamed. Returns the CSV and Markdown paths."""
    import json

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    md = path.with_suffix(".md")
    with atomic_output(path) as tmp, tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(CSV_COLUMNS), extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    atomic_write_text(md, table_markdown(rows, record))
    if record is not None:
        atomic_write_text(path.with_suffix(".json"), json.dumps(record, indent=1))
    return path, md
