"""How diverse a dataset's personalities are, measured from its tables alone.

For every level and every policy whose cars carry an alpha (``pemn``, ``rule``):

- **Recoverability:** can a car's alpha be told from its driving in one episode? A
  multinomial logistic regression on per-car driving features (:data:`CAR_FEATURES`:
  speed, acceleration, jerk, yaw rate, lateral offset, clearance to the road edge, distance
  and time-to-collision to the other car, whether and where it gave way, when the cars
  passed) is fitted on the train split's cars and scored on the test split's: accuracy over
  the grid's alphas against chance (one over their number) with its Wilson interval, the
  mean absolute error of the predicted alpha, and the confusion matrix. The same again from
  the interaction features alone (:data:`INTERACTION_FEATURES`: without the speed,
  acceleration and jerk features and the time to finish, which the personality prior's
  cruise speed sets), so that a report says how much of alpha shows in the interaction.
- **Learned versus rule** (:func:`learned_vs_rule`), where a level has both: can a learned
  car be told from a rule-driver car of the same alpha (balanced accuracy, all features and
  interaction features alone)?
- **Style distributions per alpha** (in the manner of the Waymo Sim Agents metrics): test
  split histograms of per-step speed, acceleration, yaw rate, distance to the nearest
  object, time-to-collision and clearance to the road edge (:data:`STEP_FEATURES`), and the
  Jensen-Shannon divergence (base 2: 0 = the same distribution, 1 = disjoint) between the
  extreme alphas and between neighbouring ones, beside a noise floor (the divergence between
  two halves of one alpha's episodes: what sampling alone gives).
- **Outcome rates per alpha:** collision and off-road rates of the test split's cars with
  their Wilson intervals.
- **The paired effect of personality** (:mod:`.paired`): from the counterfactual scenes,
  what changing one car's alpha does with the scene held fixed, beside the same estimated
  from the ordinary episodes (``report["paired"]``).

The first three read the ordinary episodes only (each on a map of its own); the episodes of
counterfactual scenes, many runs of few maps, would weigh those maps many times.

>>> report = diversity(root)          # {"levels": {"1": {"pemn": {...}}}, ...}
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from os import PathLike
from pathlib import Path

import numpy as np
import polars as pl

from ..io import sha256_file
from ..layout import TABLES, level_of_data_folder
from ..scenario import box_corners
from ..stats import wilson
from . import paired, record
from .dataset import Dataset
from .manifest import MANIFEST, DatasetError, package_version
from .paired import paired_effects
from .record import time_to_collision
from .schema import naming_unreadable

__all__ = [
    "CAR_FEATURES",
    "INTERACTION_FEATURES",
    "SPEED_FEATURES",
    "STEP_FEATURES",
    "car_features",
    "data_key",
    "diversity",
    "learned_vs_rule",
    "recoverability",
]

#: per-step quantities whose distributions are compared across alphas: (name, unit,
#: histogram range); values outside the range count in the end bins
STEP_FEATURES: dict[str, tuple[str, tuple[float, float]]] = {
    "speed": ("m/s", (0.0, 12.0)),
    "accel": ("m/s^2", (-5.0, 5.0)),
    "yaw_rate": ("rad/s", (-0.6, 0.6)),
    "nearest_object_m": ("m", (0.0, 30.0)),
    "ttc_s": ("s", (0.0, 10.0)),
    "edge_clearance_m": ("m", (-0.5, 3.0)),
}
BINS = 24
#: time-to-collision when the cars are not on a collision course, and the cap of the
#: features that use it [s]
TTC_CAP_S = 10.0
#: the per-car features the classifier sees (one row per car and episode)
CAR_FEATURES: tuple[str, ...] = (
    "speed_mean", "speed_std", "speed_p10", "speed_p50", "speed_p90",
    "accel_mean", "accel_std", "accel_p05", "accel_p95",
    "jerk_abs_mean", "jerk_abs_p90", "yaw_rate_abs_mean", "yaw_rate_abs_p90",
    "d_abs_mean", "d_abs_max", "edge_clearance_min", "edge_clearance_mean",
    "other_distance_min", "other_distance_p10", "ttc_min", "ttc_below_3s",
    "gave_way", "other_gave_way", "give_way_at", "passed", "time_to_pass_s",
    "time_to_finish_s",
)  # fmt: skip
#: the features that speed alone sets (the personality prior sets a car's cruise speed by its
#: alpha, so these recover alpha without any interaction); the rest are the interaction
#: features: where the car drives, how close it comes, who gives way and when they pass
SPEED_FEATURES: tuple[str, ...] = tuple(
    f for f in CAR_FEATURES if f.startswith(("speed_", "accel_", "jerk_"))
) + ("time_to_finish_s",)
INTERACTION_FEATURES: tuple[str, ...] = tuple(f for f in CAR_FEATURES if f not in SPEED_FEATURES)
LABELLED_POLICIES = ("pemn", "rule")
#: :func:`car_features` reads the steps files in two processes from this many files on (a
#: process takes seconds to start)
POOL_FILES = 64
STEP_COLUMNS = ("episode_id", "step", "agent_id", "x", "y", "yaw", "speed", "vx", "vy", "accel",
                "yaw_rate", "length", "width", "s", "d", "valid")  # fmt: skip


# ============================================================================ reading
def _scan(ds: Dataset, table: str, columns: Sequence[str]) -> pl.LazyFrame:
    lf = ds.scan(table)
    if lf is None:
        raise ValueError(f"{ds.root}: the manifest lists no {table} files")
    return lf.select(columns)


def _cars(ds: Dataset, splits: Sequence[str]) -> pl.DataFrame:
    """The present cars with an alpha, with their episode's level and interaction labels."""
    agents = _scan(
        ds, "agents",
        ["episode_id", "agent_id", "role", "alpha", "policy", "outcome", "outcome_step", "present"],
    )  # fmt: skip
    episodes = _scan(
        ds, "episodes",
        ["episode_id", "level", "split", "scene_id", "dt", "num_steps", "road_length_m",
         "yielder", "yield_s", "time_to_pass_s"],
    )  # fmt: skip
    return (
        agents.filter(
            pl.col("present")
            & pl.col("alpha").is_not_null()
            & pl.col("policy").is_in(list(LABELLED_POLICIES))
        )  # fmt: skip
        .join(
            episodes.filter(
                pl.col("split").is_in(list(splits)) & pl.col("scene_id").is_null()
            ).drop("scene_id"),
            on="episode_id",
        )
        .with_columns(pl.col("alpha").round(4), pl.col("level").cast(pl.Int32))
        .collect()
    )


