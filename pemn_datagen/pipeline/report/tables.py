"""The report's tables: the dataset's own Parquet files read lazily (only the needed
columns), and the outcome statistics by policy, level, personality pair and alpha."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from ...sim.codes import OUTCOMES  # noqa: E402
from ...stats import wilson  # noqa: E402

PEMN = "pemn"
TAIL_STEPS = 25
CAR_SIZE = (5.0, 2.0)  # default length, width [m] when the agents table has no size columns
DPI = 100
ALPHA_DECIMALS = 4  # personality values are grouped after rounding (float32 in the tables)
SPLIT_ORDER = ("train", "val", "validation", "test")
POLICY_ORDER = (PEMN, "mappo", "ippo", "mfpo", "rule")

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


def _part_files(root: Path, table: str) -> list[Path]:
    """The files of one table that the manifest lists, each checked against it: a file it
    does not list is not read, one that changed is named in a :class:`DatasetError`."""
    from ...data.dataset import Dataset

    return Dataset(root, schema=False).checked_files(table)


def _scan(root: Path, table: str) -> pl.LazyFrame | None:
    """Lazy scan of one table, or None when it has no Parquet files (:func:`_part_files`).
    Every file stores its ``level``."""
    files = _part_files(root, table)
    if not files:
        return None
    return pl.scan_parquet([str(p) for p in files], hive_partitioning=False)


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


def pair_agents(agents: pl.DataFrame, episodes: pl.DataFrame, policy: str = PEMN) -> pl.DataFrame:
    """Agents (with an outcome) of the personality episodes of ``policy`` (PeMN, or the rule
    driver): both cars driven by it with a personality. Adds ``a_left``, ``a_right``
    (rounded), ``a_own`` and ``a_mean``."""
    pairs = episodes.filter(
        (pl.col("policy_left") == policy)
        & (pl.col("policy_right") == policy)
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
