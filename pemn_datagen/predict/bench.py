"""The prediction benchmark: train the reference forecasters on a dataset's train windows,
score them on its held-out test maps (:mod:`.metrics`), per slice, with the paired effect
of giving the MLP the cars' personality.

With counterfactual scenes in the dataset, every trained model is also probed on them
(:mod:`.probe`): does its forecast move with the other car's alpha as the driving does?

The paired effects compare ``mlp+alpha`` (every car's true alpha among its inputs, an
oracle) and ``mlp+infer`` (no alpha given; a second head learns to infer it) with ``mlp``
(the same network, seed and batches, the alpha inputs zero), and every two training
traffics, on the same test windows: the per-window difference of each metric, its mean
with an interval clustered by episode, and the smallest difference the run could have
detected (80 % power at the 5 % level: 2.8 standard errors).
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..io import atomic_dir, atomic_write_text, content_key, is_temp
from ..layout import Layout
from .cache import WindowCache, manifest_files, windows_key
from .examples import example_windows
from .metrics import METRICS, clustered_mean, forecast_metrics
from .models import MODELS
from .probe import probe_markdown, scene_probe
from .task import Task, _dataset, count_windows, jsonable, load_windows, slices, where_of

__all__ = ["PredictError", "benchmark", "write_table"]

KS = (1, 6)
MDE_SE = 2.8  # standard errors: the smallest effect found with 80 % power at the 5 % level
COLUMNS = ("model", "train", "test", "seed", "slice", "k", "metric", "mean", "lo", "hi",
           "mde", "windows", "episodes", "parameters", "train_windows_per_s")  # fmt: skip
#: training traffics over the personality grid, of the cars ``policy`` selects: the whole
#: grid; its inner alphas only (both extremes left out: the windows of cars with an extreme
#: alpha, or beside one, are then unseen personalities); one personality pair, (0.4, 0.4)
#: on the default grid
GRID_TRAFFICS = ("all", "inner", "pair")
#: training traffics of one kind of driver, whatever ``policy`` selects: the rule drivers
#: over the grid, the learned population over the grid, the baselines' self-play
POLICY_TRAFFICS = {"rule": ("rule",), "pemn": ("pemn",), "baselines": ("ippo", "mappo", "mfpo")}
TRAFFICS = GRID_TRAFFICS + tuple(POLICY_TRAFFICS)
UNTRAINED = ("cv",)  # models whose forecast does not depend on the training windows
#: every policy kind a dataset can hold (a test set of one of them)
KINDS = ("pemn", "ippo", "mappo", "mfpo", "rule")
#: the personality-input ablation, each against ``mlp`` (same seed and batches): trained on
#: the first training traffic only
ALPHA_VARIANTS = ("mlp+alpha", "mlp+infer")
#: other forecasters of the same inputs, heads and budget, each against ``mlp`` (same seed)
ARCHITECTURES = ("attn",)
#: the models trained from a seed (one per ``--seeds``); the others are fitted once
SEEDED = ("mlp", *ALPHA_VARIANTS, *ARCHITECTURES)


PROBE_TITLE = (
    "Counterfactual probe (test scenes, all levels): slope and correlation of the forecast "
    "progress on the recorded one as the other car's alpha changes, and the share of runs "
    "ordered alike; mean [95 % t interval over scenes]"
)


class PredictError(ValueError):
    """A benchmark request that cannot run: the message names what and how to fix it."""


def traffic_filter(traffic: str, grid: Sequence[float]) -> dict[str, Any]:
    """The loader filter of a training traffic (:data:`TRAFFICS`) on the alpha ``grid``; a
    policy traffic's replaces the run's policy."""
    g = sorted(grid)
    if traffic == "all":
        return {}
    if traffic in POLICY_TRAFFICS:
        return {"policy": list(POLICY_TRAFFICS[traffic])}
    if len(g) < 3:
        raise PredictError(
            f"--train-traffic {traffic}: needs a personality grid of 3 alphas or more, this "
            f"dataset has {g}"
        )
    if traffic == "inner":
        return {"alpha": (g[1], g[-2])}
    if traffic == "pair":
        a = min(g[1:-1], key=lambda x: abs(x - 0.4))
        return {"alpha_left": (a, a), "alpha_right": (a, a)}
    raise PredictError(f"--train-traffic: unknown {traffic!r}; use {', '.join(TRAFFICS)}")


def test_filter(name: str) -> dict[str, Any]:
    """The loader filter of a test set by name: ``all`` (every car), ``baselines`` (IPPO,
    MAPPO, MFPO) or one policy kind (``pemn``, ``rule``, ...)."""
    if name == "all":
        return {}
    return {"policy": list(POLICY_TRAFFICS.get(name, (name,)))}


def _lacking(root: str | os.PathLike[str], what: str, where: dict[str, Any]) -> str:
    """Why the dataset has no windows for ``what`` (a traffic or test set), and how to build
    one that has."""
    from ..data.dataset import Dataset

    spec = Dataset(root, schema=False).spec_dict
    pol = where.get("policy")
    kinds = {pol} if isinstance(pol, str) else set(pol or ())
    made = set(spec.get("training", {}).get("algorithms") or ())
    if spec.get("generation", {}).get("rule"):
        made.add("rule")
    if kinds and not kinds & made:
        return (f"{what}: {root} has no {'/'.join(sorted(kinds))} cars (its spec makes "
                f"{', '.join(sorted(made)) or 'none'}); build a dataset whose spec has them: "
                "training.algorithms for the learned ones, generation.rule for the rule "
                "drivers (specs/level1-6.yaml has every kind)")  # fmt: skip
    return f"{what}: {root}: no windows where {where}"


def _grid(root: str | os.PathLike[str]) -> list[float]:
    from ..data.dataset import Dataset

    return list(Dataset(root, schema=False).spec_dict["personality"]["alphas"])


def benchmark(
    root: str | os.PathLike[str], models: Sequence[str] = tuple(MODELS),
    seeds: Sequence[int] = (0,), levels: Sequence[int] | None = None,
    policy: str | None = None, task: Task | None = None,
    max_train: int = 50_000, max_test: int = 20_000, within_m: float = 20.0,
    epochs: int = 20, progress: Callable[[str], None] | None = None,
    train_policy: str | None = None, traffics: Sequence[str] = ("all",),
    cache: str | os.PathLike[str] | None = "default", tests: Sequence[str] = (),
    threads: int = 1,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:  # fmt: skip
    """Rows of the table (:data:`COLUMNS`) and a record of the run (windows, timings).
    Every trained network is kept in ``cache`` (default ``DIR/predict/models``; None: not
    kept), one folder per model, keyed by what it was trained on (the model, its seed and
    epochs, the task, the training filter and window count, the dataset's files and the
    sha256 of the models' and the task's code): a rerun loads it instead of training, and
    gives the same rows. The windows the run reads (training draws, test sets, the probe's
    scenes), their counts and every model's scores are kept beside them (default
    ``DIR/predict/windows``, else ``cache/windows``; :mod:`.cache`), so that a rerun indexes
    no shard and forecasts nothing.
    ``policy``: the cars whose windows are used (None: every car of the dataset);
    ``train_policy``: other cars to train the grid traffics on, else ``policy``'s.
    ``traffics``: the training traffics (:data:`TRAFFICS`), each trained on the same number
    of windows (the fewest any of them has, at most ``max_train``); the alpha variants
    (:data:`ALPHA_VARIANTS`) train on the first only. ``tests``: the test sets (see
    :func:`test_filter`; default ``policy``'s cars), every model scored on each; the paired
    differences are taken within a test set (cross-traffic: ``traffics=("pemn", "rule"),
    tests=("pemn", "rule")``). ``threads``: torch's threads while a network trains (part of
    its cache key: another count may round otherwise); everything else runs on one."""
    unknown = [m for m in models if m not in MODELS]
    if unknown:
        raise PredictError(f"--model: unknown {unknown}; use {', '.join(MODELS)}")
    bad = [t for t in traffics if t not in TRAFFICS]
    if bad or not traffics:
        raise PredictError(f"--train-traffic: unknown {bad}; use {', '.join(TRAFFICS)}")
    if len(set(traffics)) < len(traffics) or len(set(tests)) < len(tests):
        raise PredictError("--train-traffic / --test-policy: each may be named once")
    say = progress or (lambda _t: None)
    task = task or Task()
    tests = tuple(tests) or (policy or "all",)
    kinds = ("all", *POLICY_TRAFFICS, *KINDS)
    odd = [t for t in tests if t not in kinds]
    if odd:
        raise PredictError(f"--test-policy: unknown {odd}; use {', '.join(dict.fromkeys(kinds))}")
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    grid = _grid(root)
    wheres = {t: where_of("train", levels, train_policy or policy) | traffic_filter(t, grid)
              for t in traffics}  # fmt: skip
    test_wheres = {n: where_of("test", levels, None) | test_filter(n) for n in tests}
    folder = None if cache is None else (Layout(root).predict_models if cache == "default"
                                         else Path(cache))  # fmt: skip
    kept = None if folder is None else (Layout(root).predict_windows if cache == "default"
                                        else folder / "windows")  # fmt: skip
    windows = WindowCache(kept, windows_key(root))
    views = _Views(root, task)
    try:
        test_sets = {}
        for n, w in test_wheres.items():  # each loader's index built once, used at once
            if not count_windows(root, task, w, views.of(w), windows):
                raise PredictError(_lacking(root, f"test set {n}", w))
            test_sets[n] = load_windows(root, task, w, max_test, 1, view=views.of(w),
                                        cache=windows)  # fmt: skip
        counts = {t: count_windows(root, task, w, views.of(w), windows) for t, w in wheres.items()}
        empty = [t for t, n in counts.items() if n == 0]
        if empty:
            raise PredictError(_lacking(root, f"--train-traffic {empty[0]}", wheres[empty[0]]))
        n_train = min(max_train, *counts.values())
        # the last counted first: its loader is still built
        trains = {t: load_windows(root, task, wheres[t], n_train, 0, view=views.of(wheres[t]),
                                  cache=windows) for t in reversed(traffics)}  # fmt: skip
        trains = {t: trains[t] for t in traffics}
        views.drop()
        lead = trains[traffics[0]]
        wanted = [m for m in models if m in ALPHA_VARIANTS]
        if wanted and np.isnan(lead.alpha).all() and np.isnan(lead.neighbours_alpha).all():
            raise PredictError(
                f"--model {wanted[0]}: the alpha variants train on the first --train-traffic, "
                f"{traffics[0]}, whose cars have no alpha; list a traffic with personalities "
                "first (all, inner, pair, rule, pemn)"
            )
    except PredictError:
        raise
    except ValueError as err:
        raise PredictError(f"{err}; build a dataset with train and test episodes there") from None
    say(f"{n_train:,} train windows per traffic ({', '.join(traffics)}) and "
        + ", ".join(f"{len(t):,} test windows ({n})" for n, t in test_sets.items())
        + f" ({time.perf_counter() - t0:.0f} s)")  # fmt: skip
    cuts = {n: slices(t, within_m, grid) for n, t in test_sets.items()}
    data = _data_key(root)
    rows: list[dict[str, Any]] = []
    scored: dict[tuple[str, int, str, str], dict[int, dict[str, np.ndarray]]] = {}
    fitted: dict[tuple[str, int], Any] = {}
    fitted_keys: list[str] = []  # their cache keys, in order
    test_what = {n: {"where": jsonable(w), "windows": max_test, "task": vars(task)}
                 for n, w in test_wheres.items()}  # fmt: skip
    inferred: list[dict[str, Any]] = []
    for traffic, train in trains.items():
        for name in models:
            if traffic != traffics[0] and (name in UNTRAINED or name in ALPHA_VARIANTS):
                continue  # the same forecast whatever it is trained on; the first only
            for seed in seeds if name in SEEDED else seeds[:1]:
                model = MODELS[name](max(KS))
                if hasattr(model, "epochs"):
                    model.epochs = epochs
                t1 = time.perf_counter()
                key = content_key({"model": name, "seed": seed, "recipe": _recipe(model),
                                   "task": vars(task), "train": jsonable(wheres[traffic]),
                                   "windows": n_train, "data": data,
                                   "threads": threads})  # fmt: skip
                job = None if folder is None else folder / f"{name}-s{seed}-{traffic}-{key}"
                torch.set_num_threads(threads)
                try:
                    loaded = _fit(model, train, seed, job)
                finally:
                    torch.set_num_threads(1)
                if traffic == traffics[0]:
                    fitted[(name, seed)] = model
                    fitted_keys.append(key)
                wps = getattr(model, "windows_per_s", float("nan"))
                for tname, test in test_sets.items():
                    what = {"model": key, "test": test_what[tname]}
                    score = lambda m=model, t=test: _flat(_score(m, t))  # noqa: E731
                    per_k = _unflat(windows.arrays(what, score, kind="scores"))
                    scored[(name, seed, traffic, tname)] = per_k
                    rows += _rows(per_k, cuts[tname], test, (name, seed), model.parameters,
                                  wps, traffic, tname)  # fmt: skip
                    if getattr(model, "infer", False):
                        err = windows.value(  # the model's key names its training windows
                            "alpha", what, lambda m=model, a=train, t=test: _alpha_error(m, a, t)
                        )
                        inferred.append({"model": name, "seed": seed, "train": traffic,
                                         "test": tname, **err})  # fmt: skip
                say(f"{name} seed {seed} (train traffic {traffic}): {model.parameters:,} "
                    f"parameters, {time.perf_counter() - t1:.1f} s"
                    + (" (trained before: loaded)" if loaded else "")
                    + (f", {wps:,.0f} train windows/s" if wps == wps else ""))  # fmt: skip
    # paired by seed on the same test windows: the alpha inputs (on the first traffic), and
    # every two training traffics (the later listed minus the earlier)
    first = traffics[0]
    pairs = [((v, first), ("mlp", first), f"{v} - mlp", first)
             for v in (*ALPHA_VARIANTS, *ARCHITECTURES)]  # fmt: skip
    trained = [m for m in models if m not in UNTRAINED and m not in ALPHA_VARIANTS]
    pairs += [((name, tb), (name, ta), f"{name} - {name}", f"{tb} - {ta}")
              for i, ta in enumerate(traffics) for tb in traffics[i + 1:]
              for name in trained]  # fmt: skip
    for (ma, ta), (mb, tb), label, traffic in pairs:
        for tname, test in test_sets.items():
            for seed in seeds:
                a, b = scored.get((ma, seed, ta, tname)), scored.get((mb, seed, tb, tname))
                if a is not None and b is not None:
                    diff = {k: {m: a[k][m] - b[k][m] for m in METRICS} for k in a}
                    rows += _rows(diff, cuts[tname], test, (label, seed), 0, float("nan"),
                                  traffic, tname)  # fmt: skip
    rows += over_seeds(rows)
    t2 = time.perf_counter()
    scene_where = {k: v for k, v in where_of("test", levels, policy).items()
                   if k not in ("split", "counterfactual")}  # fmt: skip
    probe_what = {"models": fitted_keys, "where": jsonable(scene_where), "task": vars(task)}
    probe = windows.value(
        "probe", probe_what, lambda: scene_probe(root, task, scene_where, fitted, windows)
    )
    if probe:
        say(f"counterfactual probe: {probe[0]['windows']:,} scene windows, "
            f"{time.perf_counter() - t2:.1f} s")  # fmt: skip
    # the report's figures: on the first test set, by the models of the first traffic
    examples = windows.value(
        "examples",
        {"models": fitted_keys, "test": test_what[tests[0]], "within_m": within_m},
        lambda: example_windows(test_sets[tests[0]], fitted, within_m=within_m),
    )
    record = {"probe": probe, "train_windows": n_train, "threads": threads,
              "test_windows": len(test_sets[tests[0]]),
              "test_episodes": int(len(np.unique(test_sets[tests[0]].episode))),
              "tests": {n: {"windows": len(t), "episodes": int(len(np.unique(t.episode))),
                            "filter": jsonable(test_wheres[n])} for n, t in test_sets.items()},
              "task": vars(task), "alpha_inference": inferred,
              "levels": list(levels or []), "policy": policy, "within_m": within_m,
              # each traffic's own cars: a policy traffic's replace --train-policy's
              "train_policy": {t: w.get("policy") for t, w in wheres.items()},
              "traffics": list(traffics),
              "train_filters": {t: jsonable(w) for t, w in wheres.items()},
              "examples": examples,
              "seconds": time.perf_counter() - t0, "epochs": epochs}  # fmt: skip
    return rows, record


OVER_SEEDS = "over seeds"


class _Views:
    """The window loaders of a run, built when first needed and one at a time (the last
    asked for is kept: its index is built once for its count and its draw, and two large
    indexes are never held together)."""

    def __init__(self, root: str | os.PathLike[str], task: Task):
        self.root, self.task = root, task
        self.key: str | None = None
        self.view: Any = None

    def of(self, where: dict[str, Any]) -> Callable[[], Any]:
        """What builds (or gives back) the loader of ``where``."""

        def make() -> Any:
            key = json.dumps(jsonable(where), sort_keys=True)
            if key != self.key:
                self.view = None  # the old index freed before the new one is built
                self.view, self.key = _dataset(self.root, self.task, where), key
            return self.view

        return make

    def drop(self) -> None:
        self.key = self.view = None


def over_seeds(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """For every paired difference measured on two or more seeds, a row whose ``seed`` is
    :data:`OVER_SEEDS`: the mean of the per-seed differences with its t interval over the
    seeds (the seeds, not the windows, are the independent runs: a network's seed moves
    the forecast more than the windows' sampling does), and as ``mde`` the smallest mean
    difference that many seeds could detect (80 % power, 5 % level, the seeds' spread)."""
    from ..stats import detectable_difference, t_interval

    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        if " - " in r["model"] and r["seed"] != OVER_SEEDS:
            key = (r["model"], r["train"], r["test"], r["slice"], r["k"], r["metric"])
            groups.setdefault(key, []).append(r)
    out = []
    for (model, train, test, cut, k, metric), rs in groups.items():
        v = np.array([r["mean"] for r in rs], float)
        if len(v) < 2 or np.isnan(v).any():
            continue
        lo, hi = t_interval(v, bounds=(-math.inf, math.inf))
        out.append({"model": model, "train": train, "test": test, "seed": OVER_SEEDS,
                    "slice": cut, "k": k, "metric": metric, "mean": float(v.mean()), "lo": lo,
                    "hi": hi, "mde": detectable_difference(float(v.std(ddof=1)), len(v)),
                    "windows": rs[0]["windows"], "episodes": rs[0]["episodes"],
                    "parameters": 0, "train_windows_per_s": math.nan})  # fmt: skip
    return out


def _score(model: Any, test: Any) -> dict[int, dict[str, np.ndarray]]:
    """Per K, each metric's value on every test window."""
    pred, prob = model.predict(test)
    return {k: forecast_metrics(pred, prob, test.future, k) for k in KS if k <= pred.shape[1]}


def _flat(per_k: dict[int, dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """:func:`_score`'s answer as named arrays (``"K/metric"``), as the cache keeps them."""
    return {f"{k}/{m}": v for k, ms in per_k.items() for m, v in ms.items()}


def _unflat(arrays: dict[str, np.ndarray]) -> dict[int, dict[str, np.ndarray]]:
    out: dict[int, dict[str, np.ndarray]] = {}
    for name, v in arrays.items():
        k, m = name.split("/", 1)
        out.setdefault(int(k), {})[m] = v
    return out


def _rows(per_k: dict[int, dict[str, np.ndarray]], cuts: dict[str, np.ndarray], test: Any,
          model: tuple[str, int], params: int, wps: float, traffic: str,
          tname: str) -> list[dict[str, Any]]:  # fmt: skip
    """The table's rows of one model (name, seed) on one test set: per K, slice and metric,
    the mean with its interval clustered by episode."""
    out = []
    for k, mets in per_k.items():
        for cut, keep in cuts.items():
            for metric in METRICS:
                iv = clustered_mean(mets[metric][keep], test.episode[keep])
                out.append(_row(*model, cut, k, metric, iv, params, wps, traffic, tname))
    return out


def _alpha_error(model: Any, train: Any, test: Any) -> dict[str, float]:
    """How well an inferring model reads the focal car's alpha on the test windows: its mean
    absolute error, against that of guessing the training windows' mean alpha, and the
    correlation of its guess with the label (windows whose focal car has an alpha)."""
    guess = model.alpha_of(test)[:, 0]
    keep = ~np.isnan(test.alpha)
    if not keep.any():
        return {"windows": 0, "mae": math.nan, "mae_mean_guess": math.nan, "corr": math.nan}
    y, g = test.alpha[keep].astype(np.float64), guess[keep]
    mean = float(np.nanmean(train.alpha)) if (~np.isnan(train.alpha)).any() else 0.5
    corr = float(np.corrcoef(g, y)[0, 1]) if y.std() > 0 and g.std() > 0 else math.nan
    return {"windows": int(keep.sum()), "mae": float(np.abs(g - y).mean()),
            "mae_mean_guess": float(np.abs(mean - y).mean()), "corr": corr}  # fmt: skip


def _data_key(root: str | os.PathLike[str]) -> str:
    """The dataset's files (path and sha256 of every manifest entry) and the code that
    makes and trains a model (the sha256 of the windows' and the models' modules), as a
    content key: a model trained on other data or by other code is not reused."""
    from ..io import sha256_file
    from . import models, task

    code = [sha256_file(m.__file__) for m in (models, task)]
    return content_key({"files": manifest_files(root), "code": code})


def _recipe(model: Any) -> dict[str, Any]:
    """A model's settings (its hyper-parameters: modes, hidden width, epochs, batch, step
    size, inputs), without what fitting it measures."""
    measured = ("parameters", "windows_per_s")
    return {k: v for k, v in sorted(vars(model).items())
            if isinstance(v, (int, float, str, bool)) and k not in measured}  # fmt: skip


def _fit(model: Any, train: Any, seed: int, job: Path | None) -> bool:
    """Fit ``model``, or load it from ``job`` (its cache folder) when a run trained it
    before; a newly trained network is saved there whole or not at all. Models without a
    network (constant velocity, nearest neighbour) fit in no time and are not kept. True
    when it was loaded."""
    if job is None or not hasattr(model, "save"):
        model.fit(train, seed)
        return False
    if (job / "model.json").is_file() and not is_temp(job):
        try:
            model.load(job)
            return True
        except (OSError, ValueError, KeyError, RuntimeError):
            pass  # damaged: trained again and replaced
    model.fit(train, seed)
    job.parent.mkdir(parents=True, exist_ok=True)
    with atomic_dir(job) as tmp:
        model.save(tmp)
    return False


def _row(model: str, seed: int, cut: str, k: int, metric: str, iv, params: int, wps: float,
         traffic: str = "all", test: str = "all"):  # fmt: skip
    return {"model": model, "train": traffic, "test": test, "seed": seed, "slice": cut, "k": k,
            "metric": metric, "mean": iv.mean, "lo": iv.lo, "hi": iv.hi, "mde": MDE_SE * iv.se,
            "windows": iv.n, "episodes": iv.clusters, "parameters": params,
            "train_windows_per_s": wps}  # fmt: skip


def table_markdown(rows: list[dict[str, Any]], cut: str = "all") -> str:
    """The rows of one slice as a Markdown table: a row per model, seed and K, a column per
    metric (mean [95 % interval]); the paired rows with the smallest detectable effect."""
    keyed: dict[tuple, dict[str, dict]] = {}
    for r in rows:
        if r["slice"] == cut:
            key = (r["model"], r.get("train", "all"), r.get("test", "all"), r["seed"], r["k"])
            keyed.setdefault(key, {})[r["metric"]] = r
    head = ("| model | train | test | seed | K | " + " | ".join(METRICS)
            + " | windows (episodes) |")  # fmt: skip
    out = [head, "|" + "---|" * (len(METRICS) + 6)]
    for (model, train, test, seed, k), m in keyed.items():
        cells = []
        for metric in METRICS:
            r = m[metric]
            cell = f"{r['mean']:.3f} [{r['lo']:.3f}, {r['hi']:.3f}]"
            if " - " in model:
                cell += f" (mde {r['mde']:.3f})"
            cells.append(cell)
        any_r = next(iter(m.values()))
        out.append(f"| {model} | {train} | {test} | {seed} | {k} | " + " | ".join(cells)
                   + f" | {any_r['windows']:,} ({any_r['episodes']:,}) |")  # fmt: skip
    return "\n".join(out) + "\n"


ALPHA_TITLE = (
    "Alpha read from the driving (mlp+infer's second head): the focal car's alpha on the "
    "test windows, mean absolute error against guessing the training mean, and correlation"
)


def alpha_markdown(inferred: list[dict[str, Any]]) -> str:
    """The inferring models' alpha errors as a Markdown table."""
    out = ["| model | train | test | seed | MAE | MAE of the mean guess | correlation | windows |",
           "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in inferred:
        out.append(f"| {r['model']} | {r['train']} | {r['test']} | {r['seed']} | "
                   f"{r['mae']:.3f} | {r['mae_mean_guess']:.3f} | {r['corr']:.3f} | "
                   f"{r['windows']:,} |")  # fmt: skip
    return "\n".join(out) + "\n"


def write_table(rows: list[dict[str, Any]], record: dict[str, Any], csv_path: Path) -> list[Path]:
    """``csv_path`` and, beside it, the same name's ``.md`` (the ``all`` slice) and ``.json``
    (the rows and the run's record); each written whole or not at all."""
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS)
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    md, js = csv_path.with_suffix(".md"), csv_path.with_suffix(".json")
    atomic_write_text(csv_path, buf.getvalue())
    text = table_markdown(rows)
    if record.get("alpha_inference"):
        text += "\n" + ALPHA_TITLE + "\n\n" + alpha_markdown(record["alpha_inference"])
    if record.get("probe"):
        text += "\n" + PROBE_TITLE + "\n\n" + probe_markdown(record["probe"])
    atomic_write_text(md, text)
    doc = {"record": record, "rows": rows}
    atomic_write_text(js, json.dumps(doc, indent=1, allow_nan=True) + "\n")
    return [csv_path, md, js]
