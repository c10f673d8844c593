"""Static HTML report of a dataset directory (``report/index.html`` plus PNG figures).

Per level: success and collision rate over the personality-pair grid, collision rate against
alpha with 95% Wilson intervals, example trajectories of an aggressive and a conservative
pair, and outcome rates by policy kind and split; plus overall tables across levels.

Everything is read lazily from the hive-partitioned Parquet tables with only the needed
columns; the steps and maps tables are read for the few example episodes only.
"""

from __future__ import annotations

import html
import json
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import polars as pl  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.colors import to_rgba  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Polygon, Rectangle  # noqa: E402

from ..io import atomic_output, atomic_write_text  # noqa: E402
from ..scenario import box_corners  # noqa: E402
from ..stats import wilson  # noqa: E402
from .plot import ROLE_COLOURS  # noqa: E402

OUTCOMES = ("goal", "collision", "offroad", "deadlock", "timeout")
PEMN = "pemn"
TAIL_STEPS = 25
CAR_SIZE = (5.0, 2.0)  # default length, width [m] when the agents table has no size columns
DPI = 100
ALPHA_DECIMALS = 4  # personality values are grouped after rounding (float32 in the tables)
SPLIT_ORDER = ("train", "val", "validation", "test")
POLICY_ORDER = (PEMN, "mappo", "ippo", "mfpo", "rule")
_FIGURE_NAME = re.compile(r"^level\d+_[a-z_]+\.png$")

AGENT_COLUMNS: dict[str, Any] = {
    "level": pl.Int32,
    "episode_id": pl.String,
    "agent_id": pl.Int32,
    "role": pl.String,
    "alpha": pl.Float32,
    "policy": pl.String,
    "outcome": pl.String,
    "outcome_step": pl.Int32,
    "split": pl.String,
}
EPISODE_COLUMNS: dict[str, Any] = {
    "level": pl.Int32,
    "episode_id": pl.String,
    "split": pl.String,
    "num_agents": pl.Int32,
    "num_steps": pl.Int32,
    "collision": pl.Boolean,
    "alpha_left": pl.Float32,
    "alpha_right": pl.Float32,
    "policy_left": pl.String,
    "policy_right": pl.String,
    "outcome_left": pl.String,
    "outcome_right": pl.String,
    "min_distance_m": pl.Float32,
    "time_to_pass_s": pl.Float32,
}
STEP_COLUMNS: dict[str, Any] = {
    "episode_id": pl.String,
    "step": pl.Int32,
    "agent_id": pl.Int32,
    "x": pl.Float64,
    "y": pl.Float64,
    "yaw": pl.Float64,
    "speed": pl.Float64,
    "valid": pl.Boolean,
}
MAP_COLUMNS: dict[str, Any] = {
    "episode_id": pl.String,
    "kind": pl.String,
    "feature_id": pl.Int32,
    "xs": pl.List(pl.Float32),
    "ys": pl.List(pl.Float32),
}
SIZE_COLUMNS = (("length", "width"), ("length_m", "width_m"))


# ----------------------------------------------------------------------------- reading


def _scan(root: Path, table: str) -> pl.LazyFrame | None:
    """Lazy scan of one hive-partitioned table, or None when it has no Parquet files: the
    dataset's own files only (``<table>/level=<L>/part-*.parquet``; a file of another name
    put there is not read)."""
    d = root / table
    files = sorted(p for p in d.glob("level=*/part-*.parquet") if p.is_file())
    if not files:
        return None
    return pl.scan_parquet([str(p) for p in files], hive_partitioning=True)


def _project(lf: pl.LazyFrame | None, columns: dict[str, Any]) -> pl.LazyFrame:
    """Select ``columns`` (cast to their types); a missing column becomes nulls."""
    if lf is None:
        return pl.DataFrame(schema=columns).lazy()
    have = lf.collect_schema().names()
    return lf.select(
        [
            (pl.col(c) if c in have else pl.lit(None)).cast(t, strict=False).alias(c)
            for c, t in columns.items()
        ]
    )


def _agent_columns(lf: pl.LazyFrame | None) -> dict[str, Any]:
    """Agent columns to read, plus the car size columns where the table has them."""
    cols = dict(AGENT_COLUMNS)
    if lf is not None:
        have = lf.collect_schema().names()
        for lc, wc in SIZE_COLUMNS:
            if lc in have and wc in have:
                cols[lc] = pl.Float64
                cols[wc] = pl.Float64
                break
    return cols


def _alpha_key(col: str) -> pl.Expr:
    return pl.col(col).cast(pl.Float64).round(ALPHA_DECIMALS)


def pair_agents(agents: pl.DataFrame, episodes: pl.DataFrame) -> pl.DataFrame:
    """Agents (with an outcome) of the PeMN-personality episodes: both cars driven by PeMN
    with a personality. Adds ``a_left``, ``a_right`` (rounded), ``a_own`` and ``a_mean``."""
    pairs = episodes.filter(
        (pl.col("policy_left") == PEMN)
        & (pl.col("policy_right") == PEMN)
        & pl.col("alpha_left").is_not_null()
        & pl.col("alpha_right").is_not_null()
    ).select(
        "level",
        "episode_id",
        _alpha_key("alpha_left").alias("a_left"),
        _alpha_key("alpha_right").alias("a_right"),
    )
    return (
        agents.filter(pl.col("outcome").is_not_null())
        .join(pairs, on=["level", "episode_id"], how="inner")
        .with_columns(
            pl.when(pl.col("role") == "left")
            .then(pl.col("a_left"))
            .when(pl.col("role") == "right")
            .then(pl.col("a_right"))
            .otherwise(_alpha_key("alpha"))
            .alias("a_own"),
            ((pl.col("a_left") + pl.col("a_right")) / 2).round(ALPHA_DECIMALS).alias("a_mean"),
        )
    )


