"""The counterfactual probe: does a forecaster's prediction move with the other car's alpha
the way the driving does, with the scene held fixed?

In a counterfactual scene every personality pair drives the same map from the same start.
Take one car (the focal car) and its alpha, and let the other car's alpha vary: the focal
car's recorded future changes (it gives way, or it does not) because the other car's
personality changed, and nothing else did. For every scene, each car is focal in turn, at
one current step shared by all the scene's runs: :data:`LEAD_S` before the scene's
earliest give-way (``episodes.yield_step``), snapped to the window grid. Over the group of
runs with the same focal car and focal alpha:

- ``slope``: the least-squares slope of the forecast progress (the probability-weighted
  mean of the modes' final positions along the car's heading, m) on the recorded progress,
  both taken about the group's mean: 1 when the forecast moves as far as the car did, 0 when
  it does not move with the other car's alpha at all;
- ``corr``: their correlation about the group means;
- ``ordered``: of the pairs of runs whose recorded progress differs by more than
  :data:`ORDER_M`, the share whose forecasts are ordered the same way.

The slope and the ordered share are pooled over every scene's groups (ratios of sums),
the correlation is each scene's averaged over scenes; each has a 95 % t interval with the
scene as the unit (scenes in which the other car's alpha changed nothing are left out).
Only the scenes' windows are read; the models are those the benchmark trained on the
ordinary train windows.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..stats import t_interval, t_quantile
from .cache import WindowCache
from .task import Task, _dataset, from_arrays, jsonable, load_windows, to_arrays

__all__ = ["LEAD_S", "ORDER_M", "probe_markdown", "scene_probe"]

LEAD_S = 2.0  # [s] the probe's current step: this long before the scene's earliest give-way
ORDER_M = 2.0  # [m] two runs' progress must differ by more than this to count as ordered
PROBE_METRICS = ("slope", "corr", "ordered")


def _probe_steps(root: str | os.PathLike[str], where: Mapping[str, Any]) -> dict[str, float]:
    """Each scene's probe step (scene id -> step), from its runs' earliest give-way."""
    import polars as pl

    from ..data.dataset import Dataset

    files = Dataset(root, schema=False).checked_files("episodes")
    eps = pl.scan_parquet(files, hive_partitioning=False).select(
        "scene_id", "level", "dt", "yield_step"
    )
    if where.get("level"):
        eps = eps.filter(pl.col("level").is_in(list(where["level"])))
    got = (
        eps.filter(pl.col("scene_id").is_not_null())
        .group_by("scene_id")
        .agg(pl.col("yield_step").min(), pl.col("dt").first())
        .collect()
    )
    return {sid: float(y - round(LEAD_S / dt)) for sid, y, dt in got.iter_rows() if y is not None}


def scene_windows(
    root: str | os.PathLike[str], task: Task, where: Mapping[str, Any],
    cache: WindowCache | None = None,
) -> tuple[Any, np.ndarray, np.ndarray] | None:  # fmt: skip
    """The probe's windows (one per scene run and car, at the scene's probe step), each
    window's scene index and focal car's slot; None when the dataset has no scene with a
    give-way there. ``cache``: where they are kept (:mod:`.cache`)."""
    if cache is not None:
        got = cache.arrays({"probe": LEAD_S, "task": vars(task), "where": jsonable(where)},
                           lambda: _scene_arrays(scene_windows(root, task, where)))  # fmt: skip
        if "scene" not in got:
            return None
        scene, agent = got.pop("scene"), got.pop("agent")
        return from_arrays(got), scene, agent
    steps = _probe_steps(root, where)
    if not steps:
        return None
    cf_where = {**where, "counterfactual": True}
    ds = _dataset(root, task, cf_where)  # the windows load_windows indexes
    if not len(ds):
        return None
    sh, e, agent, t = ds.locate(np.arange(len(ds)))
    ep = ds.selection.offsets[sh] + e
    scene = ds.selection.scene_id[ep]
    want = np.array([steps.get(s, -1.0) for s in scene])
    # per (episode, agent) the window at the last grid step at or before the probe step
    ok = (want >= 0) & (t <= want)
    key = ep * 1024 + agent
    best = {}
    for i in np.flatnonzero(ok):
        k = int(key[i])
        if k not in best or t[i] > t[best[k]]:
            best[k] = i
    pick = np.array(sorted(best.values()), np.int64)
    if not len(pick):
        return None
    w = load_windows(root, task, cf_where, index=pick, view=ds)
    names = sorted(set(scene[pick]))
    return w, np.array([names.index(s) for s in scene[pick]]), agent[pick]


def _scene_arrays(got: tuple[Any, np.ndarray, np.ndarray] | None) -> dict[str, np.ndarray]:
    """:func:`scene_windows`' answer as named arrays (none for None)."""
    if got is None:
        return {}
    w, scene, agent = got
    return {**to_arrays(w), "scene": scene, "agent": agent}


def _groups(w, scene: np.ndarray, agent: np.ndarray) -> np.ndarray:
    """(B,) a group id per window: (scene, focal car's slot, focal alpha): the runs that
    differ by the other car's alpha alone."""
    focal = np.round(np.nan_to_num(w.alpha.astype(np.float64), nan=-1.0) * 1e4).astype(np.int64)
    key = np.stack([scene, agent, focal], axis=1)
    _, gid = np.unique(key, axis=0, return_inverse=True)
    return gid.reshape(-1)


