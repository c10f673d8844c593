"""Figures of sampled maps (matplotlib, Agg backend; no screen needed): the ``maps`` command
and the colours the report shares."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from ..io import atomic_output  # noqa: E402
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


def map_title(level: int, road: RoadMap, seed: int) -> str:
    """One line describing a sampled map: geometry, length, width, obstacles, turn and
    bottleneck, and its seed."""
    p = road.params
    return (
        f"level {level}: {p['geometry']}, {p['length_m']:.0f} m, width {p['width_m']:.1f} m, "
        f"{p['num_obstacles']} obstacles, turn {p['turn_deg']:.0f} deg, bottleneck "
        f"{p['bottleneck_depth_m']:.2f} m (seed {seed})"
    )


def save_level_maps(maps: list[RoadMap], path: str | Path, titles: list[str]) -> Path:
    """The maps one above the other, each with its title, as a PNG at ``path``."""
    n = len(maps)
    fig, axes = plt.subplots(n, 1, figsize=(14, 2.6 * n))
    for ax, m, title in zip(np.atleast_1d(axes), maps, titles, strict=True):
        draw_map(ax, m)
        ax.set_title(title, fontsize=9, loc="left")
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path, durable=False) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path
