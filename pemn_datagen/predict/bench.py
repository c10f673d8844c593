"""The prediction benchmark: train the reference forecasters on a dataset's train windows,
score them on its held-out test maps (:mod:`.metrics`), per slice, with the paired effect
of giving the MLP the cars' personality.

With counterfactual scenes in the dataset, every trained model is also probed on them
(:mod:`.probe`): does its forecast move with the other car's alpha as the driving does?

The paired effect compares ``mlp+alpha`` (every car's true alpha among its inputs, an
oracle) with ``mlp`` (the same network, seed and batches, the alpha inputs zero) on the
same test windows: the per-window difference of each metric, its mean with an interval
clustered by episode, and the smallest difference the run could have detected (80 % power
at the 5 % level: 2.8 standard errors).
"""

from __future__ import annotations

import csv
import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..io import atomic_dir, atomic_write_text, content_key, is_temp
from ..layout import Layout
from .examples import example_windows
from .metrics import METRICS, clustered_mean, forecast_metrics
from .models import MODELS
from .probe import probe_markdown, scene_probe
from .task import Task, count_windows, load_windows, slices, where_of

__all__ = ["PredictError", "benchmark", "write_table"]

KS = (1, 6)
MDE_SE = 2.8  # standard errors: the smallest effect found with 80 % power at the 5 % level
COLUMNS = ("model", "train", "seed", "slice", "k", "metric", "mean", "lo", "hi", "mde",
           "windows", "episodes", "parameters", "train_windows_per_s")  # fmt: skip
#: training traffics: the whole grid; its inner alphas only (both extremes left out: the
#: windows of cars with an extreme alpha, or beside one, are then unseen personalities);
#: one personality pair, (0.4, 0.4) on the default grid
TRAFFICS = ("all", "inner", "pair")
UNTRAINED = ("cv",)  # models whose forecast does not depend on the training windows


PROBE_TITLE = (
    "Counterfactual probe (test scenes, all levels): slope and correlation of the forecast "
    "progress on the recorded one as the other car's alpha changes, and the share of runs "
    "ordered alike; mean [95 % t interval over scenes]"
)


class PredictError(ValueError):
    """A benchmark request that cannot run: the message names what and how to fix it."""


