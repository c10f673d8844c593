"""The report's diversity section (``data.diversity``): per level and labelled policy, a
table of recoverability and divergences, the per-alpha style histograms and the
classifier's confusion matrix; the numbers also go to ``report/diversity.json``."""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ...data.diversity import STEP_FEATURES  # noqa: E402
from ...data.paired import TEXT_HEADERS, TEXT_LEGEND, text_rows  # noqa: E402
from .figures import _save, _write_text  # noqa: E402
from .html import _e, _img, _table, fmt_number  # noqa: E402

DIVERSITY_JSON = "diversity.json"


def _num(x: float | None) -> str:
    return "–" if x is None or x != x else fmt_number(x)


def summary_rows(report: dict) -> list[dict]:
    """One row per (level, policy): the figures a reader compares across datasets."""
    rows = []
    for level, policies in report.get("levels", {}).items():
        for policy, d in policies.items():
            rc, st = d["recoverability"], d["styles"]
            ri = d.get("recoverability_interaction") or {}
            jsd = [f["jsd_extremes"] for f in st.values()]
            floor = [f["jsd_noise_floor"] for f in st.values()]
            neighbours = [x for f in st.values() for x in f["jsd_neighbours"]]
            rates = d["rates"]
            alphas = sorted(rates, key=float)
            rows.append(
                {
                    "level": int(level),
                    "policy": policy,
                    "alphas": len(rc.get("classes", [])),
                    "cars_train": rc.get("cars_train", 0),
                    "cars_test": rc.get("cars_test", 0),
                    "accuracy": rc.get("accuracy", math.nan),
                    "accuracy_lo": rc.get("accuracy_lo", math.nan),
                    "accuracy_hi": rc.get("accuracy_hi", math.nan),
                    "chance": rc.get("chance", math.nan),
                    "mae_alpha": rc.get("mae_alpha", math.nan),
                    "accuracy_interaction": ri.get("accuracy", math.nan),
                    "accuracy_interaction_lo": ri.get("accuracy_lo", math.nan),
                    "accuracy_interaction_hi": ri.get("accuracy_hi", math.nan),
                    "jsd_extremes": float(np.nanmean(jsd)) if jsd else math.nan,
                    "jsd_neighbours": float(np.nanmean(neighbours)) if neighbours else math.nan,
                    "jsd_noise_floor": float(np.nanmean(floor)) if floor else math.nan,
                    "collision_low": rates[alphas[0]]["collision"] if alphas else math.nan,
                    "collision_high": rates[alphas[-1]]["collision"] if alphas else math.nan,
                }
            )
    return rows