# ----------------------------------------------------------------------------- statistics


def _rate_exprs() -> list[pl.Expr]:
    return [((pl.col("outcome") == o).sum() / pl.len()).cast(pl.Float64).alias(o) for o in OUTCOMES]


def _order_key(value: str | None, order: tuple[str, ...]) -> tuple[int, str]:
    v = value or ""
    return (order.index(v) if v in order else len(order), v)


def outcome_table(agents: pl.DataFrame) -> pl.DataFrame:
    """Agent-level outcome rates by policy kind and split (agents with an outcome)."""
    a = agents.filter(pl.col("outcome").is_not_null()).with_columns(
        pl.col("policy").fill_null("unknown"), pl.col("split").fill_null("unknown")
    )
    t = a.group_by("policy", "split").agg(
        pl.struct("level", "episode_id").n_unique().alias("episodes"),
        pl.len().alias("agents"),
        *_rate_exprs(),
    )
    rows = sorted(
        t.iter_rows(named=True),
        key=lambda r: (_order_key(r["policy"], POLICY_ORDER), _order_key(r["split"], SPLIT_ORDER)),
    )
    return pl.DataFrame(rows, schema=t.schema)


def level_table(agents: pl.DataFrame, episodes: pl.DataFrame) -> list[dict[str, Any]]:
    """One row per level and a last ``all`` row: episode and agent counts, agent outcome
    rates, share of episodes with a collision and the median minimum distance."""
    a = agents.filter(pl.col("outcome").is_not_null())
    pairs = pair_agents(agents, episodes).select("level", "episode_id").unique()
    out = []
    levels = sorted(set(episodes["level"].drop_nulls()) | set(a["level"].drop_nulls()))
    for lv in [*levels, None]:
        ea = a if lv is None else a.filter(pl.col("level") == lv)
        ee = episodes if lv is None else episodes.filter(pl.col("level") == lv)
        pp = pairs if lv is None else pairs.filter(pl.col("level") == lv)
        n = ea.height
        row: dict[str, Any] = {
            "level": "all" if lv is None else str(lv),
            "episodes": ee.height,
            "agents": n,
            "pair_episodes": pp.height,
        }
        for o in OUTCOMES:
            row[o] = (ea["outcome"] == o).sum() / n if n else math.nan
        coll = ee["collision"].drop_nulls()
        row["episode_collision"] = coll.sum() / len(coll) if len(coll) else math.nan
        md = ee["min_distance_m"].drop_nulls()
        row["median_min_distance_m"] = float(md.median()) if len(md) else math.nan
        out.append(row)
    return out


@dataclass
class Grid:
    """Agent-level rates over the (alpha_left, alpha_right) grid; NaN where a cell is empty."""

    alpha_left: np.ndarray  # (R,) row values
    alpha_right: np.ndarray  # (C,) column values
    rate: np.ndarray  # (R, C)
    n: np.ndarray  # (R, C) agents


def pair_grid(pa: pl.DataFrame, outcome: str) -> Grid:
    """Rate of ``outcome`` among the agents of each personality pair (rows alpha_left)."""
    rows = np.array(sorted(pa["a_left"].unique().to_list()), dtype=np.float64)
    cols = np.array(sorted(pa["a_right"].unique().to_list()), dtype=np.float64)
    rate = np.full((len(rows), len(cols)), np.nan)
    n = np.zeros((len(rows), len(cols)), dtype=np.int64)
    g = pa.group_by("a_left", "a_right").agg(
        pl.len().alias("n"), (pl.col("outcome") == outcome).sum().alias("k")
    )
    ri = {v: i for i, v in enumerate(rows.tolist())}
    ci = {v: j for j, v in enumerate(cols.tolist())}
    for r in g.iter_rows(named=True):
        i, j = ri[r["a_left"]], ci[r["a_right"]]
        n[i, j] = r["n"]
        rate[i, j] = r["k"] / r["n"]
    return Grid(rows, cols, rate, n)


def rate_by(pa: pl.DataFrame, key: str, outcome: str = "collision") -> pl.DataFrame:
    """Rate of ``outcome`` by ``key`` with k, n and the Wilson interval (lo, hi)."""
    g = (
        pa.group_by(key)
        .agg(pl.len().alias("n"), (pl.col("outcome") == outcome).sum().alias("k"))
        .sort(key)
    )
    ci = [wilson(k, n) for k, n in zip(g["k"], g["n"], strict=True)]
    return g.with_columns(
        (pl.col("k") / pl.col("n")).alias("rate"),
        pl.Series("lo", [c[0] for c in ci], dtype=pl.Float64),
        pl.Series("hi", [c[1] for c in ci], dtype=pl.Float64),
    )


