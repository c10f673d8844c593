"""The forecasting task on a dataset, in the Argoverse 2 motion-forecasting convention: every
present car focal in turn, its history (2 s) and future (3 s, or 6 s) at the dataset's
10 Hz in its own frame at the current step, the other cars and the map (road-edge pieces,
obstacle boxes) as context. Training windows come from the ``train`` split, evaluation
windows from the held-out ``test`` maps; only windows whose whole future is recorded, and
only of ordinary episodes (a counterfactual scene's many runs of one map would weigh it many
times)."""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..data.loaders import TrajectoryWindows
from ..io import content_key
from .cache import WindowCache
from .models import Windows

__all__ = ["FEATURES", "Task", "from_arrays", "load_windows", "to_arrays"]

FEATURES = ("x", "y", "yaw", "speed", "vx", "vy")  # the channels: models read x, y, vx, vy


@dataclass(frozen=True)
class Task:
    """What a window holds; the defaults are the benchmark's."""

    history: int = 20  # [steps] up to and including the current one (2 s at 10 Hz)
    future: int = 30  # [steps] after it (3 s; 60 for the 6 s option)
    stride: int = 5  # [steps] between the current steps of one car's windows
    neighbours: int = 3
    map_polylines: int = 8
    map_points: int = 8
    obstacles: int = 4


ViewMaker = Callable[[], TrajectoryWindows]


def count_windows(
    root: str | os.PathLike[str], task: Task, where: Mapping[str, Any],
    view: TrajectoryWindows | ViewMaker | None = None, cache: WindowCache | None = None,
) -> int:  # fmt: skip
    """How many windows of ``task`` the episodes that ``where`` keeps hold (``view`` and
    ``cache`` as :func:`load_windows` takes them)."""
    if cache is not None:
        what = {"task": vars(task), "where": jsonable(where)}
        return cache.count(what, lambda: count_windows(root, task, where, view))
    return len(_view(root, task, where, view))


def _view(root: str | os.PathLike[str], task: Task, where: Mapping[str, Any],
          view: TrajectoryWindows | ViewMaker | None) -> TrajectoryWindows:  # fmt: skip
    """The loader of ``where``: the one given, the one ``view`` builds, or a new one."""
    if view is None:
        return _dataset(root, task, where)
    return view() if callable(view) else view


def jsonable(where: Mapping[str, Any]) -> dict[str, Any]:
    """A loader filter as JSON takes it (tuples as lists)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in where.items()}


def to_arrays(w: Windows) -> dict[str, np.ndarray]:
    """``w`` as named arrays (its step ``dt`` and episode ids among them), as
    :class:`~.cache.WindowCache` keeps them."""
    out = {k: v for k, v in vars(w).items() if isinstance(v, np.ndarray)}
    out["dt"] = np.asarray(w.dt, np.float64)
    out["episode_ids"] = np.asarray(w.episode_ids, dtype=np.str_)
    return out


def from_arrays(arrays: Mapping[str, np.ndarray]) -> Windows:
    """The :class:`Windows` that :func:`to_arrays` made ``arrays`` of."""
    fields = {k: v for k, v in arrays.items() if k not in ("dt", "episode_ids")}
    return Windows(**fields, dt=float(arrays["dt"]),
                   episode_ids=[str(e) for e in arrays["episode_ids"]])  # fmt: skip


def _dataset(root: str | os.PathLike[str], task: Task, where: Mapping[str, Any]):
    return TrajectoryWindows(
        root, history=task.history, future=task.future, frame="agent", where=dict(where),
        neighbours=task.neighbours, features=FEATURES, stride=task.stride, full_future=True,
        map_polylines=task.map_polylines, map_points=task.map_points, obstacles=task.obstacles,
    )  # fmt: skip


def load_windows(
    root: str | os.PathLike[str], task: Task, where: Mapping[str, Any],
    max_windows: int | None = None, seed: int = 0, chunk: int = 4096,
    index: np.ndarray | None = None, view: TrajectoryWindows | ViewMaker | None = None,
    cache: WindowCache | None = None,
) -> Windows:  # fmt: skip
    """The windows of the dataset at ``root`` that ``where`` keeps (see
    :class:`~pemn_datagen.data.Filter`), as arrays; at most ``max_windows`` of them, drawn
    without replacement by ``seed`` (the same draw for the same dataset and arguments), or
    those at ``index`` (sorted) of the loader's order. ``view``: the loader of those
    windows when the caller has built it already (``_dataset(root, task, where)``; its
    index takes seconds to build on a large dataset), or what builds it when it is needed.
    ``cache``: where the windows are kept by what they are (:mod:`.cache`): a hit reads
    them without building the loader."""
    if cache is not None:
        what = {
            "task": vars(task),
            "where": jsonable(where),
            "max_windows": max_windows,
            "seed": seed,
            "index": None if index is None else content_key(index.tolist()),
        }
        return from_arrays(cache.arrays(what, lambda: to_arrays(
            load_windows(root, task, where, max_windows, seed, chunk, index, view))))  # fmt: skip
    ds = _view(root, task, where, view)
    n = len(ds)
    if index is None:
        index = np.arange(n)
        if max_windows is not None and n > max_windows:
            index = np.sort(np.random.default_rng(seed).choice(n, max_windows, replace=False))
    keys = ("history", "history_valid", "future", "neighbours", "neighbours_valid",
            "map_polylines", "map_polylines_valid", "obstacles", "obstacles_valid", "alpha",
            "neighbours_alpha", "level", "episode", "step", "outcome")  # fmt: skip
    parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for s in range(0, len(index), chunk):
        items = ds.__getitems__(index[s : s + chunk].tolist())
        for k in keys:
            parts[k].append(items.arrays[k].copy())
    if not len(index):
        raise ValueError(f"{root}: no windows where {dict(where)}")
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    arrays["future"] = arrays["future"][..., :2]
    ids = list(ds.episode_ids)
    arrays["yield_step"] = _yield_steps(root, ids)[arrays["episode"]]
    return Windows(**arrays, dt=_dt(root), episode_ids=ids)


def _yield_steps(root: str | os.PathLike[str], episode_ids: list[str]) -> np.ndarray:
    """(E,) the give-way step of each episode (``episodes.yield_step``), NaN where no car
    gave way; from the manifest's checked files."""
    import polars as pl

    from ..data.dataset import Dataset

    files = Dataset(root, schema=False).checked_files("episodes")
    eps = (pl.scan_parquet(files, hive_partitioning=False).select("episode_id", "yield_step")
           .filter(pl.col("episode_id").is_in(episode_ids)).collect())  # fmt: skip
    step = dict(zip(eps["episode_id"], eps["yield_step"], strict=True))
    return np.array([np.nan if step.get(e) is None else float(step[e]) for e in episode_ids])


