"""Rule-driver traffic as a policy kind: its shards, and what a dataset records of them."""

from __future__ import annotations

import polars as pl

from pemn_datagen.config import load_spec
from pemn_datagen.pipeline.build import build, plan_shards


def test_plan_adds_rule_pairs_after_the_learned_ones():
    base = load_spec("smoke")
    spec = load_spec("smoke", ["generation.rule=true"])
    learned, both = plan_shards(base), plan_shards(spec)
    assert both[: len(learned)] != [] and [s for s in both if s.algo != "rule"] == learned
    rule = [s for s in both if s.algo == "rule" and not s.scenes]
    grid = spec.personality.alphas
    per_level_split = len(grid) ** 2
    assert len(rule) == per_level_split * len(spec.levels) * 3  # train, val, test
    # and the counterfactual scene (smoke: one a level) of every rule pair
    scene = [s for s in both if s.algo == "rule" and s.scenes]
    assert len(scene) == per_level_split * len(spec.levels)
    assert {s.alphas for s in rule} == {(a, b) for a in grid for b in grid}
    # their episodes come after the learned pairs': new maps, the others' unchanged
    for s in rule:
        assert s.first >= max(x.first + x.count for x in learned if not x.scenes and
                              (x.level, x.split) == (s.level, s.split))  # fmt: skip


def test_rule_only_dataset(tmp_path):
    spec = load_spec(
        "smoke",
        ["training.algorithms=[]", "generation.rule=true",
         "generation.episodes_per_pair={train: 2, val: 0, test: 1}",
         "generation.counterfactual.scenes=0"],
    )  # fmt: skip
    summary = build(spec, tmp_path / "ds", workers=1, report=False)
    assert summary.episodes == 2 * 4 * 3
    assert not (tmp_path / "ds" / "population").exists() or not any(
        (tmp_path / "ds" / "population").rglob("job.json")
    )
    agents = pl.read_parquet(tmp_path / "ds" / "agents", hive_partitioning=False)
    assert set(agents["policy"]) == {"rule"} and agents["checkpoint"].is_null().all()
    assert set(agents["alpha"].round(3)) == {0.0, 1.0}
    # a car's label is its own end's alpha
    ep = agents.filter(pl.col("episode_id").str.contains("-rule-0.0-1.0-"))
    assert ep.filter(pl.col("role") == "left")["alpha"].to_list() == [0.0] * 6  # 2 levels x 3
    assert ep.filter(pl.col("role") == "right")["alpha"].to_list() == [1.0] * 6