def _map_features(path: Path) -> tuple[dict, dict]:
    """From one maps file: each episode's (centreline arc length, road half width along it),
    (P,) each, and its obstacles' corners, (O, 4, 2)."""
    maps = pl.read_parquet(path, columns=["episode_id", "kind", "side", "xs", "ys"],
                           hive_partitioning=False)  # fmt: skip
    xs, ys = maps["xs"].to_arrow(), maps["ys"].to_arrow()
    n = np.asarray(xs.value_lengths())
    if not np.array_equal(n, np.asarray(ys.value_lengths())):
        raise DatasetError(path, "a map feature has more xs than ys, or fewer")
    ends = np.cumsum(n)
    flat = [v.flatten().to_numpy(zero_copy_only=False).astype(np.float64) for v in (xs, ys)]
    lines: dict[str, dict] = {}
    boxes: dict[str, list] = {}
    rows = zip(maps["episode_id"].to_list(), maps["kind"].to_list(), maps["side"].to_list(),
               ends - n, ends, strict=True)  # fmt: skip
    for eid, kind, side, a, b in rows:
        pts = np.column_stack([flat[0][a:b], flat[1][a:b]])
        if kind == "obstacle":
            boxes.setdefault(eid, []).append(pts[:4])
        else:
            lines.setdefault(eid, {})[(kind, side)] = pts
    edges = {}
    for eid, f in lines.items():
        cl, left = f.get(("centerline", None)), f.get(("road_edge", 1))
        if cl is None or left is None or len(cl) != len(left):
            continue
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(cl, axis=0).T))])
        edges[eid] = (s, np.hypot(*(left - cl).T))
    return edges, {k: np.asarray(v) for k, v in boxes.items()}


