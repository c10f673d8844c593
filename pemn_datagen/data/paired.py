"""The effect of one car's personality with the scene held fixed, from counterfactual scenes.

A counterfactual scene (``generation.counterfactual``) is one map and start state driven by
every personality pair. Changing one car's alpha from a to b while the other car keeps
alpha c, the scene gives both outcomes: the difference is the effect of that change alone,
with the map, the spawns, the speeds and the delays the same. For each level, each policy
whose cars carry an alpha (``pemn``, ``rule``) and each change (the grid's lowest alpha to
its highest, and each step to the next), over both cars and every alpha c of the other:

- ``flip_give_way``: how often the change changes who gives way (the left car, the right
  car, or neither); ``flip_collision``: how often it changes whether there is a collision.
  Only pairing can measure these: they compare two runs of one scene.
- ``d_gives_way``: the change in how often the changed car gives way (b minus a);
  ``d_collision``: in the collision rate; ``d_time_to_pass_s``: in the time until the cars
  have passed (both runs passed); ``d_min_ttc_s``: in the least time-to-collision (capped
  at :data:`TTC_CAP_S`).

Each paired figure is the mean over scenes of the scene's mean difference, with a 95 % t
interval over scenes (the scene is the unit: its pairs share the map). Beside the four
differences stands the estimate from the ordinary episodes of the scenes' split, where every
episode has a map of its own: the difference of the two groups' means (averaged over c and
both cars the same way) with a normal 95 % interval from the groups' standard errors. The
``efficiency`` says how many ordinary episodes one scene episode is worth for the same
standard error (the ratio of variance times episodes used; the t interval's extra width
with few scenes is not in it). Scenes in which only one end's
cars drive (``solo``) have no interaction and are left out, as are solo ordinary episodes.

>>> effects = paired_effects(root)    # {"levels": {"1": {"rule": {...}}}}
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from os import PathLike
from pathlib import Path

import numpy as np
import polars as pl

from ..stats import Z95, t_interval
from .dataset import Dataset

__all__ = ["DIFFERENCES", "FLIPS", "TTC_CAP_S", "paired_effects", "summary_rows"]

TTC_CAP_S = 10.0  # the least time-to-collision of cars never on a collision course [s]
FLIPS = ("flip_give_way", "flip_collision")
#: the differences (b minus a) measured both ways: name -> (episode quantity, unit)
DIFFERENCES: dict[str, tuple[str, str]] = {
    "d_gives_way": ("gives_way", ""),
    "d_collision": ("collision", ""),
    "d_time_to_pass_s": ("time_to_pass_s", "s"),
    "d_min_ttc_s": ("min_ttc_s", "s"),
}
_RATES = ("d_gives_way", "d_collision")  # differences of rates lie in [-1, 1]
PERSONALITY_POLICIES = ("pemn", "rule")
_EPISODE_COLUMNS = ["episode_id", "level", "split", "scene_id", "solo", "policy_left",
                    "policy_right", "alpha_left", "alpha_right", "collision", "time_to_pass_s",
                    "min_ttc_s", "yielder"]  # fmt: skip


def _episodes(root: Path) -> pl.DataFrame:
    """The two-ended episodes of the personality policies: level, split, scene, the pair's
    alphas and the outcome quantities, with ``yield_role`` (who gave way: left, right, or
    null for neither)."""
    ds = Dataset(root, schema=False)
    scan = lambda t, cols: pl.scan_parquet(  # noqa: E731
        ds.checked_files(t), hive_partitioning=False
    ).select(cols)
    roles = scan("agents", ["episode_id", "agent_id", "role"]).rename(
        {"agent_id": "yielder", "role": "yield_role"}
    )
    return (
        scan("episodes", _EPISODE_COLUMNS)
        .filter(
            ~pl.col("solo")
            & (pl.col("policy_left") == pl.col("policy_right"))
            & pl.col("policy_left").is_in(list(PERSONALITY_POLICIES))
            & pl.col("alpha_left").is_not_null()
            & pl.col("alpha_right").is_not_null()
        )
        .join(roles, on=["episode_id", "yielder"], how="left")
        .with_columns(
            pl.col("alpha_left").cast(pl.Float64).round(4),
            pl.col("alpha_right").cast(pl.Float64).round(4),
            pl.col("collision").cast(pl.Float64),
            pl.col("min_ttc_s").fill_nan(None).fill_null(TTC_CAP_S).clip(upper_bound=TTC_CAP_S),
        )
        .rename({"policy_left": "policy"})
        .drop("policy_right", "solo", "yielder")
        .collect()
    )


def _as_changed(ep: pl.DataFrame) -> pl.DataFrame:
    """Each episode twice, once per car as "the changed car": its alpha (``a``), the other's
    (``c``), whether it gave way and who gave way (``who``: 0 neither, 1 the changed car, 2
    the other)."""
    out = []
    for me, other in (("left", "right"), ("right", "left")):
        out.append(
            ep.select(
                "episode_id",
                "level",
                "policy",
                "scene_id",
                "collision",
                "time_to_pass_s",
                "min_ttc_s",
                pl.lit(me).alias("car"),
                pl.col(f"alpha_{me}").alias("a"),
                pl.col(f"alpha_{other}").alias("c"),
                (pl.col("yield_role") == me).fill_null(False).cast(pl.Float64).alias("gives_way"),
                pl.when(pl.col("yield_role").is_null())
                .then(0)
                .when(pl.col("yield_role") == me)
                .then(1)
                .otherwise(2)
                .alias("who"),
            )  # fmt: skip
        )
    return pl.concat(out)


def _changes(grid: list[float]) -> list[tuple[float, float]]:
    steps = list(zip(grid, grid[1:], strict=False))
    extremes = [(grid[0], grid[-1])] if len(grid) > 2 else []
    return extremes + steps


def _bounds(name: str) -> tuple[float, float]:
    if name in FLIPS:
        return (0.0, 1.0)
    return (-1.0, 1.0) if name in _RATES else (-math.inf, math.inf)


def _interval(values: np.ndarray, bounds: tuple[float, float]) -> dict:
    v = values[np.isfinite(values)]
    lo, hi = t_interval(v, bounds=bounds)
    se = float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else math.nan
    return {"mean": float(v.mean()) if len(v) else math.nan, "lo": lo, "hi": hi, "se": se,
            "n": len(v)}  # fmt: skip


def _paired(cf: pl.DataFrame, a: float, b: float) -> dict:
    """The paired figures of the change a -> b: per scene the mean of its (c, car) differences,
    then the mean and t interval over scenes."""
    key = ["scene_id", "car", "c"]
    cols = ["episode_id", "who", "collision",
            *(q for q, _ in DIFFERENCES.values() if q != "collision")]  # fmt: skip
    lo = cf.filter(pl.col("a") == a).select(*key, *cols)
    hi = cf.filter(pl.col("a") == b).select(*key, *cols)
    both = lo.join(hi, on=key, suffix="_b")
    if both.is_empty():
        return {}
    exprs = [
        (pl.col("who") != pl.col("who_b")).cast(pl.Float64).mean().alias("flip_give_way"),
        (pl.col("collision") != pl.col("collision_b")).cast(pl.Float64).mean()
        .alias("flip_collision"),
    ]  # fmt: skip
    for name, (q, _) in DIFFERENCES.items():
        exprs.append((pl.col(f"{q}_b") - pl.col(q)).mean().alias(name))  # nulls left out
    per_scene = both.group_by("scene_id").agg(exprs).sort("scene_id")
    used = pl.concat([both["episode_id"], both["episode_id_b"]]).n_unique()
    out = {"scenes": per_scene.height, "episodes": used}
    for name in (*FLIPS, *DIFFERENCES):
        vals = per_scene[name].cast(pl.Float64).fill_null(np.nan).to_numpy()
        bounds = (
            (0.0, 1.0)
            if name in FLIPS
            else (-1.0, 1.0)
            if name in _RATES
            else (-math.inf, math.inf)
        )
        out[name] = _interval(vals, bounds)
    return out


def _unpaired(ordinary: pl.DataFrame, a: float, b: float) -> dict:
    """The same differences from ordinary episodes: per (car, c) the difference of the two
    groups' means, averaged, with a normal interval from the groups' standard errors."""
    out: dict = {"episodes": ordinary.filter(pl.col("a").is_in([a, b]))["episode_id"].n_unique()}
    for name, (q, _) in DIFFERENCES.items():
        diffs, variances = [], []
        g = ordinary.filter(pl.col("a").is_in([a, b]) & pl.col(q).is_not_null())
        stats = (
            g.group_by("car", "c", "a")
            .agg(pl.col(q).mean().alias("m"), pl.col(q).var().alias("v"), pl.len().alias("n"))
            .sort("car", "c", "a")
        )
        for (_car, _c), s in stats.group_by("car", "c", maintain_order=True):
            at = {r["a"]: r for r in s.iter_rows(named=True)}
            if a not in at or b not in at or min(at[a]["n"], at[b]["n"]) < 2:
                continue
            diffs.append(at[b]["m"] - at[a]["m"])
            variances.append(at[b]["v"] / at[b]["n"] + at[a]["v"] / at[a]["n"])
        if not diffs:
            out[name] = {"mean": math.nan, "lo": math.nan, "hi": math.nan, "se": math.nan, "n": 0}
            continue
        mean = float(np.mean(diffs))
        se = math.sqrt(float(np.sum(variances))) / len(diffs)
        bound = 1.0 if name in _RATES else math.inf
        out[name] = {"mean": mean, "lo": max(-bound, mean - Z95 * se),
                     "hi": min(bound, mean + Z95 * se), "se": se, "n": len(diffs)}  # fmt: skip
    return out


def _efficiency(paired: dict, unpaired: dict) -> float:
    """Ordinary episodes one scene episode is worth for the same standard error: the median
    over the differences both measured of (unpaired se^2 x its episodes) / (paired se^2 x its
    episodes)."""
    ratios = []
    for name in DIFFERENCES:
        sp, su = (
            paired.get(name, {}).get("se", math.nan),
            unpaired.get(name, {}).get("se", math.nan),
        )
        if math.isfinite(sp) and math.isfinite(su) and sp > 0:
            ratios.append((su**2 * unpaired["episodes"]) / (sp**2 * paired["episodes"]))
    return float(np.median(ratios)) if ratios else math.nan


def paired_effects(root: str | PathLike[str], levels: Sequence[int] | None = None) -> dict:
    """The paired effect of personality (see the module docstring), as plain data:
    ``{"levels": {"<level>": {"<policy>": {"split", "scenes", "changes": [...]}}}}``, each
    change ``{"from", "to", "paired": {...}, "unpaired": {...}, "efficiency"}``; levels and
    policies without counterfactual scenes are absent."""
    root = Path(root)
    ep = _episodes(root)
    out: dict = {"levels": {}}
    if ep.is_empty():
        return out
    scene = ep.filter(pl.col("scene_id").is_not_null())
    for (level, policy), cf_ep in scene.group_by(["level", "policy"]):
        if levels and level not in levels:
            continue
        splits = sorted(set(cf_ep["split"].to_list()))
        ordinary = ep.filter(
            pl.col("scene_id").is_null() & (pl.col("level") == level)
            & (pl.col("policy") == policy) & pl.col("split").is_in(splits)
        )  # fmt: skip
        cf, ordinary_c = _as_changed(cf_ep), _as_changed(ordinary)
        grid = sorted(set(cf["a"].to_list()) | set(cf["c"].to_list()))
        changes = []
        for a, b in _changes(grid):
            paired = _paired(cf, a, b)
            if not paired:
                continue
            unpaired = _unpaired(ordinary_c, a, b)
            changes.append({"from": a, "to": b, "paired": paired, "unpaired": unpaired,
                            "efficiency": _efficiency(paired, unpaired)})  # fmt: skip
        out["levels"].setdefault(str(level), {})[policy] = {
            "split": ",".join(splits),
            "scenes": cf_ep["scene_id"].n_unique(),
            "ordinary_episodes": ordinary.height,
            "changes": changes,
        }
    by_level = sorted(out["levels"].items(), key=lambda kv: int(kv[0]))
    out["levels"] = {k: dict(sorted(v.items())) for k, v in by_level}
    return out


def summary_rows(effects: dict) -> list[dict]:
    """One flat row per (level, policy, change) of :func:`paired_effects`."""
    rows = []
    for level, policies in effects.get("levels", {}).items():
        for policy, rep in policies.items():
            for ch in rep["changes"]:
                row = {"level": int(level), "policy": policy, "from": ch["from"],
                       "to": ch["to"], "scenes": ch["paired"]["scenes"],
                       "efficiency": ch["efficiency"]}  # fmt: skip
                for name in FLIPS:
                    row[name] = ch["paired"][name]
                for name in DIFFERENCES:
                    row[name] = ch["paired"][name]
                    row[f"{name}_unpaired"] = ch["unpaired"][name]
                rows.append(row)
    return rows


def _ci(d: dict, signed: bool = True) -> str:
    def num(x: float) -> str:
        if x != x:
            return "–"
        return f"{x:+.2f}" if signed else f"{x:.2f}"

    return f"{num(d['mean'])} [{num(d['lo'])}, {num(d['hi'])}]"


#: the columns of :func:`text_rows`, in order
TEXT_HEADERS = (
    "level", "policy", "α change", "scenes", "flips who gives way", "flips collision",
    "Δ gives way: paired", "unpaired", "Δ time to pass [s]: paired", "unpaired",
    "Δ min TTC [s]: paired", "unpaired", "episodes worth",
)  # fmt: skip
TEXT_LEGEND = (
    "α change: one car's alpha from → to, the other car's held (every alpha of the grid, both "
    "cars); flips: share of a scene's runs in which the change changes who gives way / whether "
    "there is a collision; Δ: the change in how often the changed car gives way, in the time "
    "until the cars have passed and in the least time-to-collision, paired (same scene, mean "
    "and 95 % t interval over scenes) and unpaired (ordinary episodes of the same split, each "
    "on its own map: difference of means, 95 % normal interval); episodes worth: ordinary "
    "episodes one scene episode is worth for the same standard error (median over the Δs)"
)


def text_rows(effects: dict) -> list[list[str]]:
    """:func:`summary_rows` as text cells under :data:`TEXT_HEADERS`."""
    out = []
    for r in summary_rows(effects):
        eff = r["efficiency"]
        out.append([
            str(r["level"]), r["policy"], f"{r['from']:g} → {r['to']:g}", str(r["scenes"]),
            _ci(r["flip_give_way"], False), _ci(r["flip_collision"], False),
            _ci(r["d_gives_way"]), _ci(r["d_gives_way_unpaired"]),
            _ci(r["d_time_to_pass_s"]), _ci(r["d_time_to_pass_s_unpaired"]),
            _ci(r["d_min_ttc_s"]), _ci(r["d_min_ttc_s_unpaired"]),
            "–" if eff != eff else f"{eff:.1f}",
        ])  # fmt: skip
    return out
