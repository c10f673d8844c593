"""A dataset's counterfactual scenes as the viewer reads them: which scenes there are, the
policy pairs that drove one, and which of those pairs a scene page shows.

A counterfactual scene is one map and start state that every policy pair of the build drove
(``generation.counterfactual``); each pair's run is an ordinary episode whose ``scene_id``
names the scene. A scene of the default spec has 75 pairs (PeMN's and the rule driver's
6 x 6 alpha grids and three baselines): too many panels for one page, so a page shows one
policy's grid thinned to evenly spaced alphas (:func:`choose_scene_pairs`).
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import polars as pl

from .figures import _fmt_alpha
from .tables import _project, _scan

__all__ = [
    "DEFAULT_MAX_PANELS",
    "GRID_POLICIES",
    "PanelChoice",
    "choose_report_scene",
    "choose_scene_pairs",
    "scene_index",
    "scene_pairs",
]

DEFAULT_MAX_PANELS = 9  # a 3 x 3 grid of panels
GRID_POLICIES = ("pemn", "rule")  # shown by default, the first the scene has: alpha grids
ALL = "all"  # --policy all: every policy of the scene

PAIR_COLUMNS: dict[str, Any] = {
    "episode_id": pl.String,
    "level": pl.Int32,
    "split": pl.String,
    "scene_id": pl.String,
    "policy_left": pl.String,
    "policy_right": pl.String,
    "alpha_left": pl.Float64,
    "alpha_right": pl.Float64,
    "outcome_left": pl.String,
    "outcome_right": pl.String,
    "yielder": pl.Int32,
}


class SceneError(ValueError):
    """A scene that cannot be shown; the message names the dataset and the scene."""


def _scenes(root: Path) -> pl.LazyFrame:
    """The episodes of the dataset's counterfactual scenes, :data:`PAIR_COLUMNS`."""
    lf = _scan(Path(root), "episodes")
    if lf is None:
        raise SceneError(f"{root}: no episodes table; not a dataset directory (run build first)")
    return _project(lf, PAIR_COLUMNS).filter(pl.col("scene_id").is_not_null())


def scene_index(root: Path) -> pl.DataFrame:
    """Every counterfactual scene of the dataset at ``root``: scene_id, level, split and
    ``pairs`` (how many policy pairs drove it), ordered by level and id."""
    return (
        _scenes(root)
        .group_by("scene_id")
        .agg(pl.col("level").first(), pl.col("split").first(), pl.len().alias("pairs"))
        .sort("level", "scene_id")
        .collect()
    )


