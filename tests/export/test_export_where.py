"""``--where`` keeps the episodes the loaders' filter keeps, and only those."""

from __future__ import annotations

import polars as pl
import pytest

from pemn_datagen.data.loaders import Filter
from pemn_datagen.export import ExportError, export_dataset, parse_where


def _ids(out) -> set[str]:
    return set(pl.read_parquet(out / "tracks.parquet")["episode_id"])


def test_level_and_split(built, tmp_path, tables):
    out = tmp_path / "sn"
    s = export_dataset(built, "scenarionet", out, where=parse_where(["level=3", "split=train"]))
    eps = tables["episodes"]
    want = set(eps.filter((pl.col("level") == 3) & (pl.col("split") == "train"))["episode_id"])
    assert want and want != set(eps["episode_id"])
    assert _ids(out) == want and s.episodes == s.scenarios == len(want)
    assert {p.parent.name for p in out.glob("*/sd_*.pkl")} == {"train"}
    side = pl.read_parquet(out / "tracks.parquet")
    assert set(side["level"]) == {3} and set(side["split"]) == {"train"}


def test_policy_and_alpha(built, tmp_path):
    out = tmp_path / "av2"
    export_dataset(built, "scenarionet", out, where={"policy": "pemn", "alpha": (0.0, 0.5)})
    ids = _ids(out)
    # the smoke grid is alpha in {0, 1}: only the pemn pair (0, 0) lies in [0, 0.5]
    assert ids and all("-pemn-0.0-0.0-" in i for i in ids)
    side = pl.read_parquet(out / "tracks.parquet").filter(pl.col("kind") == "car")
    assert set(side["policy"]) == {"pemn"} and side["alpha"].max() <= 0.5


def test_counterfactual_scenes_only_or_one_scene(built, tmp_path, tables):
    eps = tables["episodes"]
    scenes = eps.filter(pl.col("scene_id").is_not_null())
    assert 0 < len(scenes) < len(eps)
    out = tmp_path / "cf"
    export_dataset(built, "scenarionet", out, where=parse_where(["counterfactual=true"]))
    assert _ids(out) == set(scenes["episode_id"])
    one = tmp_path / "one"
    export_dataset(built, "scenarionet", one, where=parse_where(["scene_id=L3-test-s000000"]))
    want = set(scenes.filter(pl.col("scene_id") == "L3-test-s000000")["episode_id"])
    assert len(want) > 1 and _ids(one) == want  # every pair's drive of the scene
    side = pl.read_parquet(one / "tracks.parquet")
    assert set(side["scene_id"]) == {"L3-test-s000000"}


def test_parse_where_reads_yaml_values_as_the_loaders_mapping():
    got = parse_where(["level=[1, 3]", "alpha=[0, 0.4]", "split=train", "outcome=goal",
                       "alpha_left=[null, 0.5]", "policy=pemn", "counterfactual=true",
                       "scene_id=[L1-test-s000000, L3-test-s000001]"])  # fmt: skip
    want = {"level": [1, 3], "alpha": (0, 0.4), "split": "train", "outcome": "goal",
            "alpha_left": (None, 0.5), "policy": "pemn", "counterfactual": True,
            "scene_id": ["L1-test-s000000", "L3-test-s000001"]}  # fmt: skip
    assert got == Filter.of(want)
    assert parse_where(None) == Filter()
    for items, what in (
        (["level"], "expected KEY=VALUE"),
        (["=3"], "expected KEY=VALUE"),
        (["level=1", "level=3"], "given twice"),
        (["colour=red"], "unknown keys ['colour']"),
        (["alpha=[0,"], "not a YAML value"),
        (["alpha=[0.6, 0.2]"], "low 0.6 > high 0.2"),
        (["level=one"], "expected integers"),
        (["level=99999999999999999999999"], "outside the column's int32 range"),
        (["outcome=crash"], "unknown outcomes ['crash']"),
        (["alpha=.nan"], "NaN is not a bound"),
        (["alpha=[0, .nan]"], "NaN is not a bound"),
        (["policy="], "no value"),
        (["counterfactual=3"], "expected true or false"),
    ):
        with pytest.raises(ExportError, match=r"^--where"):
            parse_where(items)
        with pytest.raises(ExportError, match=what.replace("[", r"\[").replace("]", r"\]")):
            parse_where(items)