def _point_polygon_distance(px: np.ndarray, py: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance from points (N,) to convex quadrilaterals (N, 4, 2) (0 inside)."""
    xs, ys = np.ascontiguousarray(poly[..., 0].T), np.ascontiguousarray(poly[..., 1].T)
    for k in range(4):  # the edge from corner k to the next
        abx, aby = xs[(k + 1) % 4] - xs[k], ys[(k + 1) % 4] - ys[k]
        apx, apy = px - xs[k], py - ys[k]
        t = np.clip((apx * abx + apy * aby) / np.maximum(abx * abx + aby * aby, 1e-12), 0.0, 1.0)
        dk = np.hypot(apx - t * abx, apy - t * aby)
        cross = abx * apy - aby * apx
        if k == 0:
            d, left, right = dk, cross >= 0, cross <= 0
        else:
            d, left, right = np.minimum(d, dk), left & (cross >= 0), right & (cross <= 0)
    return np.where(left | right, 0.0, d)


def _others(ep: np.ndarray, step: np.ndarray, agent: np.ndarray) -> tuple:
    """For rows keyed (episode, step, agent): the number of cars at each row's step (its own
    included), each row's first other car there (the row of the lowest agent id but its own;
    -1 where it is alone), and for k = 1 ... (the most cars at a step) - 1 the rows with a
    car k places after theirs at their step (in order of agent id) and that car's rows:
    every two cars at a step once."""
    order = np.lexsort((agent, step, ep))
    e, s = ep[order], step[order]
    new = np.r_[True, (e[1:] != e[:-1]) | (s[1:] != s[:-1])]
    starts = np.flatnonzero(new)
    sizes = np.diff(np.r_[starts, len(order)])
    g = np.cumsum(new) - 1
    start, size = starts[g], sizes[g]
    pos = np.arange(len(order)) - start
    count = np.empty(len(order), np.int64)
    count[order] = size
    first = np.empty(len(order), np.int64)
    first[order] = np.where(size > 1, order[np.minimum(start + (pos == 0), len(order) - 1)], -1)
    pairs = []
    for k in range(1, int(sizes.max(initial=1))):
        m = pos + k < size
        pairs.append((order[m], order[(start + pos + k)[m]]))
    return count, first, pairs


def _f64(s: pl.Series) -> np.ndarray:
    """A float column as float64 (NaN where null)."""
    return (s.fill_null(np.nan) if s.null_count() else s).to_numpy().astype(np.float64)


def _steps(path: Path, maps: Path, cars: pl.DataFrame, obstacles: bool) -> pl.DataFrame:
    """Every valid step of one steps file (``maps``: its shard's maps file) of ``cars``'
    episodes (``cars``: its labelled cars), by episode, agent and step, with each car's
    per-step quantities: the least distance and time-to-collision to the other cars at the
    step (``other_distance``, ``ttc``, ``ttc_s`` capped; null where the car is alone at its
    step), the clearance to the road edge and (when ``obstacles``) the distance to the
    nearest object, from this car's centre: the nearer of the box of its first other car at
    the step (the one of the lowest agent id; with three or more cars the others' boxes are
    not looked at) and the episode's obstacles (+inf where there is neither)."""
    ids = cars["episode_id"].unique()
    st = (
        pl.read_parquet(path, columns=list(STEP_COLUMNS), hive_partitioning=False)
        .filter(pl.col("episode_id").is_in(ids.implode()) & pl.col("valid"))
        .drop("valid")
    )
    ep = st["episode_id"].rank("dense").to_numpy()  # in the order of the episode ids
    step, agent = st["step"].to_numpy(), st["agent_id"].to_numpy()
    order = np.lexsort((step, agent, ep))  # by episode, agent, step
    ep, agent = ep[order], agent[order]
    count, first, others = _others(ep, step[order], agent)
    names = ("x", "y", "yaw", "vx", "vy", "length", "width")
    car = {c: _f64(st[c])[order] for c in names}
    # the least over the others, NaN only where all are (as polars' min); each two cars once:
    # their time-to-collision and distance are the same either way round, bit for bit
    ttc, dist = np.full(len(st), np.nan), np.full(len(st), np.nan)
    for i, j in others:
        me, you = tuple(car[c][i] for c in names), tuple(car[c][j] for c in names)
        t, d = time_to_collision(me, you), np.hypot(you[0] - me[0], you[1] - me[1])
        for rows, other in ((i, j), (j, i)):
            has = np.isfinite(car["x"][other])
            ttc[rows] = np.fmin(ttc[rows], np.where(has, t, np.inf))
            dist[rows] = np.fmin(dist[rows], np.where(has, d, np.inf))
    alone = count == 1  # no other car at the step: its ttc and distance stay NaN (null)
    starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]])
    bounds = np.r_[starts, len(ep)]
    eids = st["episode_id"].gather(order[starts]).to_list()
    # clearance to the road edge: half width at the car's centreline station minus |d| and
    # its own half width (heading ignored)
    left = np.zeros(len(order), bool)
    road = np.full(len(order), np.nan, np.float32)
    run = {eid: (a, b) for eid, a, b in zip(eids, bounds[:-1], bounds[1:], strict=True)}
    for eid, a_id, role, length in cars.select(
        "episode_id", "agent_id", "role", "road_length_m"
    ).iter_rows():  # fmt: skip
        if eid in run:
            a, b = run[eid]
            lo, hi = a + np.searchsorted(agent[a:b], [a_id, a_id + 1])
            left[lo:hi], road[lo:hi] = role == "left", np.nan if length is None else length
    s_own = st["s"].to_numpy()[order].astype(np.float64)
    s_c = np.where(left, s_own, road - s_own)
    edges, obs = _map_features(maps)
    hw = np.full(len(order), np.nan)
    for eid, a, b in zip(eids, bounds[:-1], bounds[1:], strict=True):
        e = edges.get(eid)
        if e is not None:
            hw[a:b] = np.interp(s_c[a:b], e[0], e[1])
    clear = hw - np.abs(st["d"].to_numpy()[order]) - 0.5 * st["width"].to_numpy()[order]
    ttc_null = pl.Series("ttc", ttc, nan_to_null=True)  # polars' min and quantile skip nulls
    new = [ttc_null, pl.Series("other_distance", dist, nan_to_null=True),
           pl.Series("edge_clearance_m", clear),
           pl.lit(ttc_null).clip(upper_bound=TTC_CAP_S).alias("ttc_s")]  # fmt: skip
    if obstacles:
        near = np.where(alone, np.inf, dist)  # np.minimum below would keep a NaN
        px, py = car["x"], car["y"]
        has = ~alone & np.isfinite(car["x"][first])
        if has.any():
            o = first[has]
            pose = ("x", "y", "yaw", "length", "width")
            box = box_corners(np.column_stack([car[c][o] for c in pose]))
            near[has] = _point_polygon_distance(px[has], py[has], box)
        # each episode's obstacles, padded to the most in the file: the j-th obstacle of
        # every row's episode at once
        quads = [obs.get(eid, np.zeros((0, 4, 2))) for eid in eids]
        n_obs = np.array([len(q) for q in quads], np.int64)
        if n_obs.any():
            pad = np.zeros((len(quads), int(n_obs.max()), 4, 2))
            for r, q in enumerate(quads):
                pad[r, : len(q)] = q
            of = np.repeat(np.arange(len(quads)), np.diff(bounds))
            for j in range(pad.shape[1]):
                m = np.flatnonzero(n_obs[of] > j)
                near[m] = np.minimum(near[m], _point_polygon_distance(px[m], py[m], pad[of[m], j]))
        new.append(pl.Series("nearest_object_m", near))
    return st[order].with_columns(*new)