def _per_scene(y: np.ndarray, yhat: np.ndarray, group: np.ndarray, scene: np.ndarray) -> dict:
    """Per scene with variation: the sums the pooled figures are made of (``yp`` = sum of
    centred recorded x forecast, ``yy``, ``pp``; ``agree`` and ``pairs``) and its correlation."""
    out: dict[str, list[float]] = {k: [] for k in ("yp", "yy", "corr", "agree", "pairs")}
    for s in np.unique(scene):
        m = scene == s
        g, ys, ps = group[m], y[m], yhat[m]
        yc, pc = ys.copy(), ps.copy()
        agree = pairs = 0
        for q in np.unique(g):
            k = g == q
            yc[k] -= yc[k].mean()
            pc[k] -= pc[k].mean()
            dy = ys[k][:, None] - ys[k][None, :]
            dp = ps[k][:, None] - ps[k][None, :]
            upper = np.triu(np.abs(dy) > ORDER_M, 1)
            pairs += int(upper.sum())
            agree += int((upper & (np.sign(dy) == np.sign(dp))).sum())
        yy, pp = float((yc**2).sum()), float((pc**2).sum())
        if yy <= 1e-9:
            continue  # the other car's alpha changed nothing in this scene
        yp = float((yc * pc).sum())
        for key, v in (("yp", yp), ("yy", yy), ("agree", agree), ("pairs", pairs)):
            out[key].append(float(v))
        out["corr"].append(yp / math.sqrt(yy * pp) if pp > 0 else 0.0)
    return {k: np.asarray(v) for k, v in out.items()}


def _ratio(num: np.ndarray, den: np.ndarray, bounds: tuple[float, float]) -> tuple[float, ...]:
    """sum(num) / sum(den) over scenes with its t interval, the scenes the unit (the ratio
    estimator's linearisation)."""
    n = len(num)
    if n == 0 or den.sum() <= 0:
        return math.nan, math.nan, math.nan
    r = float(num.sum() / den.sum())
    if n < 2:
        return r, math.nan, math.nan
    resid = (num - r * den) / den.mean()
    se = math.sqrt(float((resid**2).sum()) / (n * (n - 1)))
    half = t_quantile(0.975, n - 1) * se
    return r, max(bounds[0], r - half), min(bounds[1], r + half)


def _figures(per: dict) -> dict[str, tuple[float, float, float]]:
    corr = per["corr"]
    lo, hi = t_interval(corr, bounds=(-1.0, 1.0))
    return {
        "slope": _ratio(per["yp"], per["yy"], (-math.inf, math.inf)),
        "corr": (float(corr.mean()) if len(corr) else math.nan, lo, hi),
        "ordered": _ratio(per["agree"], per["pairs"], (0.0, 1.0)),
    }


def scene_probe(
    root: str | os.PathLike[str], task: Task, where: Mapping[str, Any],
    fitted: Mapping[tuple[str, int], Any], cache: WindowCache | None = None,
) -> list[dict[str, Any]]:  # fmt: skip
    """Rows ``{model, seed, level, metric, mean, lo, hi, scenes, windows}`` of the probe for
    each fitted model (``(name, seed) -> model``), over all levels and per level; [] when the
    dataset has no counterfactual scene with a give-way. ``cache``: where the scenes'
    windows are kept (:mod:`.cache`)."""
    got = scene_windows(root, task, where, cache)
    if got is None:
        return []
    w, scene, agent = got
    group = _groups(w, scene, agent)
    y = w.future[:, -1, 0].astype(np.float64)
    rows = []
    for (name, seed), model in fitted.items():
        pred, prob = model.predict(w)
        yhat = (prob * pred[:, :, -1, 0]).sum(1) / prob.sum(1)
        for level in ["all", *sorted({int(x) for x in w.level})]:
            keep = np.ones(len(w), bool) if level == "all" else w.level == level
            per = _per_scene(y[keep], yhat[keep], group[keep], scene[keep])
            for metric, (mean, lo, hi) in _figures(per).items():
                rows.append({"model": name, "seed": seed, "level": str(level), "metric": metric,
                             "mean": mean, "lo": lo, "hi": hi, "scenes": len(per["yy"]),
                             "windows": int(keep.sum())})  # fmt: skip
    return rows


def probe_markdown(rows: Sequence[dict[str, Any]], level: str = "all") -> str:
    """The probe's rows of one level (default: all levels) as a Markdown table."""
    keyed: dict[tuple, dict[str, dict]] = {}
    for r in rows:
        if r["level"] == level:
            keyed.setdefault((r["model"], r["seed"]), {})[r["metric"]] = r
    if not keyed:
        return ""
    out = ["| model | seed | " + " | ".join(PROBE_METRICS) + " | scenes | windows |",
           "|" + "---|" * (len(PROBE_METRICS) + 4)]  # fmt: skip
    for (model, seed), m in keyed.items():
        cells = [f"{m[k]['mean']:.3f} [{m[k]['lo']:.3f}, {m[k]['hi']:.3f}]" for k in PROBE_METRICS]
        any_r = m[PROBE_METRICS[0]]
        out.append(f"| {model} | {seed} | " + " | ".join(cells)
                   + f" | {any_r['scenes']} | {any_r['windows']:,} |")  # fmt: skip
    return "\n".join(out) + "\n"