def _dt(root: str | os.PathLike[str]) -> float:
    from ..data.dataset import Dataset

    return float(Dataset(root, schema=False).spec_dict["engine"]["dt_s"])


def interacting(w: Windows, within_m: float) -> np.ndarray:
    """(B,) bool: another car on the road within ``within_m`` of the focal car at its
    current step."""
    last = w.neighbours[:, :, -1, :2]  # (B, N, 2), the car's frame: it is at the origin
    near = (np.linalg.norm(last, axis=-1) <= within_m) & w.neighbours_valid[:, :, -1]
    return near.any(axis=1)


GIVE_WAY_S = 2.0  # [s] a window is at the give-way fork within this of the episode's yield


def at_fork(w: Windows) -> np.ndarray:
    """(B,) bool: the current step within :data:`GIVE_WAY_S` of the episode's give-way step
    (False where no car gave way)."""
    return np.abs(w.step - w.yield_step) * w.dt <= GIVE_WAY_S  # NaN: False


def slices(
    w: Windows, within_m: float, grid: Sequence[float] | None = None
) -> dict[str, np.ndarray]:
    """The windows of each slice the table reports, by name: all; each level; interacting
    (:func:`interacting`) or free; at the give-way fork (the current step within
    :data:`GIVE_WAY_S` of the episode's yield step) or not; the focal car's outcome; the
    focal car's alpha and the nearest other car's; and, with the personality ``grid`` of 3
    alphas or more, the windows with an extreme alpha (the focal car's or the nearest other
    car's: the personalities the ``inner`` training traffic never saw) and the rest."""
    from ..data.schema import OUTCOMES

    out = {"all": np.ones(len(w), bool)}
    for lv in np.unique(w.level):
        out[f"level {int(lv)}"] = w.level == lv
    near = interacting(w, within_m)
    out[f"interacting (<= {within_m:g} m)"] = near
    out["free"] = ~near
    fork = at_fork(w)
    out[f"give-way fork (+-{GIVE_WAY_S:g} s)"] = fork
    out["away from a fork"] = ~fork
    for code in np.unique(w.outcome[w.outcome >= 0]):
        out[f"outcome {OUTCOMES[int(code)]}"] = w.outcome == code
    for a in np.unique(w.alpha[~np.isnan(w.alpha)]):
        out[f"alpha {a:g}"] = w.alpha == a
    other = w.neighbours_alpha[:, 0]
    for a in np.unique(other[~np.isnan(other)]):
        out[f"other alpha {a:g}"] = other == a
    if grid is not None and len(grid) >= 3:
        ends = np.array([min(grid), max(grid)], np.float32)
        extreme = np.isin(w.alpha, ends) | np.isin(other, ends)
        out[EXTREME] = extreme
        out[INNER] = ~extreme & ~np.isnan(w.alpha)
    return out


EXTREME = "an extreme alpha (unseen by inner)"
INNER = "inner alphas only"


def where_of(split: str, levels: Sequence[int] | None, policy: str | None) -> dict[str, Any]:
    """The loader filter of a split's ordinary episodes, levels and policy (None: all)."""
    return {"split": split, "counterfactual": False,
            **({"level": list(levels)} if levels else {}),
            **({"policy": policy} if policy else {})}  # fmt: skip