# ============================================================================ features
def _aggregate(st: pl.DataFrame, cars: pl.DataFrame) -> pl.DataFrame:
    """``cars`` with their :data:`CAR_FEATURES`, from all their valid steps ``st`` (those
    alone at their step included: the distance and time-to-collision features are of the
    steps with another car, and ``ttc_below_3s`` is a share of all the car's steps)."""
    dt = float(cars["dt"][0])
    st = st.with_columns(
        (pl.col("accel").diff().over("episode_id", "agent_id") / dt).abs().alias("jerk_abs"),
        pl.col("yaw_rate").abs().alias("yaw_rate_abs"),
        pl.col("d").abs().alias("d_abs"),
    )
    agg = st.group_by("episode_id", "agent_id").agg(
        pl.col("speed").mean().alias("speed_mean"),
        pl.col("speed").std().fill_null(0).alias("speed_std"),
        *[pl.col("speed").quantile(q).alias(f"speed_p{round(q * 100):02d}")
          for q in (0.1, 0.5, 0.9)],
        pl.col("accel").mean().alias("accel_mean"),
        pl.col("accel").std().fill_null(0).alias("accel_std"),
        pl.col("accel").quantile(0.05).alias("accel_p05"),
        pl.col("accel").quantile(0.95).alias("accel_p95"),
        pl.col("jerk_abs").mean().fill_null(0).alias("jerk_abs_mean"),
        pl.col("jerk_abs").quantile(0.9).fill_null(0).alias("jerk_abs_p90"),
        pl.col("yaw_rate_abs").mean().alias("yaw_rate_abs_mean"),
        pl.col("yaw_rate_abs").quantile(0.9).alias("yaw_rate_abs_p90"),
        pl.col("d_abs").mean().alias("d_abs_mean"),
        pl.col("d_abs").max().alias("d_abs_max"),
        pl.col("edge_clearance_m").min().alias("edge_clearance_min"),
        pl.col("edge_clearance_m").mean().alias("edge_clearance_mean"),
        pl.col("other_distance").min().alias("other_distance_min"),
        pl.col("other_distance").quantile(0.1).alias("other_distance_p10"),
        pl.col("ttc_s").min().alias("ttc_min"),
        (pl.col("ttc_s") < 3.0).fill_null(False).mean().alias("ttc_below_3s"),  # of all steps
    )  # fmt: skip
    cars = cars.join(agg, on=["episode_id", "agent_id"], how="inner")
    horizon = pl.col("num_steps") * pl.col("dt")
    cars = cars.with_columns(
        (pl.col("yielder") == pl.col("agent_id")).cast(pl.Float64).alias("gave_way"),
        ((pl.col("yielder") >= 0) & (pl.col("yielder") != pl.col("agent_id")))
        .cast(pl.Float64).alias("other_gave_way"),
        # where it stopped to give way, as a fraction of the road from its own end
        pl.when(pl.col("yielder") == pl.col("agent_id"))
        .then(pl.when(pl.col("role") == "left").then(pl.col("yield_s"))
              .otherwise(pl.col("road_length_m") - pl.col("yield_s")) / pl.col("road_length_m"))
        .otherwise(0.0).alias("give_way_at"),
        pl.col("time_to_pass_s").is_not_null().cast(pl.Float64).alias("passed"),
        pl.col("time_to_pass_s").fill_null(horizon).alias("time_to_pass_s"),
        pl.when(pl.col("outcome") == "goal").then(pl.col("outcome_step") * pl.col("dt"))
        .otherwise(horizon).alias("time_to_finish_s"),
    )  # fmt: skip
    finite = [pl.when(pl.col(c).is_finite()).then(pl.col(c)).otherwise(None).alias(c)
              for c in CAR_FEATURES]  # fmt: skip
    return (
        cars.with_columns(pl.col(list(CAR_FEATURES)).cast(pl.Float64))
        .with_columns(finite)
        # a car never at a step with another: far from it, never on a collision course
        .with_columns(
            pl.col("other_distance_min", "other_distance_p10").fill_null(100.0),
            pl.col("ttc_min").fill_null(TTC_CAP_S),
        )
        .with_columns(pl.col(list(CAR_FEATURES)).fill_null(0.0))
    )