def styles_figure(styles: dict, title: str):
    """One panel per per-step feature: its distribution for each alpha."""
    names = [n for n in STEP_FEATURES if n in styles]
    cols = 3
    rows = max(1, math.ceil(len(names) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(11, 3.0 * rows), squeeze=False)
    cmap = plt.get_cmap("coolwarm")
    for ax, name in zip(axes.flat, names, strict=False):
        f = styles[name]
        edges = np.asarray(f["edges"])
        centres = 0.5 * (edges[1:] + edges[:-1])
        alphas = sorted(f["histograms"], key=float)
        for a in alphas:
            h = np.asarray(f["histograms"][a], float)
            if h.sum() > 0:
                ax.plot(centres, h / h.sum(), color=cmap(float(a)), lw=1.4, label=f"α {a}")
        ax.set_title(f"{name} [{f['unit']}]  JSD(α min, α max) {_num(f['jsd_extremes'])}",
                     fontsize=9)  # fmt: skip
        ax.set_ylabel("share of steps", fontsize=8)
        ax.tick_params(labelsize=8)
    for ax in list(axes.flat)[len(names) :]:
        ax.axis("off")
    if names:
        axes.flat[0].legend(fontsize=7, ncol=2)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return fig


def confusion_figure(rc: dict, title: str):
    """The classifier's confusion matrix (rows: true alpha, columns: predicted), row-normalised."""
    m = np.asarray(rc["confusion"], float)
    share = m / np.maximum(m.sum(1, keepdims=True), 1)
    labels = [f"{a:g}" for a in rc["classes"]]
    fig, ax = plt.subplots(figsize=(4.6, 4.0))
    im = ax.imshow(share, cmap="Blues", vmin=0, vmax=1)
    for i in range(len(labels)):
        for j in range(len(labels)):
            ax.text(j, i, f"{share[i, j]:.2f}", ha="center", va="center", fontsize=7,
                    color="white" if share[i, j] > 0.5 else "black")  # fmt: skip
    ax.set_xticks(range(len(labels)), labels)
    ax.set_yticks(range(len(labels)), labels)
    ax.set_xlabel("predicted α")
    ax.set_ylabel("true α")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    return fig


def diversity_section(out: Path, report: dict, written: set[str]) -> str:
    """HTML of the diversity section; writes its figures and ``diversity.json`` into ``out``."""
    _write_text(out / DIVERSITY_JSON, json.dumps(report, indent=1, sort_keys=True) + "\n")
    written.add(DIVERSITY_JSON)
    rows = summary_rows(report)
    parts = ['<section id="diversity"><h2>Diversity</h2>']
    if not rows:
        parts.append('<p class="note">No cars with a personality (policies pemn, rule): '
                     "nothing to measure.</p></section>")  # fmt: skip
        return "\n".join(parts)
    parts.append(
        '<p class="lead">Can a car\'s α be told from its own driving in one episode? A '
        "logistic regression on per-car driving features, fitted on the train split's cars, "
        "predicts the test split's (accuracy with its 95% Wilson interval, against chance). "
        "JSD: Jensen-Shannon divergence (base 2, 0 … 1) of per-step speed, acceleration, yaw "
        "rate, nearest-object distance, time-to-collision and road-edge clearance, between "
        "the extreme alphas and between neighbouring ones, averaged over the features; the "
        "noise floor is the divergence between two halves of one α's episodes. The "
        "interaction-only accuracy leaves out the speed, acceleration and jerk features and "
        "the time to finish, which the personality prior's cruise speed sets. "
        f"All numbers: <code>{DIVERSITY_JSON}</code>.</p>"
    )
    table = [
        [
            (str(r["level"]), False),
            (r["policy"], False),
            (f"{r['cars_train']} / {r['cars_test']}", True),
            (f"{_num(r['accuracy'])} [{_num(r['accuracy_lo'])}, {_num(r['accuracy_hi'])}]", True),
            (_num(r["chance"]), True),
            (_num(r["mae_alpha"]), True),
            (
                f"{_num(r['accuracy_interaction'])} [{_num(r['accuracy_interaction_lo'])}, "
                f"{_num(r['accuracy_interaction_hi'])}]",
                True,
            ),
            (_num(r["jsd_extremes"]), True),
            (_num(r["jsd_neighbours"]), True),
            (_num(r["jsd_noise_floor"]), True),
            (f"{_num(r['collision_low'])} → {_num(r['collision_high'])}", True),
        ]
        for r in rows
    ]
    parts.append(
        _table(
            [
                "level",
                "policy",
                "cars train / test",
                "α accuracy [95% CI]",
                "chance",
                "α mean abs. error",
                "α accuracy, interaction only",
                "JSD α min–max",
                "JSD neighbours",
                "JSD noise floor",
                "collision α min → max",
            ],  # fmt: skip
            table,
            "diversity",
            "Personality recoverability and style divergence per level and policy (test split).",
        )
    )
    parts.append(learned_vs_rule_section(report.get("learned_vs_rule") or {}))
    parts.append(paired_section(report.get("paired") or {}))
    for level, policies in report["levels"].items():
        for policy, d in policies.items():
            tag = f"level{level}_{policy}"
            if d["styles"]:
                name = f"{tag}_styles.png"
                _save(styles_figure(d["styles"], f"Level {level}, {policy}: per-step styles "
                                    "by α (test split)"), out / name)  # fmt: skip
                written.add(name)
                parts.append(_img(name, f"Level {level} {policy} per-step distributions by alpha",
                                  f"Level {level}, <code>{_e(policy)}</code>: the distribution "
                                  "of each per-step quantity for each α.", out))  # fmt: skip
            if d["recoverability"].get("confusion"):
                name = f"{tag}_confusion.png"
                _save(confusion_figure(d["recoverability"], f"Level {level}, {policy}: α from "
                                       "driving (test cars)"), out / name)  # fmt: skip
                written.add(name)
                parts.append(_img(name, f"Level {level} {policy} confusion matrix of the alpha "
                                  "classifier", "Rows: a car's true α; columns: the α predicted "
                                  "from its driving (share of the row).", out))  # fmt: skip
    parts.append("</section>")
    return "\n".join(parts)


def paired_section(effects: dict) -> str:
    """HTML of the paired effect of personality (``data.paired``), or a note that the dataset
    has no counterfactual scenes."""
    rows = text_rows(effects)
    head = '<h3 id="paired">Personality with the scene held fixed</h3>'
    if not rows:
        return (f'{head}<p class="note">No counterfactual scenes of a personality policy '
                "(generation.counterfactual.scenes: 0): nothing to pair.</p>")  # fmt: skip
    lead = (
        '<p class="lead">Each counterfactual scene is one map and start state driven by every '
        "personality pair, so changing one car's α while the other's stays shows the change's "
        "effect alone. " + _e(TEXT_LEGEND) + ".</p>"
    )
    cells = [[(c, i >= 3) for i, c in enumerate(r)] for r in rows]
    caption = "The paired effect of one car's α (counterfactual scenes)."
    return head + lead + _table(list(TEXT_HEADERS), cells, "paired", caption)


def learned_vs_rule_section(lvr: dict) -> str:
    """HTML: can a learned car be told from a rule-driver car of the same alpha? ('' when no
    level has both.)"""
    rows = []
    for level, d in lvr.items():
        if "all" not in d:
            continue
        cells = [(str(level), False), (f"{d['cars_train']} / {d['cars_test']}", True)]
        for k in ("all", "interaction"):
            x = d[k]
            cells.append((f"{_num(x['balanced_accuracy'])} [{_num(x['lo'])}, {_num(x['hi'])}]",
                          True))  # fmt: skip
        rows.append(cells)
    if not rows:
        return ""
    lead = ('<p class="lead">Can a learned (PeMN) car be told from a rule-driver car of the '
            "same α? A logistic regression on its features and its α, fitted on the train "
            "split's cars of both, scored on the test split's: balanced accuracy (chance "
            "0.5) with a 95% interval.</p>")  # fmt: skip
    table = _table(["level", "cars train / test", "balanced accuracy, all features",
                    "interaction features only"], rows, "learned-vs-rule",
                   "Learned versus rule-driver cars of the same α (test split).")  # fmt: skip
    return '<h3 id="learned-vs-rule">Learned or rule driver?</h3>' + lead + table
