"""The report's Table 1 section: the ego's results (``ego/table.csv``) against the paper's."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np
import polars as pl

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from ...ego.table import PAPER_TABLE1  # noqa: E402
from .figures import _save  # noqa: E402
from .html import _img, _table  # noqa: E402
from .tables import DPI  # noqa: E402

# ---------------------------------------------------------------------- ego: Table 1
EGO_TABLE = Path("ego") / "table.csv"  # where ``pemn-datagen ego eval`` writes by default
EGO_FIGURE = "ego_table1.png"
EGO_METRICS = ("success", "safety", "efficiency")
# the paper's Table 1: "Ours" means over the six personality rows (L1 0.855, L3 0.620, ...)
PAPER_OURS = {lv: float(np.mean(m["ours"][:6])) for lv, m in PAPER_TABLE1.items()}


def ego_rows(root: Path) -> pl.DataFrame | None:
    """The rows of ``root/ego/table.csv`` (``pemn-datagen ego eval``), or None if absent."""
    path = root / EGO_TABLE
    if not path.is_file():
        return None
    df = pl.read_csv(path, schema_overrides={"traffic": pl.Utf8, "method": pl.Utf8,
                                             "mode": pl.Utf8})  # fmt: skip
    missing = {"level", "traffic", "method", "episodes", *EGO_METRICS} - set(df.columns)
    if missing:
        raise ValueError(f"{path}: missing columns {sorted(missing)}")
    if "mode" in df.columns:  # a row is a method in a mode: "ours (replay)"
        df = df.with_columns(pl.format("{} ({})", "method", "mode").alias("method"))
    return df


def ego_means(df: pl.DataFrame) -> pl.DataFrame:
    """Per (level, method): each metric's mean over the personality traffic columns."""
    # personality columns are numbers ("0.0" ... "1.0"); the baselines' are names
    pers = df.filter(pl.col("traffic").cast(pl.Float64, strict=False).is_not_null())
    return (
        pers.group_by("level", "method", maintain_order=True)
        .agg([pl.col(m).mean() for m in EGO_METRICS])
        .sort("level")
    )


def ego_figure(means: pl.DataFrame) -> Figure:
    """Figure 8's metrics: per level, each method's mean over the personality traffic."""
    levels = means["level"].unique().sort().to_list()
    methods = list(dict.fromkeys(means["method"].to_list()))
    fig, axes = plt.subplots(1, len(EGO_METRICS), figsize=(4.2 * len(EGO_METRICS), 3.4), dpi=DPI)
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(levels))
    for ax, metric in zip(np.atleast_1d(axes), EGO_METRICS, strict=True):
        for k, m in enumerate(methods):
            sub = means.filter(pl.col("method") == m)
            val = {r["level"]: r[metric] for r in sub.iter_rows(named=True)}
            ax.bar(x + (k - (len(methods) - 1) / 2) * width, [val.get(lv, np.nan) for lv in levels],
                   width, label=m)  # fmt: skip
        if metric == "success":
            for i, lv in enumerate(levels):
                if lv in PAPER_OURS:
                    ax.plot([i - 0.4, i + 0.4], [PAPER_OURS[lv]] * 2, "k--", lw=1)
        ax.set_xticks(x, [f"L{lv}" for lv in levels])
        ax.set_title(metric)
        ax.grid(axis="y", alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    return fig


def _ego_section(root: Path, out: Path, written: set[str]) -> str:
    """The Table 1 section, from ``root/ego/table.csv``; empty if there is none."""
    df = ego_rows(root)
    if df is None or df.height == 0:
        return ""
    parts = ['<section id="ego"><h2>Ego policies against the diverse traffic (Table 1)</h2>',
             '<p class="lead">From <code>ego/table.csv</code> (<code>pemn-datagen ego eval</code>)'
             ": each method drives the ego car against each background traffic on held-out "
             "maps. Success with its 95 % Wilson interval; safety = 1 - collision rate; "
             "efficiency = (N_success - N_failure) / T, T in minutes.</p>"]  # fmt: skip
    means = ego_means(df)
    _save(ego_figure(means), out / EGO_FIGURE)
    written.add(EGO_FIGURE)
    parts.append(_img(EGO_FIGURE, "ego metrics per level and method",
                      "Mean over the personality traffic of each metric, per level and method; "
                      "dashed: the paper's Ours success mean.", out))  # fmt: skip
    for lv in df["level"].unique().sort().to_list():
        sub = df.filter(pl.col("level") == lv)
        traffic = list(dict.fromkeys(sub["traffic"].to_list()))
        methods = list(dict.fromkeys(sub["method"].to_list()))
        cell = {(r["method"], r["traffic"]): r for r in sub.iter_rows(named=True)}
        rows = []
        for m in methods:
            row = [(m, False)]
            for t in traffic:
                r = cell.get((m, t))
                if r is None:
                    row.append(("–", True))
                elif "success_lo" in r and r["success_lo"] is not None:
                    row.append((f"{r['success']:.2f} [{r['success_lo']:.2f}, "
                                f"{r['success_hi']:.2f}]", True))  # fmt: skip
                else:
                    row.append((f"{r['success']:.2f}", True))
            mr = means.filter((pl.col("level") == lv) & (pl.col("method") == m))
            for metric in EGO_METRICS:
                row.append((f"{mr[metric][0]:.2f}" if mr.height else "–", True))
            rows.append(row)
        paper = PAPER_OURS.get(lv)
        cap = (
            f"Level {lv}: ego success per background traffic, {sub['episodes'].min()} or more "
            "held-out episodes per cell; last columns: means over the personality traffic"
            + (f" (paper's Ours success mean: {paper:.3f})" if paper is not None else "")
        )
        headers = ["method", *traffic, *(f"mean {m}" for m in EGO_METRICS)]
        parts.append(_table(headers, rows, f"ego-level-{lv}", cap))
    parts.append("</section>")
    return "\n".join(parts)