class _Styles:
    """Per-step histograms of :data:`STEP_FEATURES`, accumulated file by file, for each
    (level, policy, alpha) and each half of its episodes (by the parity of the episode's
    number: the noise floor compares the halves). A step with nothing to measure is not
    counted in that feature's histogram: no other car at the step for the time-to-collision,
    neither another car nor an obstacle for the nearest object."""

    def __init__(self):
        self.counts: dict[tuple, np.ndarray] = {}
        self.sums: dict[tuple, list[float]] = {}

    def add(self, st: pl.DataFrame, cars: pl.DataFrame) -> None:
        self.merge(self.counted(st, cars))

    @staticmethod
    def counted(st: pl.DataFrame, cars: pl.DataFrame) -> list[tuple]:
        """What :meth:`add` adds of the steps ``st`` of ``cars``, in its order: (key, half,
        histogram, sum, count) of each key (level, policy, alpha, feature)."""
        lab = cars.select("episode_id", "agent_id", "level", "policy", "alpha").with_columns(
            (pl.col("episode_id").str.extract(r"(\d+)$").cast(pl.Int64) % 2).alias("half")
        )
        names = [name for name in STEP_FEATURES if name in st.columns]
        st = st.select("episode_id", "agent_id", *names).join(lab, on=["episode_id", "agent_id"])
        out = []
        for (level, policy, alpha, half), g in st.group_by(
            ["level", "policy", "alpha", "half"], maintain_order=True
        ):
            for name in names:
                lo, hi = STEP_FEATURES[name][1]
                v = g[name].to_numpy().astype(np.float64)
                v = v[np.isfinite(v)]
                h = np.histogram(np.clip(v, lo, hi), bins=BINS, range=(lo, hi))[0]
                out.append(((level, policy, alpha, name), half, h, float(v.sum()), len(v)))
        return out

    def merge(self, counted: list[tuple]) -> None:
        """Add :meth:`counted`'s histograms and sums."""
        for key, half, h, total, n in counted:
            self.counts[key + (half,)] = self.counts.get(key + (half,), 0) + h
            tot = self.sums.setdefault(key, [0.0, 0])
            tot[0] += total
            tot[1] += n

    def report(self, level: int, policy: str, classes: list[float]) -> dict:
        out: dict = {}
        for name, (unit, (lo, hi)) in STEP_FEATURES.items():
            halves = {a: [self.counts.get((level, policy, a, name, k), np.zeros(BINS, np.int64))
                          for k in (0, 1)] for a in classes}  # fmt: skip
            hists = {a: h[0] + h[1] for a, h in halves.items()}
            if not any(h.sum() for h in hists.values()):
                continue
            sums = {a: self.sums.get((level, policy, a, name), [0.0, 0]) for a in classes}
            out[name] = {
                "unit": unit,
                "edges": np.linspace(lo, hi, BINS + 1).tolist(),
                "histograms": {f"{a:g}": hists[a].tolist() for a in classes},
                "mean": {f"{a:g}": s[0] / s[1] if s[1] else math.nan for a, s in sums.items()},
                "jsd_extremes": js_divergence(hists[classes[0]], hists[classes[-1]])
                if len(classes) > 1
                else math.nan,
                "jsd_neighbours": [
                    js_divergence(hists[a], hists[b])
                    for a, b in zip(classes, classes[1:], strict=False)
                ],
                "jsd_noise_floor": float(np.nanmean([js_divergence(*halves[a]) for a in classes])),
            }
        return out