# ----------------------------------------------------------------------------- writing


def _write_text(path: Path, text: str) -> None:
    atomic_write_text(path, text)


def _save(fig: Figure, path: Path) -> Path:
    """Save a figure as PNG atomically and close it."""
    try:
        with atomic_output(path, durable=False) as tmp:
            fig.savefig(tmp, format="png", dpi=DPI, metadata={"Software": None})
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    return path


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG from its IHDR chunk."""
    with open(path, "rb") as f:
        head = f.read(24)
    if head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise ValueError(f"{path}: not a PNG")
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


# ----------------------------------------------------------------------------- figures


def _fmt_alpha(v: float) -> str:
    return f"{v:.2f}".rstrip("0").rstrip(".") if v == v else "–"


def heatmap_figure(grid: Grid, title: str, cmap: str, label: str) -> Figure:
    """Annotated heatmap (value and n per cell) of a rate over the personality grid."""
    nr, nc = grid.rate.shape
    fig, ax = plt.subplots(figsize=(1.2 + 0.8 * max(nc, 5), 1.0 + 0.66 * max(nr, 5)))
    cm = plt.get_cmap(cmap).with_extremes(bad="0.88")
    im = ax.imshow(
        np.ma.masked_invalid(grid.rate), origin="lower", cmap=cm, vmin=0, vmax=1, aspect="auto"
    )
    for i in range(nr):
        for j in range(nc):
            v = grid.rate[i, j]
            if grid.n[i, j] == 0:
                ax.text(j, i, "–", ha="center", va="center", fontsize=8, color="0.4")
                continue
            r, g, b, _ = cm(v)
            colour = "white" if 0.299 * r + 0.587 * g + 0.114 * b < 0.5 else "black"
            ax.text(
                j,
                i,
                f"{v:.2f}\nn={grid.n[i, j]}",
                ha="center",
                va="center",
                fontsize=7 if max(nr, nc) > 4 else 9,
                color=colour,
                linespacing=1.1,
            )
    ax.set_xticks(range(nc), [_fmt_alpha(v) for v in grid.alpha_right], fontsize=8)
    ax.set_yticks(range(nr), [_fmt_alpha(v) for v in grid.alpha_left], fontsize=8)
    ax.set_xlabel("α right car (columns)", fontsize=9)
    ax.set_ylabel("α left car (rows)", fontsize=9)
    ax.set_title(title, fontsize=10)
    cb = fig.colorbar(im, ax=ax, fraction=0.05, pad=0.03)
    cb.set_label(label, fontsize=8)
    cb.ax.tick_params(labelsize=7)
    fig.tight_layout()
    return fig


def alpha_curve_figure(pa: pl.DataFrame, level: int) -> Figure:
    """Agent collision rate against its own alpha and against the pair's mean alpha."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    top = 0.0
    panels = (("a_own", "own α (1 selfish, 0 cooperative)"), ("a_mean", "pair mean α"))
    for ax, (key, xlabel) in zip(axes, panels, strict=True):
        t = rate_by(pa, key)
        x, p = t[key].to_numpy(), t["rate"].to_numpy()
        lo, hi = t["lo"].to_numpy(), t["hi"].to_numpy()
        ax.fill_between(x, lo, hi, color="0.85", lw=0, label="95% Wilson interval")
        ax.errorbar(
            x,
            p,
            yerr=[np.clip(p - lo, 0, None), np.clip(hi - p, 0, None)],  # rounding
            fmt="o-",
            color="k",
            ms=4,
            lw=1.2,
            capsize=3,
            label="all agents",
        )
        if key == "a_own":
            for role, dx in (("left", -0.015), ("right", 0.015)):
                tr = rate_by(pa.filter(pl.col("role") == role), key)
                if tr.height:
                    ax.plot(
                        tr[key].to_numpy() + dx,
                        tr["rate"].to_numpy(),
                        "s",
                        ms=3.5,
                        color=ROLE_COLOURS[role],
                        alpha=0.8,
                        label=f"{role} cars",
                    )
        for xi, pi, ni in zip(x, p, t["n"].to_numpy(), strict=True):
            ax.annotate(
                f"n={ni}",
                (xi, pi),
                textcoords="offset points",
                xytext=(0, -12),
                ha="center",
                fontsize=6,
                color="0.35",
            )
        top = max(top, float(np.nanmax(hi)) if len(hi) else 0.0)
        ax.set_xlabel(xlabel, fontsize=9)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
        ax.legend(fontsize=7, loc="upper left")
    axes[0].set_ylabel("collision rate (agents)", fontsize=9)
    axes[0].set_ylim(-0.02, min(1.02, max(0.1, top * 1.15)))
    fig.suptitle(f"Level {level}: collision rate against personality", fontsize=10)
    fig.tight_layout()
    return fig


@dataclass
class Track:
    """The valid rows of one car in one episode, ordered by step."""

    agent_id: int
    role: str
    policy: str
    alpha: float
    outcome: str | None
    outcome_step: int | None
    size: tuple[float, float]
    step: np.ndarray
    xy: np.ndarray  # (n, 2)
    yaw: np.ndarray

    def index_at(self, t: int) -> int | None:
        """Row of the car at step ``t`` (its latest row at or before ``t``), or None when it
        has not started yet or has already left the road."""
        if not len(self.step) or t < self.step[0] or t > self.step[-1]:
            return None
        return int(np.searchsorted(self.step, t, side="right") - 1)