def traffic_filter(traffic: str, grid: Sequence[float]) -> dict[str, Any]:
    """The loader filter of a training traffic (:data:`TRAFFICS`) on the alpha ``grid``."""
    g = sorted(grid)
    if traffic == "all":
        return {}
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
    cache: str | os.PathLike[str] | None = "default",
) -> tuple[list[dict[str, Any]], dict[str, Any]]:  # fmt: skip
    """Rows of the table (:data:`COLUMNS`) and a record of the run (windows, timings).
    Every trained network is kept in ``cache`` (default ``DIR/predict/models``; None: not
    kept), one folder per model, keyed by what it was trained on (the model, its seed and
    epochs, the task, the training filter and window count, the dataset's files and the
    package version): a rerun loads it instead of training, and gives the same rows.
    ``policy``: the cars whose windows are used (None: every car of the dataset);
    ``train_policy``: other cars to train on (cross-traffic: trained on the rule drivers,
    scored on the learned population, say), else ``policy``'s. ``traffics``: the training
    traffics (:data:`TRAFFICS`), each trained on the same number of windows (the fewest any
    of them has, at most ``max_train``) and scored on the same test windows."""
    unknown = [m for m in models if m not in MODELS]
    if unknown:
        raise PredictError(f"--model: unknown {unknown}; use {', '.join(MODELS)}")
    bad = [t for t in traffics if t not in TRAFFICS]
    if bad or not traffics:
        raise PredictError(f"--train-traffic: unknown {bad}; use {', '.join(TRAFFICS)}")
    say = progress or (lambda _t: None)
    task = task or Task()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    grid = _grid(root)
    wheres = {t: where_of("train", levels, train_policy or policy) | traffic_filter(t, grid)
              for t in traffics}  # fmt: skip
    try:
        counts = {t: count_windows(root, task, w) for t, w in wheres.items()}
        empty = [t for t, n in counts.items() if n == 0]
        if empty:
            raise ValueError(f"{root}: no windows where {wheres[empty[0]]} (train traffic "
                             f"{empty[0]})")  # fmt: skip
        n_train = min(max_train, *counts.values())
        trains = {t: load_windows(root, task, w, n_train, 0) for t, w in wheres.items()}
        test = load_windows(root, task, where_of("test", levels, policy), max_test, 1)
    except ValueError as err:
        raise PredictError(f"{err}; build a dataset with train and test episodes there") from None
    say(f"{n_train:,} train windows per traffic ({', '.join(traffics)}) and {len(test):,} test "
        f"windows ({time.perf_counter() - t0:.0f} s)")  # fmt: skip
    cuts = slices(test, within_m, grid)
    folder = None if cache is None else (Layout(root).predict_models if cache == "default"
                                         else Path(cache))  # fmt: skip
    data = _data_key(root)
    rows: list[dict[str, Any]] = []
    scored: dict[tuple[str, int, str], dict[int, dict[str, np.ndarray]]] = {}
    fitted: dict[tuple[str, int], Any] = {}
    for traffic, train in trains.items():
        for name in models:
            if traffic != traffics[0] and name in UNTRAINED:
                continue  # the same forecast whatever it is trained on
            for seed in seeds if name.startswith("mlp") else seeds[:1]:
                model = MODELS[name](max(KS))
                if hasattr(model, "epochs"):
                    model.epochs = epochs
                t1 = time.perf_counter()
                key = content_key({"model": name, "seed": seed, "recipe": _recipe(model),
                                   "task": vars(task), "train": _jsonable(wheres[traffic]),
                                   "windows": n_train, "data": data})  # fmt: skip
                job = None if folder is None else folder / f"{name}-s{seed}-{traffic}-{key}"
                loaded = _fit(model, train, seed, job)
                pred, prob = model.predict(test)
                per_k = {k: forecast_metrics(pred, prob, test.future, k) for k in KS
                         if k <= pred.shape[1]}  # fmt: skip
                scored[(name, seed, traffic)] = per_k
                if traffic == traffics[0]:
                    fitted[(name, seed)] = model
                wps = getattr(model, "windows_per_s", float("nan"))
                say(f"{name} seed {seed} (train traffic {traffic}): {model.parameters:,} "
                    f"parameters, {time.perf_counter() - t1:.1f} s"
                    + (" (trained before: loaded)" if loaded else "")
                    + (f", {wps:,.0f} train windows/s" if wps == wps else ""))  # fmt: skip
                for k, mets in per_k.items():
                    for cut, keep in cuts.items():
                        for metric in METRICS:
                            iv = clustered_mean(mets[metric][keep], test.episode[keep])
                            rows.append(_row(name, seed, cut, k, metric, iv, model.parameters,
                                             wps, traffic))  # fmt: skip
    # paired by seed on the same test windows: the alpha input, and every two training
    # traffics (the later listed minus the earlier)
    pairs = [(("mlp+alpha", t), ("mlp", t), "mlp+alpha - mlp", t) for t in traffics]
    pairs += [((name, tb), (name, ta), f"{name} - {name}", f"{tb} - {ta}")
              for i, ta in enumerate(traffics) for tb in traffics[i + 1:]
              for name in models if name not in UNTRAINED]  # fmt: skip
    for (ma, ta), (mb, tb), label, traffic in pairs:
        for seed in seeds:
            a, b = scored.get((ma, seed, ta)), scored.get((mb, seed, tb))
            if a is None or b is None:
                continue
            for k in a:
                for cut, keep in cuts.items():
                    for metric in METRICS:
                        diff = a[k][metric][keep] - b[k][metric][keep]
                        iv = clustered_mean(diff, test.episode[keep])
                        rows.append(_row(label, seed, cut, k, metric, iv, 0, float("nan"),
                                         traffic))  # fmt: skip
    t2 = time.perf_counter()
    scene_where = {k: v for k, v in where_of("test", levels, policy).items()
                   if k not in ("split", "counterfactual")}  # fmt: skip
    probe = scene_probe(root, task, scene_where, fitted)
    if probe:
        say(f"counterfactual probe: {probe[0]['windows']:,} scene windows, "
            f"{time.perf_counter() - t2:.1f} s")  # fmt: skip
    examples = example_windows(test, fitted, within_m=within_m)  # for the report's figures
    record = {"probe": probe, "train_windows": n_train, "test_windows": len(test),
              "test_episodes": int(len(np.unique(test.episode))), "task": vars(task),
              "levels": list(levels or []), "policy": policy, "within_m": within_m,
              "train_policy": train_policy or policy, "traffics": list(traffics),
              "train_filters": {t: _jsonable(w) for t, w in wheres.items()},
              "examples": examples,
              "seconds": time.perf_counter() - t0, "epochs": epochs}  # fmt: skip
    return rows, record