def _file_features(path: Path, maps: Path, cars: pl.DataFrame, styled: bool) -> tuple:
    """One steps file's part of :func:`car_features`: its ``cars`` with their features, and
    (when ``styled``) its :meth:`_Styles.counted`."""
    st = _steps(path, maps, cars, obstacles=styled)
    return _aggregate(st, cars), _Styles.counted(st, cars) if styled else []


@contextmanager
def _pool(workers: int) -> Iterator[ProcessPoolExecutor | None]:
    """``workers`` spawned processes, each with its share of the cores for polars (unless
    ``POLARS_MAX_THREADS`` says), queued work cancelled when the block ends; None (this
    process) for one."""
    if workers <= 1:
        yield None
        return
    import multiprocessing as mp

    from ..io import environ

    threads = os.environ.get("POLARS_MAX_THREADS") or str(max(1, (os.cpu_count() or 1) // workers))
    with environ({"POLARS_MAX_THREADS": threads}):  # the processes start on the first submits
        pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"))
        try:
            yield pool
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def car_features(
    root: str | PathLike[str], splits: Sequence[str] = ("train", "test"),
    styles_of: Sequence[str] = ("test",),
    on_progress: Callable[[int, int, str], None] | None = None,
    levels: Sequence[int] | None = None, workers: int | None = 1,
) -> tuple[pl.DataFrame, _Styles]:  # fmt: skip
    """One row per labelled car and episode of ``splits`` (and of ``levels``, all when None)
    with its :data:`CAR_FEATURES`, level, split, policy and alpha; and the per-step
    histograms of the cars of ``styles_of``. Reads the steps files of ``levels`` one at a
    time in each of ``workers`` processes (memory: a shard each; 1: this process; None: 2
    where there are :data:`POOL_FILES` files or more and two cores, else 1), adds them up in
    the files' order (the same result for any ``workers``), and calls ``on_progress(done,
    total, file name)`` after each. More than one worker spawns processes, which import the
    caller's main module: a script must then guard its work with ``if __name__ ==
    "__main__":`` (the command line does)."""
    root = Path(root)
    ds = Dataset(root, schema=False)
    cars = _cars(ds, splits)
    if levels:
        cars = cars.filter(pl.col("level").is_in(list(levels)))
    cars = cars.rechunk()  # one chunk (not one a file read): each file filters it
    styles = _Styles()
    if cars.is_empty():
        return cars, styles
    split_of = dict(zip(cars["episode_id"], cars["split"], strict=True))
    parts = []
    files = ds.checked_files("steps", levels or None)
    listed_maps = set(ds.checked_files("maps"))
    if workers is None:
        workers = min(2, os.cpu_count() or 1) if len(files) >= POOL_FILES else 1
    with _pool(workers) as pool:
        todo = []  # (file name, its _file_features arguments, or their future; None: skipped)
        for path in files:
            ids = pl.read_parquet(path, columns=["episode_id"], hive_partitioning=False)
            ids = ids["episode_id"]
            split = split_of.get(ids[0]) if len(ids) else None
            if split is None:  # a shard without labelled cars (a baseline's, or another split's)
                todo.append((path.name, None))
                continue
            mine = cars.filter(pl.col("episode_id").is_in(ids.unique().implode()))
            level = level_of_data_folder(path.parent.name)
            if level is None:
                raise DatasetError(path, f"listed in {MANIFEST} outside a level-<L> folder")
            maps = ds.paths.shard_file("maps", level, path.stem)  # the shard's maps file
            if maps not in listed_maps:
                raise DatasetError(maps, f"not listed in {MANIFEST}, beside its steps file {path}")
            job = (path, maps, mine, split in styles_of)
            todo.append((path.name, job if pool is None else pool.submit(_file_features, *job)))
        for done, (name, job) in enumerate(todo, 1):
            if job is not None:
                part, counted = _file_features(*job) if pool is None else job.result()
                parts.append(part)
                styles.merge(counted)
            if on_progress:
                on_progress(done, len(todo), name)
    out = pl.concat(parts) if parts else cars.clear()
    return out.sort("level", "policy", "episode_id", "agent_id"), styles


# ============================================================================ classifier
def _fit_softmax(x: np.ndarray, y: np.ndarray, k: int, l2: float = 1e-3) -> np.ndarray:
    """Multinomial logistic regression weights (F + 1, k) by L-BFGS in float64 (a convex
    problem: the same data give the same fit, to the optimiser's tolerance)."""
    import torch

    xt = torch.as_tensor(np.column_stack([x, np.ones(len(x))]), dtype=torch.float64)
    yt = torch.as_tensor(np.array(y, dtype=np.int64))  # a copy: y may be a read-only view
    w = torch.zeros(xt.shape[1], k, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w], max_iter=500, tolerance_grad=1e-9, line_search_fn="strong_wolfe")

    def loss():
        opt.zero_grad()
        val = torch.nn.functional.cross_entropy(xt @ w, yt) + l2 * (w[:-1] ** 2).sum()
        val.backward()
        return val

    opt.step(loss)
    return w.detach().numpy()


def recoverability(
    train: pl.DataFrame, test: pl.DataFrame, features: Sequence[str] = CAR_FEATURES
) -> dict:
    """Predict each test car's alpha from its ``features`` (default :data:`CAR_FEATURES`)
    with a classifier fitted on the train cars: accuracy (Wilson 95 % interval) against
    chance, mean absolute error in alpha (and its standard error), the share within one grid
    step, the confusion matrix (rows: true alpha, columns: predicted)."""
    classes = sorted(set(train["alpha"].to_list()))
    if len(classes) < 2 or test.is_empty():
        return {"classes": classes, "cars_train": len(train), "cars_test": len(test)}
    xtr = train.select(features).to_numpy()
    xte = test.select(features).to_numpy()
    mu, sd = xtr.mean(0), xtr.std(0)
    sd[sd < 1e-9] = 1.0
    index = {a: i for i, a in enumerate(classes)}
    ytr = np.array([index[a] for a in train["alpha"]])
    w = _fit_softmax((xtr - mu) / sd, ytr, len(classes))
    logits = np.column_stack([(xte - mu) / sd, np.ones(len(xte))]) @ w
    pred = logits.argmax(1)
    alphas = np.asarray(classes)
    true_alpha = test["alpha"].to_numpy()
    known = np.isin(true_alpha, alphas)
    yte = np.array([index.get(a, -1) for a in true_alpha])
    hits = int((pred[known] == yte[known]).sum())
    n = int(known.sum())
    err = np.abs(alphas[pred] - true_alpha)
    confusion = np.zeros((len(classes), len(classes)), np.int64)
    np.add.at(confusion, (yte[known], pred[known]), 1)
    lo, hi = wilson(hits, n)
    return {
        "classes": classes,
        "cars_train": len(train),
        "cars_test": n,
        "accuracy": hits / n if n else math.nan,
        "accuracy_lo": lo,
        "accuracy_hi": hi,
        "chance": 1.0 / len(classes),
        "within_one_step": float((np.abs(pred[known] - yte[known]) <= 1).mean()) if n else math.nan,
        "mae_alpha": float(err.mean()),
        "mae_alpha_se": float(err.std(ddof=1) / math.sqrt(len(err))) if len(err) > 1 else math.nan,
        "confusion": confusion.tolist(),
    }


# ============================================================================ styles
def js_divergence(p: np.ndarray, q: np.ndarray) -> float:
    """Jensen-Shannon divergence of two histograms, base 2 (0 ... 1); NaN if either is empty."""
    p, q = np.asarray(p, float), np.asarray(q, float)
    if p.sum() <= 0 or q.sum() <= 0:
        return math.nan
    p, q = p / p.sum(), q / q.sum()
    m = 0.5 * (p + q)

    def kl(a):
        nz = a > 0
        return float((a[nz] * np.log2(a[nz] / m[nz])).sum())

    return max(0.0, 0.5 * kl(p) + 0.5 * kl(q))


def rates(cars: pl.DataFrame, classes: list[float]) -> dict:
    """Collision, off-road and goal rates of ``cars`` per alpha, with Wilson intervals."""
    out = {}
    for a in classes:
        sub = cars.filter(pl.col("alpha") == a)
        n = len(sub)
        row: dict = {"cars": n}
        for outcome in ("collision", "offroad", "goal"):
            k = int((sub["outcome"] == outcome).sum())
            lo, hi = wilson(k, n)
            row[outcome] = k / n if n else math.nan
            row[f"{outcome}_lo"], row[f"{outcome}_hi"] = lo, hi
        out[f"{a:g}"] = row
    return out


# ============================================================================ the report
def diversity(
    root: str | PathLike[str], levels: Sequence[int] | None = None,
    on_progress: Callable[[int, int, str], None] | None = None, workers: int | None = 1,
) -> dict:  # fmt: skip
    """The diversity report of a dataset (see the module docstring), as plain data:
    ``{"levels": {"<level>": {"<policy>": {"recoverability", "styles", "rates"}}},
    "paired": paired.paired_effects(...)}``;
    ``on_progress(done, total, file name)`` as it reads the steps files; ``workers`` as
    :func:`car_features` takes it (the same report for any). A table file that cannot be
    read is :class:`DatasetError` naming it."""
    ds = Dataset(root, schema=False)
    with naming_unreadable(lambda: [f for t in TABLES for f in ds.files(t)]):
        cars, styles = car_features(root, on_progress=on_progress, levels=levels,
                                    workers=workers)  # fmt: skip
        effects = paired_effects(root, levels)
    out: dict = {
        "car_features": list(CAR_FEATURES),
        "data_key": data_key(root, levels),
        "levels": {},
        "paired": effects,
    }
    if cars.is_empty():
        return out
    for (level, policy), group in cars.sort("level", "policy").group_by(
        ["level", "policy"], maintain_order=True
    ):
        if levels and level not in levels:
            continue
        train = group.filter(pl.col("split") == "train")
        test = group.filter(pl.col("split") == "test")
        classes = sorted(set(group["alpha"].to_list()))
        out["levels"].setdefault(str(level), {})[policy] = {
            "recoverability": recoverability(train, test),
            "recoverability_interaction": recoverability(train, test, INTERACTION_FEATURES),
            "styles": styles.report(level, policy, classes),
            "rates": rates(test, classes),
        }
    out["learned_vs_rule"] = {
        str(level): learned_vs_rule(group)
        for (level,), group in cars.sort("level").group_by(["level"], maintain_order=True)
        if (not levels or level in levels) and set(group["policy"]) >= {"pemn", "rule"}
    }
    return out


def learned_vs_rule(cars: pl.DataFrame) -> dict:
    """Can a learned (``pemn``) car be told from a rule-driver car of the same alpha? A
    logistic regression on the car's features and its alpha, fitted on the train split's
    cars of both policies and scored on the test split's: balanced accuracy (the mean of the
    two policies' recalls; chance 0.5) with a normal 95 % interval, from all the features and
    from the interaction features alone."""
    train = cars.filter(pl.col("split") == "train")
    test = cars.filter(pl.col("split") == "test")
    out: dict = {"cars_train": len(train), "cars_test": len(test)}
    if train["policy"].n_unique() < 2 or test["policy"].n_unique() < 2:
        return out
    ytr = (train["policy"] == "pemn").cast(pl.Int64).to_numpy()
    yte = (test["policy"] == "pemn").cast(pl.Int64).to_numpy()
    for name, feats in (("all", CAR_FEATURES), ("interaction", INTERACTION_FEATURES)):
        xtr = train.select(*feats, "alpha").to_numpy().astype(np.float64)
        xte = test.select(*feats, "alpha").to_numpy().astype(np.float64)
        mu, sd = xtr.mean(0), xtr.std(0)
        sd[sd < 1e-9] = 1.0
        w = _fit_softmax((xtr - mu) / sd, ytr, 2)
        pred = (np.column_stack([(xte - mu) / sd, np.ones(len(xte))]) @ w).argmax(1)
        recalls, var = [], 0.0
        for c in (0, 1):
            m = yte == c
            r = float((pred[m] == c).mean())
            recalls.append(r)
            var += r * (1 - r) / max(int(m.sum()), 1) / 4
        ba, half = float(np.mean(recalls)), 1.959963984540054 * math.sqrt(var)
        out[name] = {"balanced_accuracy": ba, "lo": max(0.0, ba - half),
                     "hi": min(1.0, ba + half)}  # fmt: skip
    return out


def data_key(root: str | PathLike[str], levels: Sequence[int] | None = None) -> str:
    """What a diversity report measured: a digest of the manifest's entries (path and
    sha256) of the tables it reads, of ``levels`` (all when none), of the package version
    and of the measurement's code (the sha256 of this module, of :mod:`.paired` and of
    :mod:`.record`, whose time-to-collision it uses; not of the helpers further down, such
    as :mod:`pemn_datagen.stats`). A report whose ``data_key`` matches is the same
    measurement, so the HTML report reuses it."""
    entries = Dataset(root, schema=False).entries
    read = sorted(
        (str(e.get("path")), str(e.get("sha256")))
        for e in entries
        if isinstance(e, dict) and str(e.get("path", "")).startswith(tuple(f"{t}/" for t in TABLES))
    )
    code = [sha256_file(m) for m in (__file__, paired.__file__, record.__file__)]
    what = {"version": package_version(), "code": code, "levels": sorted(levels or []),
            "files": read}  # fmt: skip
    blob = json.dumps(what, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()