def chosen_moment(tracks: list[Track]) -> tuple[int, str]:
    """The step to show: the first collision, else the closest approach of two cars (around
    the pass), else the last recorded step."""
    coll = [
        t.outcome_step
        for t in tracks
        if t.outcome == "collision" and t.outcome_step is not None and t.outcome_step >= 0
    ]
    if coll:
        return int(min(coll)), "collision"
    live = [t for t in tracks if len(t.step)]
    if len(live) >= 2:
        a, b = live[0], live[1]
        common, ia, ib = np.intersect1d(a.step, b.step, return_indices=True)
        if len(common):
            d = np.linalg.norm(a.xy[ia] - b.xy[ib], axis=1)
            return int(common[int(np.argmin(d))]), "closest approach"
    if live:
        return int(max(t.step[-1] for t in live)), "last step"
    return 0, "no valid steps"


def _road_polygon(edges: list[np.ndarray]) -> np.ndarray | None:
    """The drivable area between two road edges as one polygon."""
    if len(edges) != 2 or min(len(e) for e in edges) < 2:
        return None
    a, b = edges
    same_way = np.linalg.norm(a[-1] - b[-1]) < np.linalg.norm(a[-1] - b[0])
    return np.concatenate([a, b[::-1] if same_way else b])


def _box_at(tr: Track, t: int) -> np.ndarray | None:
    """Corners (4, 2) of a car at step ``t``, or None when it is not on the road then."""
    i = tr.index_at(t)
    if i is None:
        return None
    return box_corners(np.array([[*tr.xy[i], tr.yaw[i], *tr.size]]))[0]


def _focus_points(tracks: list[Track], t_star: int) -> list[np.ndarray]:
    """Points of the recent tails and the car boxes at ``t_star`` (for the zoom window)."""
    out = []
    for tr in tracks:
        sel = (tr.step >= t_star - TAIL_STEPS) & (tr.step <= t_star)
        if sel.any():
            out.append(tr.xy[sel])
        c = _box_at(tr, t_star)
        if c is not None:
            out.append(c)
    return out


def _draw_scene(ax: Any, features: pl.DataFrame, tracks: list[Track], t_star: int) -> None:
    """Road, obstacles, faint full paths, fading tails before ``t_star`` and car boxes at
    ``t_star``."""
    edges = []
    for r in features.sort("kind", "feature_id").iter_rows(named=True):
        xs, ys = r["xs"], r["ys"]
        if xs is None or ys is None or not len(xs):
            continue
        pts = np.column_stack([np.asarray(xs, np.float64), np.asarray(ys, np.float64)])
        if r["kind"] == "road_edge":
            edges.append(pts)
            ax.plot(pts[:, 0], pts[:, 1], "-", color="k", lw=1.0, zorder=2)
        elif r["kind"] == "centerline":
            ax.plot(pts[:, 0], pts[:, 1], "--", color="0.6", lw=0.6, zorder=1)
        elif r["kind"] == "obstacle":
            ax.add_patch(Polygon(pts, closed=True, fc="0.35", ec="k", lw=0.6, zorder=3))
    road = _road_polygon(edges)
    if road is not None:
        ax.add_patch(Polygon(road, closed=True, fc="0.93", ec="none", zorder=0))
    for tr in tracks:
        if not len(tr.step):
            continue
        colour = ROLE_COLOURS.get(tr.role, "tab:green")
        ax.plot(tr.xy[:, 0], tr.xy[:, 1], "-", color=colour, lw=0.8, alpha=0.3, zorder=4)
        ax.plot(*tr.xy[0], "o", color=colour, ms=3, alpha=0.6, zorder=4)
        tail = tr.xy[(tr.step >= t_star - TAIL_STEPS) & (tr.step <= t_star)]
        if len(tail) >= 2:
            segs = np.stack([tail[:-1], tail[1:]], axis=1)
            rgba = np.tile(np.array(to_rgba(colour)), (len(segs), 1))
            rgba[:, 3] = np.linspace(0.12, 1.0, len(segs))
            widths = np.linspace(1.0, 2.6, len(segs))
            ax.add_collection(
                LineCollection(segs, colors=rgba, linewidths=widths, capstyle="round", zorder=5)
            )
        c = _box_at(tr, t_star)
        if c is not None:
            ax.add_patch(Polygon(c, closed=True, fc=colour, ec="k", lw=0.7, alpha=0.85, zorder=6))


