"""The report's figures (PNG, written atomically): heatmaps over the personality grid, the
collision rate against alpha, and example trajectories of chosen episodes."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import polars as pl

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.colors import to_rgba  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Polygon, Rectangle  # noqa: E402

from ...io import atomic_output, atomic_write_text  # noqa: E402
from ...scenario import box_corners  # noqa: E402
from ..plot import ROLE_COLOURS  # noqa: E402
from .tables import CAR_SIZE, DPI, TAIL_STEPS, Grid, rate_by  # noqa: E402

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