def scene_pairs(root: Path, scene_id: str) -> pl.DataFrame:
    """The episodes of one scene (:data:`PAIR_COLUMNS` and ``policy``, the pair's policy
    name: ``rule``, or ``a/b`` for two; alphas null for a baseline), ordered by policy,
    then left and right alpha. :class:`SceneError` for a scene the dataset lacks, naming
    the closest id."""
    rows = _scenes(root).filter(pl.col("scene_id") == scene_id).collect()
    if rows.is_empty():
        known = scene_index(root)["scene_id"].to_list()
        if not known:
            raise SceneError(
                f"{root}: no counterfactual scenes in the dataset (build with "
                "generation.counterfactual.scenes > 0)"
            )
        close = difflib.get_close_matches(scene_id, known, n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise SceneError(
            f"{root}: no scene {scene_id!r} in the dataset ({hint}list the ids with: "
            f"pemn-datagen show {root} --list-scenes)"
        )
    left, right = pl.col("policy_left").fill_null("?"), pl.col("policy_right").fill_null("?")
    policy = pl.when(left == right).then(left).otherwise(pl.concat_str(left, pl.lit("/"), right))
    alphas = pl.col("alpha_left", "alpha_right").fill_nan(None)  # a baseline's: none
    return rows.with_columns(alphas, policy.alias("policy")).sort(
        "policy", "alpha_left", "alpha_right", "episode_id", nulls_last=True
    )


@dataclass(frozen=True)
class PanelChoice:
    """The pairs a scene page shows."""

    episode_ids: list[str]  # in panel order: by policy, then left, then right alpha
    columns: int | None  # panels per row: the alpha grid's width, None when not one grid
    note: str  # what was shown, for the page ("9 of 36 pairs: ...")


def _spread(values: Sequence[float], k: int) -> list[float]:
    """``k`` of the sorted ``values``, evenly spaced, both ends included (one: the middle)."""
    vs = sorted(set(values))
    if k >= len(vs):
        return vs
    if k == 1:
        return [vs[(len(vs) - 1) // 2]]
    return sorted({vs[round(i * (len(vs) - 1) / (k - 1))] for i in range(k)})


def choose_scene_pairs(
    pairs: pl.DataFrame, policies: Sequence[str] | None = None, max_panels: int = DEFAULT_MAX_PANELS
) -> PanelChoice:
    """Which of a scene's ``pairs`` (:func:`scene_pairs`) a page shows, at most
    ``max_panels``. ``policies``: the pairs in which a car drove one of these (``all``:
    every pair); by default the first of :data:`GRID_POLICIES` that the scene has, else
    every pair. When more pairs than panels remain, each alpha grid is thinned to the k x k
    pairs of evenly spaced left and right alphas, ends included, for the largest k that
    fits beside the baselines (one panel each); else the first ``max_panels`` in order.
    :class:`SceneError` for a policy no car of the scene drove."""
    if max_panels < 1:
        raise SceneError(f"max_panels: {max_panels}; give at least 1")
    have = sorted(set(pairs["policy_left"].drop_nulls()) | set(pairs["policy_right"].drop_nulls()))
    if policies is None:
        wanted = next(([p] for p in GRID_POLICIES if p in have), have)
    elif ALL in policies:
        wanted = have
    else:
        bad = [p for p in policies if p not in have]
        if bad:
            raise SceneError(
                f"--policy: no pair of policy {bad[0]!r} drove the scene (its policies: "
                f"{', '.join(have)}; or {ALL})"
            )
        wanted = list(policies)
    keep = pairs.filter(pl.col("policy_left").is_in(wanted) | pl.col("policy_right").is_in(wanted))
    has_alpha = pl.col("alpha_left").is_not_null() & pl.col("alpha_right").is_not_null()
    gridded = keep.filter(has_alpha)
    grids = gridded["policy"].unique(maintain_order=True).to_list()
    baselines = keep.height - gridded.height
    how = ""
    chosen = keep
    if keep.height > max_panels:
        room = max_panels - baselines
        if grids and room >= len(grids):
            k = math.isqrt(room // len(grids))
            lefts = _spread(gridded["alpha_left"].to_list(), k)
            rights = _spread(gridded["alpha_right"].to_list(), k)
            on = pl.col("alpha_left").is_in(lefts) & pl.col("alpha_right").is_in(rights)
            chosen = keep.filter(on | ~has_alpha)
            same = lefts == rights
            how = (
                f"α left and right in {{{', '.join(map(_fmt_alpha, lefts))}}}"
                if same
                else f"α left in {{{', '.join(map(_fmt_alpha, lefts))}}}, "
                f"right in {{{', '.join(map(_fmt_alpha, rights))}}}"
            )
        chosen = chosen.head(max_panels)
    columns = None
    if len(grids) == 1 and not baselines and chosen.height:
        n_right = chosen["alpha_right"].n_unique()
        if chosen.height == n_right * chosen["alpha_left"].n_unique():
            columns = n_right  # a row per left alpha, a column per right alpha
    shown = ", ".join(wanted)
    note = f"{chosen.height} of {pairs.height} pairs: {shown}" + (f", {how}" if how else "")
    return PanelChoice(chosen["episode_id"].to_list(), columns, note)


def choose_report_scene(root: Path, level: int) -> str | None:
    """The scene the report shows for ``level``: the one whose pairs' results differ most
    (the most distinct left outcome, right outcome and yielder), the first by id among
    equals; None when the level has no scenes."""
    try:
        lf = _scenes(root)
    except SceneError:
        return None
    spread = (
        lf.filter(pl.col("level") == level)
        .group_by("scene_id")
        .agg(pl.struct("outcome_left", "outcome_right", "yielder").n_unique().alias("kinds"))
        .sort(pl.col("kinds"), pl.col("scene_id"), descending=[True, False])
        .collect()
    )
    return spread["scene_id"][0] if spread.height else None