def example_figure(
    features: pl.DataFrame, tracks: list[Track], t_star: int, title: str, subtitle: str
) -> Figure:
    """Whole road on top, a zoom around the chosen moment below."""
    pts = [
        np.column_stack([np.asarray(r["xs"]), np.asarray(r["ys"])])
        for r in features.iter_rows(named=True)
        if r["xs"]
    ]
    pts += [t.xy for t in tracks if len(t.step)]
    allpts = np.concatenate(pts) if pts else np.zeros((1, 2))
    span = np.ptp(allpts, axis=0) + 1e-6
    fig_w = 11.0
    # zoom window: the recent tails and the boxes, padded, at least 44 m x 10 m
    # zoom window: centred on the cars at the moment, wide enough for their recent tails
    # (up to +-36 m), at least 44 m x 10 m
    focus = _focus_points(tracks, t_star)
    fp = np.concatenate(focus) if focus else allpts
    boxes = [c for c in (_box_at(t, t_star) for t in tracks) if c is not None]
    centre = np.concatenate(boxes).mean(axis=0) if boxes else (fp.min(0) + fp.max(0)) / 2
    half = np.clip(np.abs(fp - centre).max(axis=0) + [6.0, 3.0], [22.0, 5.0], [36.0, 30.0])
    lo, hi = centre - half, centre + half
    # axes heights from the data aspect, plus room for each title, tick labels and x label
    margin = 0.62
    over_h = float(np.clip(0.95 * fig_w * span[1] / span[0], 0.5, 4.0))
    zoom_h = float(np.clip(0.95 * fig_w * half[1] / half[0], 1.0, 5.0))
    fig = plt.figure(figsize=(fig_w, over_h + zoom_h + 2 * margin + 0.35), layout="constrained")
    gs = fig.add_gridspec(2, 1, height_ratios=[over_h + margin, zoom_h + margin])
    ax0, ax1 = fig.add_subplot(gs[0]), fig.add_subplot(gs[1])
    _draw_scene(ax0, features, tracks, t_star)
    ax0.set_aspect("equal", adjustable="box")
    ax0.set_xlim(allpts[:, 0].min() - 2, allpts[:, 0].max() + 2)
    ax0.set_ylim(allpts[:, 1].min() - 2, allpts[:, 1].max() + 2)
    ax0.set_title(title, fontsize=10, loc="left")
    _draw_scene(ax1, features, tracks, t_star)
    ax1.set_xlim(lo[0], hi[0])
    ax1.set_ylim(lo[1], hi[1])
    ax1.set_aspect("equal", adjustable="box")
    ax1.set_title(subtitle, fontsize=9, loc="left")
    for ax in (ax0, ax1):
        ax.tick_params(labelsize=7)
        ax.set_xlabel("x [m]", fontsize=8)
        ax.set_ylabel("y [m]", fontsize=8)
    handles = [
        Line2D(
            [],
            [],
            color=ROLE_COLOURS.get(t.role, "tab:green"),
            lw=2.5,
            label=f"{t.role} car · {t.policy} · α={_fmt_alpha(t.alpha)} → {t.outcome}",
        )
        for t in tracks
    ]
    if (features["kind"] == "obstacle").any():
        handles.append(Polygon(np.zeros((3, 2)), fc="0.35", ec="k", label="obstacle"))
    fig.legend(
        handles=handles, loc="outside lower center", ncol=len(handles), fontsize=8, frameon=False
    )
    fig.draw_without_rendering()  # settle the layout: the zoom's limits as drawn
    (x0, x1), (y0, y1) = ax1.get_xlim(), ax1.get_ylim()
    ax0.add_patch(
        Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="tab:orange", lw=1.0, ls=":", zorder=7)
    )
    return fig


# ----------------------------------------------------------------------------- examples


@dataclass
class Example:
    """One example episode chosen for the trajectory figure."""

    label: str  # "aggressive", "conservative", "example"
    episode_id: str
    alpha_left: float
    alpha_right: float


def choose_examples(level_pairs: pl.DataFrame, level_episodes: pl.DataFrame) -> list[Example]:
    """The most aggressive and the most conservative personality pair present (first episode
    of each by id); the first episode of the level when it has no PeMN pairs."""
    if level_pairs.height:
        eps = level_pairs.select("episode_id", "a_left", "a_right").unique()
        eps = eps.with_columns(
            (pl.col("a_left") + pl.col("a_right")).alias("sum"),
            pl.min_horizontal("a_left", "a_right").alias("min"),
        )
        cons = eps.sort("sum", "min", "episode_id").row(0, named=True)
        aggr = eps.sort(["sum", "min", "episode_id"], descending=[True, True, False]).row(
            0, named=True
        )
        out = [Example("aggressive", aggr["episode_id"], aggr["a_left"], aggr["a_right"])]
        if (cons["a_left"], cons["a_right"]) != (aggr["a_left"], aggr["a_right"]):
            out.append(Example("conservative", cons["episode_id"], cons["a_left"], cons["a_right"]))
        return out
    if level_episodes.height:
        r = level_episodes.sort("episode_id").row(0, named=True)
        nan = math.nan
        al = r["alpha_left"] if r["alpha_left"] is not None else nan
        ar = r["alpha_right"] if r["alpha_right"] is not None else nan
        return [Example("example", r["episode_id"], al, ar)]
    return []