def _data_key(root: str | os.PathLike[str]) -> str:
    """The dataset's files (path and sha256 of every manifest entry) and the code that
    makes and trains a model (the sha256 of the windows' and the models' modules), as a
    content key: a model trained on other data or by other code is not reused."""
    from ..data.dataset import Dataset
    from ..io import sha256_file
    from . import models, task

    files = sorted((str(e.get("path")), str(e.get("sha256")))
                   for e in Dataset(root, schema=False).entries if isinstance(e, dict))  # fmt: skip
    code = [sha256_file(m.__file__) for m in (models, task)]
    return content_key({"files": files, "code": code})


def _recipe(model: Any) -> dict[str, Any]:
    """A model's settings (its hyper-parameters: modes, hidden width, epochs, batch, step
    size, inputs), without what fitting it measures."""
    measured = ("parameters", "windows_per_s")
    return {k: v for k, v in sorted(vars(model).items())
            if isinstance(v, (int, float, str, bool)) and k not in measured}  # fmt: skip


def _jsonable(where: dict[str, Any]) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in where.items()}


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
         traffic: str = "all"):  # fmt: skip
    return {"model": model, "train": traffic, "seed": seed, "slice": cut, "k": k,
            "metric": metric, "mean": iv.mean, "lo": iv.lo, "hi": iv.hi, "mde": MDE_SE * iv.se,
            "windows": iv.n, "episodes": iv.clusters, "parameters": params,
            "train_windows_per_s": wps}  # fmt: skip


def table_markdown(rows: list[dict[str, Any]], cut: str = "all") -> str:
    """The rows of one slice as a Markdown table: a row per model, seed and K, a column per
    metric (mean [95 % interval]); the paired rows with the smallest detectable effect."""
    keyed: dict[tuple, dict[str, dict]] = {}
    for r in rows:
        if r["slice"] == cut:
            key = (r["model"], r.get("train", "all"), r["seed"], r["k"])
            keyed.setdefault(key, {})[r["metric"]] = r
    head = "| model | train | seed | K | " + " | ".join(METRICS) + " | windows (episodes) |"
    out = [head, "|" + "---|" * (len(METRICS) + 5)]
    for (model, train, seed, k), m in keyed.items():
        cells = []
        for metric in METRICS:
            r = m[metric]
            cell = f"{r['mean']:.3f} [{r['lo']:.3f}, {r['hi']:.3f}]"
            if " - " in model:
                cell += f" (mde {r['mde']:.3f})"
            cells.append(cell)
        any_r = next(iter(m.values()))
        out.append(f"| {model} | {train} | {seed} | {k} | " + " | ".join(cells)
                   + f" | {any_r['windows']:,} ({any_r['episodes']:,}) |")  # fmt: skip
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
    if record.get("probe"):
        text += "\n" + PROBE_TITLE + "\n\n" + probe_markdown(record["probe"])
    atomic_write_text(md, text)
    doc = {"record": record, "rows": rows}
    atomic_write_text(js, json.dumps(doc, indent=1, allow_nan=True) + "\n")
    return [csv_path, md, js]
