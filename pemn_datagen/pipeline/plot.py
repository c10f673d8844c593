"""Figures of maps and trajectories (matplotlib, Agg backend; no screen needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from ..scenario import RoadMap, box_corners  # noqa: E402

ROLE_COLOURS = {"left": "tab:blue", "right": "tab:red"}


def draw_map(ax, road: RoadMap, car_size: tuple[float, float] = (5.0, 2.0)) -> None:
    left, right = road.edges()
    road_poly = np.concatenate([left, right[::-1]])
    ax.add_patch(Polygon(road_poly, closed=True, fc="0.92", ec="none"))
    ax.plot(left[:, 0], left[:, 1], "k-", lw=1)
    ax.plot(right[:, 0], right[:, 1], "k-", lw=1)
    ax.plot(road.centerline[:, 0], road.centerline[:, 1], color="0.6", lw=0.6, ls="--")
    for c in road.obstacle_corners():
        ax.add_patch(Polygon(c, closed=True, fc="0.35", ec="k", lw=0.5))
    for a in range(road.num_agents):
        if not road.present[a]:
            continue
        x, y, yaw, _ = road.spawn[a]
        c = box_corners(np.array([[x, y, yaw, *car_size]]))[0]
        role = "left" if road.direction[a] > 0 else "right"
        ax.add_patch(Polygon(c, closed=True, fc=ROLE_COLOURS[role], ec="k", lw=0.5, alpha=0.8))
    ax.set_aspect("equal")
    ax.autoscale_view()


def draw_trajectories(ax, xy: np.ndarray, valid: np.ndarray, roles: list[str]) -> None:
    """xy (T, A, 2), valid (T, A)."""
    for a, role in enumerate(roles):
        pts = xy[valid[:, a], a]
        if len(pts):
            ax.plot(pts[:, 0], pts[:, 1], "-", color=ROLE_COLOURS[role], lw=1.2)
            ax.plot(pts[-1, 0], pts[-1, 1], "o", color=ROLE_COLOURS[role], ms=3)


def save_level_maps(maps: list[RoadMap], path: str | Path, titles: list[str]) -> Path:
    n = len(maps)
    fig, axes = plt.subplots(n, 1, figsize=(14, 2.6 * n))
    for ax, m, title in zip(np.atleast_1d(axes), maps, titles, strict=True):
        draw_map(ax, m)
        ax.set_title(title, fontsize=9, loc="left")
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
