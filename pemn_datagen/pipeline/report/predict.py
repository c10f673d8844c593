"""The report's prediction section, from ``DIR/predict/table.json`` (``pemn-datagen
predict``): the benchmark's models on the held-out test maps, their minFDE and miss rate by
the focal car's alpha and the other car's, the paired effect of the alpha input, and the
counterfactual probe; empty when the benchmark has not been run."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from ... import layout
from ...predict.task import EXTREME, INNER
from .html import _e, _table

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


def predict_section(root: Path) -> str:
    """HTML of the prediction section ('' without ``predict/table.json``; a note when the
    file cannot be read)."""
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
    first_test = next(iter(record.get("tests") or {}), None)
    if first_test is not None:  # the first test set's rows (each is scored on every one)
        rows = [r for r in rows if r.get("test", first_test) == first_test]
    every = rows
    rows = [r for r in rows if r.get("train", "all") == traffics[0]]
    models = list(dict.fromkeys((r["model"], r["seed"]) for r in rows if " - " not in r["model"]))
    lead = (
        f'<p class="lead">From <code>{_e(str(TABLE))}</code> (<code>pemn-datagen predict'
        "</code>): forecasters trained on "
        f"{record.get('train_windows', 0):,} windows of the train split, scored on "
        f"{record.get('test_windows', 0):,} windows of the held-out test maps "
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
            "predict-paired", "The alpha input's paired effect: the same network, seed and "
            "test windows with and without every car's true alpha.",
        ))  # fmt: skip
    versus = [r for r in every if " - " in r.get("train", "") and r["metric"] == "min_fde"
              and r["slice"] in ("all", EXTREME, INNER)]  # fmt: skip
    if versus:
        parts.append(_differences(
            versus, [("model", lambda r: r["model"].split(" - ")[0]),
                     ("train traffics", lambda r: r["train"])],
            "predict-traffic", "Training traffic, minFDE: the same network and seed trained on "
            "as many windows of each traffic, on the same test windows (positive: the first "
            "named is worse). inner leaves out both extreme alphas; pair is one personality pair.",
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
    parts.append("</section>")
    return "\n".join(parts)