def _tracks(
    steps: pl.DataFrame, agents: pl.DataFrame, size_cols: tuple[str, str] | None
) -> list[Track]:
    """Tracks of the cars of one episode (valid rows only)."""
    out = []
    for a in agents.sort("agent_id").iter_rows(named=True):
        s = steps.filter((pl.col("agent_id") == a["agent_id"]) & pl.col("valid").fill_null(False))
        s = s.sort("step")
        size = CAR_SIZE
        if size_cols and a[size_cols[0]] and a[size_cols[1]]:
            size = (float(a[size_cols[0]]), float(a[size_cols[1]]))
        out.append(
            Track(
                agent_id=int(a["agent_id"]),
                role=a["role"] or "?",
                policy=a["policy"] or "unknown",
                alpha=math.nan if a["alpha"] is None else float(a["alpha"]),
                outcome=a["outcome"],
                outcome_step=a["outcome_step"],
                size=size,
                step=s["step"].to_numpy().astype(np.int64),
                xy=s.select("x", "y").to_numpy().astype(np.float64).reshape(-1, 2),
                yaw=s["yaw"].to_numpy().astype(np.float64),
            )
        )
    return [t for t in out if t.outcome is not None or len(t.step)]


# ----------------------------------------------------------------------------- HTML

CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,Helvetica,Arial,sans-serif;
 max-width:1180px;margin:0 auto;padding:1.2rem 1.6rem 3rem;color:#222;line-height:1.45;
 background:#fff}
