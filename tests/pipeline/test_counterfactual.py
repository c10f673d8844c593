"""Counterfactual scenes: the same map and start state driven by every policy pair."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from pemn_datagen.config import SpecError, load_spec
from pemn_datagen.config.spec import SCENE_SEEDS
from pemn_datagen.data.loaders import EpisodeDataset, SceneBatchSampler, collate_episodes
from pemn_datagen.data.paired import paired_effects
from pemn_datagen.pipeline.build import plan_shards
from tests.conftest import ROOT, build_rule_only

SMOKE = ROOT / "specs" / "smoke.yaml"
SCENES = ["generation.counterfactual={scenes: 3, split: test}"]


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> Path:
    """Rule drivers of both alphas on the smoke levels, with 3 counterfactual scenes a level."""
    return build_rule_only(tmp_path_factory, "{train: 4, val: 1, test: 4}", False, SCENES)


def _manifest(root: Path) -> dict[str, str]:
    doc = json.loads((root / "manifest.json").read_text())
    return {e["path"]: e["sha256"] for e in doc["files"]}


def test_a_scene_count_that_does_not_fit_and_an_unknown_split_name_their_field():
    with pytest.raises(SpecError, match=r"generation\.counterfactual\.scenes: .* do not fit"):
        load_spec(SMOKE, [f"generation.counterfactual.scenes={SCENE_SEEDS + 1}"])
    with pytest.raises(SpecError, match=r"generation\.counterfactual\.split: 'val' is not one"):
        load_spec(SMOKE, ["generation.episodes_per_pair={train: 2, test: 1}",
                          "generation.counterfactual.split=val"])  # fmt: skip
    with pytest.raises(SpecError, match=r"generation\.counterfactual\.split"):
        load_spec(SMOKE, ["generation.counterfactual.split=holdout"])


def test_every_pair_drives_the_same_scene_maps_and_none_is_an_ordinary_map():
    spec = load_spec(SMOKE, ["generation.rule=true", *SCENES])
    shards = plan_shards(spec)
    seed = spec.generation.seed
    ordinary = {m for s in shards if not s.scenes for m in s.map_seeds(seed)}
    by_level: dict[int, set[tuple]] = {}
    for s in (s for s in shards if s.scenes):
        assert s.split == "test" and not set(s.map_seeds(seed)) & ordinary
        by_level.setdefault(s.level, set()).add(tuple(s.map_seeds(seed)))
        assert s.scene_ids() == [f"L{s.level}-test-s{k:06d}" for k in range(3)]
    pairs = 4 + 3 + 4  # PeMN grid, three baselines, rule grid
    assert len([s for s in shards if s.scenes]) == pairs * len(spec.levels)
    assert all(len(v) == 1 for v in by_level.values())  # one map list for every pair


def test_every_pair_of_a_scene_starts_from_the_same_state(scenes):
    ep = pl.read_parquet(scenes / "episodes" / "*" / "*.parquet")
    cf = ep.filter(pl.col("scene_id").is_not_null())
    assert cf["scene_id"].n_unique() == 6 and cf.height == 6 * 4  # 3 a level x 4 rule pairs
    pair = pl.col("alpha_left").cast(str) + pl.col("alpha_right").cast(str)
    per_scene = cf.group_by("scene_id").agg(
        pl.len(), pl.col("map_seed").n_unique().alias("maps"), pair.n_unique().alias("pairs")
    )
    assert per_scene["len"].to_list() == [4] * 6 and set(per_scene["maps"]) == {1}
    assert set(per_scene["pairs"]) == {4}
    steps = pl.read_parquet(scenes / "steps" / "*" / "*.parquet").filter(pl.col("step") == 0)
    first = steps.join(cf.select("episode_id", "scene_id"), on="episode_id")
    state = first.group_by("scene_id", "agent_id").agg(
        *[pl.col(c).n_unique() for c in ("x", "y", "yaw", "speed", "valid")]
    )
    assert state.height >= 6 and (state.drop("scene_id", "agent_id").to_numpy() == 1).all()
    ag = pl.read_parquet(scenes / "agents" / "*" / "*.parquet").filter(
        pl.col("scene_id").is_not_null()
    )
    starts = ag.group_by("scene_id", "agent_id").agg(pl.col("start_step", "present").n_unique())
    assert (starts.drop("scene_id", "agent_id").to_numpy() == 1).all()
    maps = pl.read_parquet(scenes / "maps" / "*" / "*.parquet").join(
        cf.select("episode_id", "scene_id"), on="episode_id"
    )
    geo = maps.group_by("scene_id", "kind", "feature_id").agg(pl.col("xs", "ys").n_unique())
    assert (geo.select("xs", "ys").to_numpy() == 1).all()
    # the personality is what differs: the pairs do not all drive alike
    moved = pl.read_parquet(scenes / "steps" / "*" / "*.parquet").join(
        cf.select("episode_id", "scene_id"), on="episode_id"
    )
    spread = moved.group_by("scene_id", "step", "agent_id").agg(pl.col("x").n_unique())
    assert spread["x"].max() > 1


def test_two_builds_write_byte_identical_scene_shards(scenes, tmp_path_factory):
    again = build_rule_only(tmp_path_factory, "{train: 4, val: 1, test: 4}", False, SCENES)
    a, b = _manifest(scenes), _manifest(again)
    cf = sorted(p for p in a if "-scene-" in p)
    assert len(cf) == 2 * 4 * 6  # 2 levels x 4 pairs x (4 tables, MCAP, record)
    assert {p: a[p] for p in cf} == {p: b.get(p) for p in cf}


def test_a_scene_driven_twice_by_one_pair_gives_the_same_rows():
    from pemn_datagen.data.record import record
    from pemn_datagen.data.tables import batch_tables
    from pemn_datagen.rl.evaluate import policy_fn
    from pemn_datagen.scenario import sample_map
    from pemn_datagen.sim.rule import prior_config

    spec = load_spec(SMOKE, ["generation.rule=true", "training.algorithms=[]", *SCENES])
    shard = next(s for s in plan_shards(spec) if s.scenes and s.alphas == (0.0, 1.0))
    lv = spec.level(shard.level)

    def drive():
        maps = [sample_map(lv, spec.engine, m) for m in shard.map_seeds(spec.generation.seed)]
        actor = policy_fn(["rule"] * 2, prior_config(spec.training.bc_prior, shard.level))
        batch = record(spec, shard.level, shard.split, maps, actor, np.array([[0.0, 1.0]]),
                       ["rule"] * 2, [""] * 2, shard.episode_ids(),
                       scene_ids=shard.scene_ids())  # fmt: skip
        return batch_tables(batch)

    one, two = drive(), drive()
    for name in one:
        assert one[name].equals(two[name]), name
    assert one["episodes"]["scene_id"].to_pylist() == shard.scene_ids()


def test_loaders_filter_on_the_scene_and_batch_a_scene_together(scenes):
    every = EpisodeDataset(scenes)
    ordinary = EpisodeDataset(scenes, where={"counterfactual": False})
    cf = EpisodeDataset(scenes, where={"counterfactual": True})
    assert len(ordinary) + len(cf) == len(every) and len(cf) == 24
    groups = cf.scenes()
    assert len(groups) == 6 and all(len(v) == 4 for v in groups.values())
    sid = sorted(groups)[1]
    one = EpisodeDataset(scenes, where={"scene_id": sid})
    assert len(one) == 4 and {one[i].scene_id for i in range(4)} == {sid}
    assert ordinary[0].scene_id is None
    batches = list(SceneBatchSampler(cf))
    assert sorted(map(sorted, batches)) == sorted(map(sorted, groups.values()))
    batch = collate_episodes([cf[i] for i in batches[0]])
    assert len(set(batch.scene_id)) == 1
    # the scene's cars start where the other pairs' cars start
    assert torch_equal_rows(batch.states[:, 0])
    shuffled = SceneBatchSampler(cf, shuffle=True, seed=1)
    shuffled.set_epoch(3)
    assert sorted(map(sorted, shuffled)) == sorted(map(sorted, batches))
    with pytest.raises(ValueError, match="no counterfactual scene"):
        SceneBatchSampler(ordinary)
    with pytest.raises(ValueError, match=r"where\['counterfactual'\]: expected true or false"):
        EpisodeDataset(scenes, where={"counterfactual": "yes"})


def torch_equal_rows(x) -> bool:
    return bool((x == x[:1]).all() or np.allclose(x.numpy(), x[:1].numpy(), equal_nan=True))


def test_the_paired_effect_counts_what_the_episodes_show(scenes):
    effects = paired_effects(scenes)
    ep = pl.read_parquet(scenes / "episodes" / "*" / "*.parquet")
    ag = pl.read_parquet(scenes / "agents" / "*" / "*.parquet")
    role = dict(zip(zip(ag["episode_id"], ag["agent_id"], strict=True), ag["role"], strict=True))
    for level in ("1", "3"):
        rep = effects["levels"][level]["rule"]
        cf = ep.filter(
            (pl.col("level") == int(level)) & pl.col("scene_id").is_not_null() & ~pl.col("solo")
        )
        assert rep["scenes"] == cf["scene_id"].n_unique()
        (change,) = rep["changes"]  # the grid is 0, 1: one change
        assert (change["from"], change["to"]) == (0.0, 1.0)
        # by hand: per scene, the share of (car, other's alpha) whose yielder differs
        who = {}
        for r in cf.iter_rows(named=True):
            y = r["yielder"]
            who[(r["scene_id"], r["alpha_left"], r["alpha_right"])] = (
                None if y is None else role[(r["episode_id"], y)]
            )
        flips = []
        for sid in sorted(set(cf["scene_id"])):
            f = []
            for c in (0.0, 1.0):
                f.append(who[(sid, 0.0, c)] != who[(sid, 1.0, c)])  # the left car changes
                f.append(who[(sid, c, 0.0)] != who[(sid, c, 1.0)])  # the right car changes
            flips.append(np.mean(f))
        got = change["paired"]["flip_give_way"]
        assert got["mean"] == pytest.approx(np.mean(flips)) and got["n"] == len(flips)
        if len(flips) > 1 and np.std(flips) > 0:
            assert got["lo"] <= got["mean"] <= got["hi"]
        un = change["unpaired"]
        assert un["episodes"] > 0 and set(un) >= {"d_gives_way", "d_time_to_pass_s"}
        assert math.isnan(change["efficiency"]) or change["efficiency"] > 0


def test_diversity_reads_ordinary_episodes_and_prints_the_paired_table(scenes):
    from typer.testing import CliRunner

    from pemn_datagen.cli import app
    from pemn_datagen.data.diversity import diversity

    report = diversity(scenes, [1])
    ag = pl.read_parquet(scenes / "agents" / "*" / "*.parquet")
    test_cars = ag.filter(
        (pl.col("level") == 1) & (pl.col("split") == "test") & pl.col("present")
        & pl.col("scene_id").is_null()
    ).height  # fmt: skip
    rec = report["levels"]["1"]["rule"]["recoverability"]
    assert rec["cars_test"] == test_cars  # the scenes' cars are not counted
    assert report["paired"]["levels"]["1"]["rule"]["scenes"] >= 1
    res = CliRunner().invoke(app, ["diversity", str(scenes), "--level", "1"])
    assert res.exit_code == 0, res.output
    assert "flips who gives way" in res.output and "0 → 1" in res.output


class _Oracle:
    """Forecasts the recorded future (slope 1) or, ``still``, the car standing still."""

    def __init__(self, still: bool = False):
        self.still = still

    def predict(self, w):
        fut = np.zeros_like(w.future) if self.still else w.future
        return fut[:, None].astype(np.float64), np.ones((len(w), 1))


def test_the_probe_measures_how_far_a_forecast_moves_with_the_other_cars_alpha(scenes):
    from pemn_datagen.predict import Task
    from pemn_datagen.predict.probe import scene_probe, scene_windows

    task = Task()
    w, scene, agent = scene_windows(scenes, task, {})
    # one window per scene run and car, every run of a scene at the same step
    ids = [w.episode_ids[e] for e in w.episode]
    assert len(set(zip(ids, agent, strict=True))) == len(w)
    for s in np.unique(scene):
        for a in np.unique(agent[scene == s]):  # every run of the scene at one step per car
            assert len(set(w.step[(scene == s) & (agent == a)].tolist())) == 1
    rows = scene_probe(scenes, task, {}, {("oracle", 0): _Oracle(), ("still", 0): _Oracle(True)})
    got = {(r["model"], r["metric"]): r for r in rows if r["level"] == "all"}
    assert got[("oracle", "slope")]["scenes"] >= 1  # the other car's alpha changed something
    assert got[("oracle", "slope")]["mean"] == pytest.approx(1.0)
    assert got[("oracle", "corr")]["mean"] == pytest.approx(1.0)
    assert got[("still", "slope")]["mean"] == pytest.approx(0.0)
    ordered = got[("oracle", "ordered")]["mean"]
    assert ordered == 1.0 or math.isnan(ordered)  # nan: no two runs 2 m apart
