"""The report's Table 1 section: the ego's results (``ego/table.csv``) against the paper's."""

from __future__ import annotations

import csv
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from ... import layout  # noqa: E402
from ...ego.table import (  # noqa: E402
    PAPER_TABLE1,
    TextTable,
    _groups,
    ablation_tables,
    comparison_tables,
    cross_play_tables,
    is_personality,
    label,
    table1_tables,
)
from .figures import _save  # noqa: E402
from .html import _e, _img, _table  # noqa: E402
from .tables import DPI  # noqa: E402

# ---------------------------------------------------------------------- ego: Table 1
EGO_TABLE = Path(layout.EGO_TABLE)  # where ``pemn-datagen ego eval`` writes by default
EGO_FIGURE = "ego_table1.png"
EGO_METRICS = ("success", "safety", "efficiency")
#: the columns of ``ego/table.csv`` the section reads
STUDY_COLUMNS = ("level", "traffic", "method", "mode", "episodes", "seeds", "train_traffic",
                 "success_by_seed", *EGO_METRICS)  # fmt: skip
# the paper's Table 1: "Ours" means over the six personality rows (L1 0.855, L3 0.620, ...)
PAPER_OURS = {lv: float(np.mean(m["ours"][:6])) for lv, m in PAPER_TABLE1.items()}


def ego_rows(root: Path) -> list[dict] | None:
    """The rows of ``root/ego/table.csv`` (``pemn-datagen ego eval``), or None if absent."""
    path = root / EGO_TABLE
    if not path.is_file():
        return None
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        missing = set(STUDY_COLUMNS) - set(reader.fieldnames or ())
        if missing:
            raise ValueError(
                f"{path}: missing columns {sorted(missing)} (run pemn-datagen ego eval again)"
            )
        return list(reader)


def ego_means(rows: list[dict]) -> dict[tuple[int, str], dict[str, float]]:
    """Per (level, row label such as "ours (replay)"), levels in order: each metric's mean
    over the personality traffic."""
    out = {}
    for lv in sorted({int(r["level"]) for r in rows}):
        for (m, mode), rs in _groups([r for r in rows if int(r["level"]) == lv]).items():
            pers = [r for r in rs if is_personality(str(r["traffic"]))]
            if pers:
                out[(lv, label(m, mode))] = {
                    k: float(np.mean([float(r[k]) for r in pers])) for k in EGO_METRICS
                }
    return out


def ego_figure(means: dict[tuple[int, str], dict[str, float]]) -> Figure:
    """Figure 8's metrics: per level, each method's mean over the personality traffic."""
    levels = sorted({lv for lv, _ in means})
    methods = list(dict.fromkeys(m for _, m in means))
    fig, axes = plt.subplots(1, len(EGO_METRICS), figsize=(4.2 * len(EGO_METRICS) + 2.2, 3.4),
                             dpi=DPI)  # fmt: skip
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(levels))
    colors = plt.get_cmap("tab20").colors  # one colour per row, up to 20 rows
    for ax, metric in zip(np.atleast_1d(axes), EGO_METRICS, strict=True):
        for k, m in enumerate(methods):
            val = [means[(lv, m)][metric] if (lv, m) in means else np.nan for lv in levels]
            ax.bar(x + (k - (len(methods) - 1) / 2) * width, val, width, label=m,
                   color=colors[k % len(colors)])  # fmt: skip
        if metric == "success":
            for i, lv in enumerate(levels):
                if lv in PAPER_OURS:
                    ax.plot([i - 0.4, i + 0.4], [PAPER_OURS[lv]] * 2, "k--", lw=1)
        ax.set_xticks(x, [f"L{lv}" for lv in levels])
        ax.set_title(metric)
        ax.grid(axis="y", alpha=0.3)
    np.atleast_1d(axes)[-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.tight_layout()
    return fig


def _html_table(t: TextTable, table_id: str) -> str:
    rows = [[(c, i >= t.names) for i, c in enumerate(r)] for r in t.rows]
    return _table(list(t.headers), rows, table_id, t.caption)


def _ego_section(root: Path, out: Path, written: set[str]) -> str:
    """The Table 1 section, from ``root/ego/table.csv``: the figure, Table 1 per level with
    the paper's rows, and the ablation; empty if there is no table."""
    rows = ego_rows(root)
    if not rows:
        return ""
    evaluation = sorted({r.get("evaluation") or "ordinary" for r in rows})
    title = "Ego policies against the diverse traffic (Table 1)"
    if evaluation != ["ordinary"]:  # ego eval --eval-set: maps of changed levels
        title += f", evaluation {_e(' / '.join(evaluation))}"
    parts = [f'<section id="ego"><h2>{title}</h2>',
             '<p class="lead">From <code>ego/table.csv</code> (<code>pemn-datagen ego eval</code>)'
             ": each method drives the ego car against each background traffic on held-out "
             "maps. Rows: ippo / mappo / mfpo (self-play), the baseline trained by self-play; "
             "ours, the ego trained against the dataset's whole personality grid (replay: its "
             "recorded episodes; reactive: its policies); ego-X, the same ego learner trained "
             "against X only. Every row trained for the same agent-steps from the same warm "
             "start; clone (warm-start) is that warm start untrained. Columns: the background "
             "traffic, a personality's PeMN pair or a baseline. The cells pool the training "
             "seeds; the Wilson intervals of each cell are in the CSV. Safety = 1 - collision "
             "rate; efficiency = (N_success - N_failure) / T, T in minutes.</p>"]  # fmt: skip
    means = ego_means(rows)
    _save(ego_figure(means), out / EGO_FIGURE)
    written.add(EGO_FIGURE)
    parts.append(_img(EGO_FIGURE, "ego metrics per level and method",
                      "Mean over the personality traffic of each metric, per level and method; "
                      "dashed: the paper's Ours success mean.", out))  # fmt: skip
    parts += [_html_table(t, f"ego-level-{t.level}") for t in table1_tables(rows)]
    ablation = ablation_tables(rows)
    if ablation:
        parts.append("<h3>Ablation: what the ego trained against</h3>"
                     '<p class="lead">The same ego learner, budget and warm start; only its '
                     "training traffic differs. Success over the personalities: mean over "
                     "seeds with the 95 % t interval over seeds.</p>")  # fmt: skip
        parts += [_html_table(t, f"ego-ablation-level-{t.level}") for t in ablation]
    cross = cross_play_tables(rows)
    if cross:
        parts.append("<h3>Cross-play: every row against partners no row trained against</h3>"
                     '<p class="lead">Columns: the evaluation partner groups, the held-out '
                     "ones (off the grid, mixed personalities, perturbed and erratic rule "
                     "drivers, another seed's population) after the training traffic; the "
                     "held-out mean is the headline. Then ours minus each row on them, "
                     "paired by seed.</p>")  # fmt: skip
        parts += [_html_table(t, f"ego-crossplay-level-{t.level}") for t in cross]
        parts += [_html_table(t, f"ego-comparisons-level-{t.level}")
                  for t in comparison_tables(rows)]  # fmt: skip
    parts.append("</section>")
    return "\n".join(parts)