h1{font-size:1.65rem;margin:.2rem 0 .4rem}
h2{font-size:1.3rem;border-bottom:2px solid #ddd;padding-bottom:.2rem;margin-top:2.2rem}
h3{font-size:1.05rem;margin:1.4rem 0 .3rem}
p.lead{color:#555;margin-top:0}
nav{margin:.6rem 0 1rem;font-size:.95rem}nav a{margin-right:.9rem}
table{border-collapse:collapse;font-size:.86rem;margin:.5rem 0 1.2rem}
caption{text-align:left;font-size:.85rem;color:#555;padding-bottom:.25rem}
th,td{border:1px solid #d0d0d0;padding:.22rem .55rem}
th{background:#f2f2f2;font-weight:600}
td.num{text-align:right;font-variant-numeric:tabular-nums}
tbody tr:nth-child(even){background:#fafafa}
figure{margin:.6rem 0 1rem}
figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.84rem;color:#555;margin-top:.2rem}
.row{display:flex;flex-wrap:wrap;gap:1rem;align-items:flex-start}
.row figure{flex:1 1 420px;margin:.4rem 0}
.note{background:#fff8e1;border-left:4px solid #f0b400;padding:.4rem .8rem}
dl.meta{display:grid;grid-template-columns:max-content 1fr;gap:.1rem 1.2rem;font-size:.88rem}
dl.meta dt{font-weight:600}dl.meta dd{margin:0;font-family:ui-monospace,monospace}
"""


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def fmt_rate(r: float | None) -> str:
    """A rate as shown in the tables: percent with one decimal, a dash for none."""
    return "–" if r is None or r != r else f"{100 * r:.1f}%"


def _table(
    headers: list[str], rows: list[list[tuple[str, bool]]], table_id: str, caption: str
) -> str:
    """An HTML table; each cell is (text, numeric)."""
    head = "".join(f"<th>{_e(h)}</th>" for h in headers)
    body = "".join(
        "<tr>"
        + "".join(f'<td class="num">{_e(c)}</td>' if num else f"<td>{_e(c)}</td>" for c, num in r)
        + "</tr>"
        for r in rows
    )
    return (
        f'<table id="{_e(table_id)}"><caption>{_e(caption)}</caption>'
        f"<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
    )


def _outcome_html(t: pl.DataFrame, table_id: str, caption: str) -> str:
    headers = ["policy", "split", *OUTCOMES, "episodes", "agents"]
    rows = [
        [(r["policy"], False), (r["split"], False)]
        + [(fmt_rate(r[o]), True) for o in OUTCOMES]
        + [(str(r["episodes"]), True), (str(r["agents"]), True)]
        for r in t.iter_rows(named=True)
    ]
    if not rows:
        return '<p class="note">No agents with an outcome.</p>'
    return _table(headers, rows, table_id, caption)


def _img(name: str, alt: str, caption: str, out: Path) -> str:
    w, h = png_size(out / name)
    return (
        f'<figure><img src="{_e(name)}" alt="{_e(alt)}" width="{w}" height="{h}" '
        f'loading="eager"><figcaption>{caption}</figcaption></figure>'
    )


def _manifest_html(root: Path) -> str:
    path = root / "manifest.json"
    if not path.is_file():
        return ""
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        return f'<p class="note">manifest.json could not be read: {_e(err)}</p>'
    if not isinstance(m, dict):
        return ""
    items: list[tuple[str, Any]] = []
    for k, v in m.items():
        if isinstance(v, (str, int, float, bool)) or v is None:
            items.append((k, v))
        elif isinstance(v, dict):
            items += [
                (f"{k}.{k2}", v2)
                for k2, v2 in v.items()
                if isinstance(v2, (str, int, float, bool)) or v2 is None
            ]
    first = ("spec_hash", "version", "spec_name", "name", "created")
    items.sort(key=lambda kv: (0, first.index(kv[0])) if kv[0] in first else (1, 0))
    dl = "".join(f"<dt>{_e(k)}</dt><dd>{_e(v)}</dd>" for k, v in items[:40])
    return f'<h3>Manifest</h3><dl class="meta">{dl}</dl>' if dl else ""


# ---------------------------------------------------------------------- ego: Table 1
EGO_TABLE = Path("ego") / "table.csv"  # where ``pemn-datagen ego eval`` writes by default
EGO_FIGURE = "ego_table1.png"
EGO_METRICS = ("success", "safety", "efficiency")
# the paper's Table 1 (paper-notes.md): "Ours" column means over the six personality rows
PAPER_OURS = {1: 0.855, 3: 0.620, 6: 0.527}


def ego_rows(root: Path) -> pl.DataFrame | None:
    """The rows of ``root/ego/table.csv`` (``pemn-datagen ego eval``), or None if absent."""
    path = root / EGO_TABLE
    if not path.is_file():
        return None
    df = pl.read_csv(path, schema_overrides={"traffic": pl.Utf8, "method": pl.Utf8})
    missing = {"level", "traffic", "method", "episodes", *EGO_METRICS} - set(df.columns)
    if missing:
        raise ValueError(f"{path}: missing columns {sorted(missing)}")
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


# ----------------------------------------------------------------------------- main


def _level_section(
    root: Path,
    out: Path,
    level: int,
    agents: pl.DataFrame,
    episodes: pl.DataFrame,
    pa: pl.DataFrame,
    size_cols: tuple[str, str] | None,
    written: set[str],
) -> str:
    """HTML of one level; writes its figures into ``out``."""
    la = agents.filter(pl.col("level") == level)
    le = episodes.filter(pl.col("level") == level)
    lp = pa.filter(pl.col("level") == level)
    parts = [f'<section id="level-{level}"><h2>Level {level}</h2>']
    n_pair_eps = lp["episode_id"].n_unique()
    parts.append(
        f'<p class="lead">{le.height} episodes, '
        f"{la.filter(pl.col('outcome').is_not_null()).height} agents with an outcome, "
        f"{n_pair_eps} PeMN-personality episodes ({lp.height} agents).</p>"
    )

    def fig(name: str, figure: Figure) -> str:
        _save(figure, out / name)
        written.add(name)
        return name

    if lp.height:
        parts.append('<h3>Outcomes over the personality grid</h3><div class="row">')
        for outcome, cmap, word in (
            ("goal", "RdYlGn", "success"),
            ("collision", "RdYlGn_r", "collision"),
        ):
            grid = pair_grid(lp, outcome)
            name = fig(
                f"level{level}_{word}_heatmap.png",
                heatmap_figure(grid, f"Level {level}: {word} rate", cmap, f"{word} rate"),
            )
            parts.append(
                _img(
                    name,
                    f"Level {level} heatmap of the agent {word} rate over the personality pairs, "
                    f"rows alpha of the left car, columns alpha of the right car",
                    f"Agent-level {word} rate (outcome “{outcome}”) of the PeMN-personality "
                    "episodes per (α left, α right) pair; n = agents in the cell.",
                    out,
                )
            )
        parts.append("</div><h3>Collision rate against α</h3>")
        name = fig(f"level{level}_collision_vs_alpha.png", alpha_curve_figure(lp, level))
        parts.append(
            _img(
                name,
                f"Level {level} collision rate of the agents against their own alpha and "
                "against the mean alpha of the pair, with 95% Wilson intervals",
                "Left: each agent's collision rate against its own α; right: against the "
                "pair's mean α. Bars and band: 95% Wilson intervals; n = agents.",
                out,
            )
        )
    else:
        parts.append(
            '<p class="note">No PeMN-personality pairs at this level (no episode where both '
            "cars are PeMN agents with a personality): the grid and α figures are omitted.</p>"
        )

    examples = choose_examples(lp, le)
    steps_lf, maps_lf = _scan(root, "steps"), _scan(root, "maps")
    if examples and steps_lf is not None:
        ids = [ex.episode_id for ex in examples]
        steps = _project(
            steps_lf.filter((pl.col("level") == level) & pl.col("episode_id").is_in(ids)),
            STEP_COLUMNS,
        ).collect()
        maps = (
            _project(
                maps_lf.filter((pl.col("level") == level) & pl.col("episode_id").is_in(ids)),
                MAP_COLUMNS,
            ).collect()
            if maps_lf is not None
            else pl.DataFrame(schema=MAP_COLUMNS)
        )
        parts.append("<h3>Example trajectories</h3>")
        for ex in examples:
            ep_agents = la.filter(pl.col("episode_id") == ex.episode_id)
            tracks = _tracks(
                steps.filter(pl.col("episode_id") == ex.episode_id), ep_agents, size_cols
            )
            if not any(len(t.step) for t in tracks):
                parts.append(f'<p class="note">Episode {_e(ex.episode_id)}: no valid steps.</p>')
                continue
            t_star, why = chosen_moment(tracks)
            pair = f"(α left {_fmt_alpha(ex.alpha_left)}, α right {_fmt_alpha(ex.alpha_right)})"
            what = f"{ex.label} pair {pair}" if ex.label != "example" else "example"
            title = f"Level {level} · {what} · episode {ex.episode_id}"
            sub = (
                f"Zoom at step {t_star} ({why}): path over the last {TAIL_STEPS} steps "
                "(fading with age), car boxes at that step"
            )
            features = maps.filter(pl.col("episode_id") == ex.episode_id)
            name = fig(
                f"level{level}_example_{ex.label}.png",
                example_figure(features, tracks, t_star, title, sub),
            )
            er = le.filter(pl.col("episode_id") == ex.episode_id)
            extra = ""
            if er.height:
                r = er.row(0, named=True)
                md, tp = r["min_distance_m"], r["time_to_pass_s"]
                extra = (
                    f"; minimum distance {'–' if md is None else f'{md:.2f} m'}, "
                    f"time to pass {'–' if tp is None else f'{tp:.1f} s'}"
                )
            outcomes = ", ".join(f"{t.role}: {t.outcome or 'absent'}" for t in tracks)
            parts.append(
                _img(
                    name,
                    f"Level {level} trajectories, {what}, episode "
                    f"{ex.episode_id}, road edges, obstacles and the two cars at step {t_star}",
                    f"{_e(what[0].upper() + what[1:])}, episode "
                    f"<code>{_e(ex.episode_id)}</code>. Outcomes: {_e(outcomes)}{_e(extra)}. "
                    f"Shown at step {t_star} ({_e(why)}); the dotted box on the whole-road "
                    "view marks the zoom.",
                    out,
                )
            )
    parts.append("<h3>Outcome rates by policy and split</h3>")
    parts.append(
        _outcome_html(
            outcome_table(la),
            f"outcomes-level-{level}",
            f"Level {level}: agent-level outcome rates (agents with an outcome).",
        )
    )
    parts.append("</section>")
    return "\n".join(parts)


def render_report(root: Path) -> Path:
    """Write ``root/report/index.html`` and its PNG figures; returns the HTML path."""
    root = Path(root)
    out = root / "report"
    out.mkdir(parents=True, exist_ok=True)
    agents_lf = _scan(root, "agents")
    cols = _agent_columns(agents_lf)
    size_cols = next(((lc, wc) for lc, wc in SIZE_COLUMNS if lc in cols), None)
    agents = _project(agents_lf, cols).collect()
    episodes = _project(_scan(root, "episodes"), EPISODE_COLUMNS).collect()
    pa = pair_agents(agents, episodes)
    levels = sorted(
        set(agents["level"].drop_nulls().to_list()) | set(episodes["level"].drop_nulls().to_list())
    )
    written: set[str] = set()

    lt = level_table(agents, episodes)
    overall_rows = [
        [
            (r["level"], False),
            (str(r["episodes"]), True),
            (str(r["agents"]), True),
            (str(r["pair_episodes"]), True),
        ]
        + [(fmt_rate(r[o]), True) for o in OUTCOMES]
        + [
            (fmt_rate(r["episode_collision"]), True),
            (
                "–"
                if r["median_min_distance_m"] != r["median_min_distance_m"]
                else f"{r['median_min_distance_m']:.2f}",
                True,
            ),
        ]
        for r in lt
    ]
    overall = _table(
        [
            "level",
            "episodes",
            "agents",
            "PeMN-pair episodes",
            *OUTCOMES,
            "episodes with a collision",
            "median min distance [m]",
        ],
        overall_rows,
        "overall-levels",
        "Agent-level outcome rates per level (agents with an outcome), and the last row over "
        "all levels.",
    )
    by_policy = _outcome_html(
        outcome_table(agents),
        "outcomes-all",
        "All levels: agent-level outcome rates by policy kind and split.",
    )
    sections = [
        _level_section(root, out, lv, agents, episodes, pa, size_cols, written) for lv in levels
    ]
    ego = _ego_section(root, out, written)
    nav = " ".join(f'<a href="#level-{lv}">Level {lv}</a>' for lv in levels)
    if ego:
        nav += ' <a href="#ego">Table 1</a>'
    body = [
        f"<h1>Dataset report: {_e(root.resolve().name)}</h1>",
        '<p class="lead">Two cars meet on a narrow road with obstacles; α is each car\'s '
        "personality (1 selfish, 0 cooperative). Rates are over agents unless stated.</p>",
        _manifest_html(root),
        f'<nav><a href="#overall">Overall</a> {nav}</nav>',
        '<section id="overall"><h2>Overall</h2>',
        overall if lt else '<p class="note">No episodes.</p>',
        by_policy,
        "</section>",
        *sections,
        ego,
    ]
    page = (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>Report: {_e(root.resolve().name)}</title><style>{CSS}</style></head>\n"
        "<body>\n" + "\n".join(p for p in body if p) + "\n</body></html>\n"
    )
    for stale in report_files(out):
        if stale.name not in written and stale.name != "index.html":
            stale.unlink()
    index = out / "index.html"
    _write_text(index, page)
    return index


def report_files(out: Path) -> list[Path]:
    """The files of a report directory that the report writes (its page and figures, by
    their names); anything else there is not the report's."""
    if not out.is_dir():
        return []
    return sorted(
        p
        for p in out.iterdir()
        if p.is_file() and (_FIGURE_NAME.match(p.name) or p.name in (EGO_FIGURE, "index.html"))
    )


def report_main(root: str | Path) -> int:
    """CLI entry: render the report of a dataset directory; returns an exit status."""
    root = Path(root)
    if not (root / "agents").is_dir() and not (root / "episodes").is_dir():
        print(f"{root}: no agents or episodes tables; not a dataset directory", file=sys.stderr)
        return 2
    print(f"wrote {render_report(root)}")
    return 0
