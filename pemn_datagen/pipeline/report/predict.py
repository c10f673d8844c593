"""The report's prediction section, from ``DIR/predict/table.json`` (``pemn-datagen
predict``): the benchmark's models on the held-out test maps, their minFDE and miss rate by
the focal car's alpha and the other car's, the paired effect of the alpha input, and the
counterfactual probe, and example test windows drawn with every model's modes; empty when
the benchmark has not been run."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from ... import layout  # noqa: E402
from ...predict.task import EXTREME, GIVE_WAY_S, INNER  # noqa: E402
from .figures import _fmt_alpha, _save  # noqa: E402
from .html import _e, _img, _table  # noqa: E402

TABLE = Path(layout.PREDICT_TABLE).with_suffix(".json")
METRICS = ("min_ade", "min_fde", "miss_rate", "brier_min_fde")


def _load(root: Path) -> tuple[list[dict], dict] | None:
    try:
        doc = json.loads((root / TABLE).read_text(encoding="utf-8"))
        rows, record = doc["rows"], doc["record"]
        if not isinstance(rows, list) or not isinstance(record, dict):
            return None
        return [r for r in rows if isinstance(r, dict)], record
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _ci(r: dict | None) -> str:
    if r is None or not isinstance(r.get("mean"), (int, float)) or math.isnan(r["mean"]):
        return "–"
    return f"{r['mean']:.3f} [{r['lo']:.3f}, {r['hi']:.3f}]"


def _by(rows: list[dict], **want: Any) -> dict[tuple, dict]:
    return {
        (r["model"], r["seed"], r["k"], r["slice"], r["metric"]): r
        for r in rows
        if all(r.get(k) == v for k, v in want.items())
    }


def _differences(rows: list[dict], names: list[tuple[str, Any]], table_id: str,
                 caption: str) -> str:  # fmt: skip
    """A table of paired-difference rows: the ``names`` columns (header, value of a row),
    then seed, K, slice, the difference with its interval and the smallest detectable."""
    headers = [h for h, _ in names] + ["seed", "K", "slice", "difference [95 %]",
                                       "smallest detectable"]  # fmt: skip
    cells = [[(get(r), False) for _, get in names]
             + [(str(r["seed"]), True), (str(r["k"]), True), (r["slice"], False),
                (_ci(r), True), (f"{r['mde']:.3f}", True)] for r in rows]  # fmt: skip
    return _table(headers, cells, table_id, caption)


def _alpha(v: Any) -> str:
    return _fmt_alpha(float("nan") if v is None else float(v))


def _title(ex: dict) -> str:
    fork = " · give-way fork" if ex.get("fork") else ""
    return (f"Level {ex['level']} · α {_alpha(ex.get('alpha'))}, other car's α "
            f"{_alpha(ex.get('other_alpha'))} · episode {ex['episode_id']} · step "
            f"{ex['step']}{fork}")  # fmt: skip


def example_figure(ex: dict) -> Figure:
    """One example window (:func:`~pemn_datagen.predict.examples.example_windows`) in the
    focal car's frame: road-edge pieces and obstacles in grey, the other cars' histories,
    the focal car's history in black and its recorded future dashed, each model's modes in
    its colour with opacity and width by probability, the top mode's probability at its
    end. The view: the focal car's history, future and forecasts, padded by 4 m, at
    least 20 m x 12 m, at one scale on both axes."""
    pts = [np.asarray(ex["history"], float).reshape(-1, 2),
           np.asarray(ex["future"], float).reshape(-1, 2)]  # fmt: skip
    pts += [np.asarray(f["modes"], float).reshape(-1, 2) for f in ex.get("forecasts") or []]
    allpts = np.concatenate(pts)
    lo, hi = allpts.min(axis=0) - 4.0, allpts.max(axis=0) + 4.0
    mid, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, [10.0, 6.0])
    axes_w = 6.0  # [in] the panel, a legend of 3 in beside it
    axes_h = float(np.clip(axes_w * half[1] / half[0], 1.2, 6.0))
    fig, ax = plt.subplots(figsize=(axes_w + 3.0, axes_h + 1.0), layout="constrained")
    try:
        _draw_example(ax, ex)
    except Exception:
        plt.close(fig)
        raise
    ax.set_xlim(mid[0] - half[0], mid[0] + half[0])
    ax.set_ylim(mid[1] - half[1], mid[1] + half[1])
    ax.set_aspect("equal", adjustable="box")
    return fig


def _draw_example(ax: Any, ex: dict) -> None:
    for piece in ex.get("map_polylines") or []:
        p = np.asarray(piece, float)
        ax.plot(p[:, 0], p[:, 1], "-", color="0.6", lw=1.0, zorder=1)
    for box in ex.get("obstacles") or []:
        ax.add_patch(Polygon(np.asarray(box, float), closed=True, fc="0.8", ec="0.5", lw=0.6,
                             zorder=1))  # fmt: skip
    for nb in ex.get("neighbours") or []:
        p = np.asarray(nb["history"], float)
        ax.plot(p[:, 0], p[:, 1], "-", color="tab:brown", lw=1.2, zorder=3)
        ax.plot(*p[-1], "o", color="tab:brown", ms=4, zorder=3)
    hist, fut = np.asarray(ex["history"], float), np.asarray(ex["future"], float)
    ax.plot(hist[:, 0], hist[:, 1], "-", color="k", lw=2.2, zorder=5)
    ax.plot(fut[:, 0], fut[:, 1], "--", color="k", lw=1.4, zorder=5)
    ax.plot(0.0, 0.0, "o", color="k", ms=5, zorder=6)
    handles = [Line2D([], [], color="k", lw=2.2, label="history (2 s)"),
               Line2D([], [], color="k", lw=1.4, ls="--", label="recorded future")]  # fmt: skip
    if ex.get("neighbours"):
        handles.append(Line2D([], [], color="tab:brown", lw=1.2, marker="o", ms=4,
                              label="other cars' histories"))  # fmt: skip
    for j, f in enumerate(ex.get("forecasts") or []):
        colour = f"C{j % 10}"
        modes, prob = np.asarray(f["modes"], float), np.asarray(f["prob"], float)
        top = int(np.argmax(prob))
        for k in np.argsort(prob):  # the most probable drawn last, on top
            share = prob[k] / max(prob[top], 1e-9)
            ax.plot(modes[k, :, 0], modes[k, :, 1], "-", color=colour, lw=0.6 + 2.4 * prob[k],
                    alpha=0.2 + 0.8 * share, zorder=4)  # fmt: skip
        ax.annotate(f"{prob[top]:.2f}", modes[top, -1], xytext=(3, 3), fontsize=7,
                    textcoords="offset points", color=colour, zorder=7)  # fmt: skip
        label = f"{f['model']} (seed {f['seed']}, K = {len(prob)}, top p = {prob[top]:.2f})"
        handles.append(Line2D([], [], color=colour, lw=2.0, label=label))
    if ex.get("obstacles"):
        handles.append(Polygon(np.zeros((3, 2)), fc="0.8", ec="0.5", label="obstacle"))
    ax.set_title(_title(ex), fontsize=9, loc="left")
    ax.tick_params(labelsize=7)
    ax.set_xlabel("x [m] (the focal car's frame: at the origin, facing +x)", fontsize=8)
    ax.set_ylabel("y [m]", fontsize=8)
    ax.figure.legend(handles=handles, fontsize=7, loc="outside right upper", frameon=False)


def _caption(ex: dict) -> str:
    ys, dy = ex.get("yield_step"), ex.get("from_yield_s")
    when = "" if ys is None else f", the episode's give-way at step {ys:g} ({dy:+.1f} s)"
    fork = f" (within {GIVE_WAY_S:g} s: a give-way fork)" if ex.get("fork") else ""
    ref = ex.get("reference") or {}
    spread = ex.get("spread_m")
    return (
        f"{_e(str(ex.get('chosen_as', 'example')).capitalize())}: level {ex['level']}, focal "
        f"α {_alpha(ex.get('alpha'))}, other car's α {_alpha(ex.get('other_alpha'))}, episode "
        f"<code>{_e(ex['episode_id'])}</code>, step {ex['step']}{_e(when)}{fork}; the spread "
        f"of {_e(ref.get('model', '?'))}'s modes "
        f"{'–' if spread is None else f'{spread:.1f} m'}. In the focal car's frame: history "
        "black, recorded future dashed, the top mode's probability at its end."
    )


def _examples(record: dict, out: Path, written: set[str]) -> list[str]:
    """The record's example windows as figures in ``out`` (named in ``written``) and their
    ``<img>`` with a caption; none without examples."""
    shown = [ex for ex in record.get("examples") or [] if isinstance(ex, dict)]
    if not shown:
        return []
    parts = [
        '<h3 id="predict-examples">Example forecasts</h3><p class="lead">A few test windows '
        "chosen by a fixed rule (<code>pemn_datagen.predict.examples</code>): at a give-way "
        "fork, on a free road and interacting away from a fork, each the window of its kind "
        "where the modes of the reference model (the MLP of the lowest minFDE at K = 6) "
        "spread the most; each model's modes drawn with opacity and width by probability.</p>"
    ]
    for j, ex in enumerate(shown, 1):
        name = f"predict_example_{j}.png"
        try:
            caption = _caption(ex)
            _save(example_figure(ex), out / name)
        except (KeyError, TypeError, ValueError, IndexError):
            parts.append(f'<p class="note">Example {j}: unreadable; rerun pemn-datagen '
                         "predict.</p>")  # fmt: skip
            continue
        written.add(name)
        parts.append(_img(name, f"Forecasts of every model for one test window, {_title(ex)}",
                          caption, out))  # fmt: skip
    return parts


def predict_section(root: Path, out: Path | None = None, written: set[str] | None = None) -> str:
    """HTML of the prediction section ('' without ``predict/table.json``; a note when the
    file cannot be read). With ``out`` (the report's folder), the record's example windows
    are drawn there, each figure's name added to ``written``."""
    if not (root / TABLE).exists():
        return ""
    got = _load(root)
    head = '<section id="predict"><h2>Prediction benchmark</h2>'
    if got is None:
        return (
            head + f'<p class="note">{_e(str(TABLE))}: unreadable; rerun pemn-datagen '
            "predict.</p></section>"
        )
    rows, record = got
    traffics = record.get("traffics") or ["all"]
    every = rows  # every test set's: the traffic differences show each
    first_test = next(iter(record.get("tests") or {}), None)
    if first_test is not None:  # the first test set's rows (each is scored on every one)
        rows = [r for r in rows if r.get("test", first_test) == first_test]
    rows = [r for r in rows if r.get("train", "all") == traffics[0]]
    models = list(dict.fromkeys((r["model"], r["seed"]) for r in rows if " - " not in r["model"]))
    lead = (
        f'<p class="lead">From <code>{_e(str(TABLE))}</code> (<code>pemn-datagen predict'
        "</code>): forecasters trained on "
        f"{record.get('train_windows', 0):,} windows of the train split, scored on "
        f"{record.get('test_windows', 0):,} windows of the held-out test maps"
        + (
            f" (the {_e(first_test)} cars', the first of the run's test sets: "
            f"{_e(', '.join(record.get('tests') or {}))})"
            if first_test
            else ""
        )
        + " "
        f"({record.get('test_episodes', 0):,} episodes), 2 s of history, "
        f"{(record.get('task') or {}).get('future', 30) / 10:g} s of future; minADE, minFDE "
        "[m], miss rate (FDE &gt; 2 m) and brier-minFDE at K = 1 and 6, each with a 95 % "
        "interval clustered by episode.</p>"
    )
    parts = [head, lead]
    cells = []
    allr = _by(rows, slice="all")
    for model, seed in models:
        for k in (1, 6):
            if (model, seed, k, "all", "min_fde") not in allr:
                continue
            cells.append(
                [(model, False), (str(seed), True), (str(k), True)]
                + [(_ci(allr.get((model, seed, k, "all", m))), True) for m in METRICS]
            )
    parts.append(
        _table(
            ["model", "seed", "K", *METRICS],
            cells,
            "predict-all",
            "Every test window: mean [95 % interval clustered by episode].",
        )
    )
    # by alpha: the focal car's and the other car's, K = 6
    slices = sorted(
        {r["slice"] for r in rows if r["slice"].startswith(("alpha ", "other alpha "))},
        key=lambda s: (s.startswith("other"), float(s.split()[-1])),
    )
    if slices:
        k6 = _by(rows, k=6)
        grid = []
        for model, seed in models:
            if (model, seed, 6, "all", "min_fde") not in k6:
                continue
            grid.append(
                [(model, False), (str(seed), True)]
                + [(_ci(k6.get((model, seed, 6, s, "min_fde"))), True) for s in slices]
            )
        parts.append(
            _table(
                ["model", "seed", *slices],
                grid,
                "predict-alpha",
                "minFDE [m] at K = 6 by the focal car's alpha and by the nearest other car's.",
            )
        )
    diff = [
        r
        for r in rows
        if " - " in r["model"]
        and r["metric"] in ("min_fde", "miss_rate")
        and r["slice"] in ("all", "give-way fork (+-2 s)", "away from a fork")
    ]
    if diff:
        parts.append(_differences(
            diff, [("paired", lambda r: r["model"]), ("metric", lambda r: r["metric"])],
            "predict-paired", "Paired effects on the same seed and test windows: every car's "
            "true alpha as an input (mlp+alpha), a second head that learns to infer it "
            "(mlp+infer, given no alpha), and the attention trunk in place of the MLP's "
            "(attn: the same inputs, heads and training windows).",
        ))  # fmt: skip
    inferred = [r for r in record.get("alpha_inference") or [] if isinstance(r, dict)]
    if inferred:
        num = lambda v: "–" if not isinstance(v, (int, float)) or v != v else f"{v:.3f}"  # noqa: E731
        parts.append(_table(
            ["model", "train", "test cars", "seed", "MAE", "MAE of the mean guess",
             "correlation", "windows"],
            [[(r.get("model", ""), False), (r.get("train", ""), False),
              (r.get("test", ""), False), (str(r.get("seed", "")), True),
              (num(r.get("mae")), True), (num(r.get("mae_mean_guess")), True),
              (num(r.get("corr")), True), (f"{r.get('windows', 0):,}", True)]
             for r in inferred],
            "predict-infer", "The alpha mlp+infer reads from 2 s of driving: the focal car's, "
            "on the test windows, against guessing the training windows' mean alpha.",
        ))  # fmt: skip
    versus = [r for r in every if " - " in r.get("train", "") and r["metric"] == "min_fde"
              and r["slice"] in ("all", EXTREME, INNER)]  # fmt: skip
    if versus:
        parts.append(_differences(
            versus, [("model", lambda r: r["model"].split(" - ")[0]),
                     ("train traffics", lambda r: r["train"]),
                     ("test cars", lambda r: r.get("test", "all"))],
            "predict-traffic", "Training traffic, minFDE: the same network and seed trained on "
            "as many windows of each traffic, on the same test windows (positive: the first "
            "named is worse). inner leaves out both extreme alphas; pair is one personality "
            "pair; rule, pemn and baselines are the windows of that kind of driver only "
            "(cross-traffic: trained on one kind, tested on another).",
        ))  # fmt: skip
    probe = [
        r for r in record.get("probe") or [] if isinstance(r, dict) and r.get("level") == "all"
    ]
    if probe:
        keyed: dict[tuple, dict] = {}
        for r in probe:
            keyed.setdefault((r["model"], r["seed"]), {})[r["metric"]] = r
        parts.append(
            '<h3 id="predict-probe">Counterfactual probe</h3><p class="lead">On the '
            "counterfactual scenes, each car focal 2 s before the scene's earliest give-way, "
            "the other car's alpha varied with the scene held fixed: the slope of the "
            "forecast progress on the recorded one (1: the forecast moves as far as the car "
            "did; 0: not at all), their correlation, and the share of runs ordered alike; "
            "95 % t intervals over scenes.</p>"
        )
        parts.append(
            _table(
                ["model", "seed", "slope", "correlation", "ordered", "scenes"],
                [
                    [
                        (m, False),
                        (str(s), True),
                        *[(_ci(v.get(k)), True) for k in ("slope", "corr", "ordered")],
                        (str(v["slope"]["scenes"]), True),
                    ]
                    for (m, s), v in keyed.items()
                    if "slope" in v
                ],
                "predict-probe-table",
                "Does the forecast move with the other car's alpha?",
            )
        )
    if out is not None:
        parts += _examples(record, out, written if written is not None else set())
    parts.append("</section>")
    return "\n".join(parts)
