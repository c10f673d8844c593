"""``generation.mcap``: which splits' shards get an MCAP file, and a dataset whose other
shards have none (build, rerun, manifest, verify, card)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from pemn_datagen.config import SpecError, load_spec
from pemn_datagen.config.spec import parse_spec
from pemn_datagen.data.manifest import verify
from pemn_datagen.pipeline.build import build, plan_shards
from tests.conftest import ROOT, build_rule_only

SMOKE = ROOT / "specs" / "smoke.yaml"
RULE_ONLY = ["training.algorithms=[]", "generation.rule=true"]


def _mcap_splits(value: str, *more: str) -> set[str]:
    spec = load_spec(SMOKE, [*RULE_ONLY, f"generation.mcap={value}", *more])
    shards = plan_shards(spec)
    assert all(("mcap" in s.files(Path("/d"))) == s.mcap for s in shards)
    return {s.split for s in shards if s.mcap}


def test_the_setting_picks_the_splits_scenes_by_theirs():
    assert load_spec(ROOT / "specs" / "level1-6.yaml").generation.mcap == "test"
    assert _mcap_splits("test") == {"test"}
    assert _mcap_splits("all") == {"train", "val", "test"}
    assert _mcap_splits("none") == set()
    assert _mcap_splits("[train, val]") == {"train", "val"}
    # the scenes (split test) follow the test split, whichever way it is named
    spec = load_spec(SMOKE, [*RULE_ONLY, "generation.mcap=[test]"])
    assert {s.scenes for s in plan_shards(spec) if s.mcap} == {False, True}
    # ... unless the scenes say none: then only the ordinary test shards (the default spec's)
    spec = load_spec(SMOKE, [*RULE_ONLY, "generation.counterfactual.mcap=false"])
    assert {(s.split, s.scenes) for s in plan_shards(spec) if s.mcap} == {("test", False)}
    assert any(s.scenes and s.split == "test" for s in plan_shards(spec))
    assert load_spec(ROOT / "specs" / "level1-6.yaml").generation.counterfactual.mcap is False
    assert _mcap_splits("[]") == set()
    # left out in a spec without a test split: none, and the dumped spec validates again
    spec = parse_spec({"levels": [{"level": 1}],
                       "generation": {"episodes_per_pair": {"train": 2, "val": 1}}})  # fmt: skip
    assert spec.generation.mcap == "none"
    assert parse_spec({"levels": [{"level": 1}]}).generation.mcap == "test"
    assert type(spec).model_validate(spec.model_dump(mode="json")) == spec


@pytest.mark.parametrize(
    ("value", "words"),
    [
        ("holdout", "expected a split (train, val, test), a list of splits, all or none; got"),
        ("[test, everything]", "'everything' in the list is no split"),
        ("[test, test]", "each split once"),
        ("true", "expected a split"),
        ("val", "'val' is not one of this spec's splits (generation.episodes_per_pair has "
                "train, test)"),
    ],
)  # fmt: skip
def test_a_bad_value_names_its_dotted_path(value: str, words: str):
    with pytest.raises(SpecError) as err:
        load_spec(SMOKE, ["generation.episodes_per_pair={train: 2, test: 1}",
                          f"generation.mcap={value}"])  # fmt: skip
    assert err.value.problems[0][0] == "generation.mcap"
    assert words in err.value.problems[0][1]


@pytest.fixture(scope="module")
def no_mcap(tmp_path_factory) -> Path:
    return build_rule_only(tmp_path_factory, "{train: 2, val: 1, test: 1}", False,
                           ["generation.mcap=none"])  # fmt: skip


def test_a_dataset_without_mcap_verifies_and_a_rerun_reuses_it(no_mcap: Path, tmp_path: Path):
    assert not (no_mcap / "mcap").exists()
    doc = json.loads((no_mcap / "manifest.json").read_text())
    assert not any(e["path"].startswith("mcap/") for e in doc["files"])
    assert "mcap" not in doc["totals"]["by_kind"]
    assert verify(no_mcap) == []
    for rec in (no_mcap / "shards").rglob("*.json"):
        assert len(json.loads(rec.read_text())["files"]) == 4  # the four tables
    card = (no_mcap / "README.md").read_text()
    assert "No MCAP files (`generation.mcap: none`)" in card
    copy = tmp_path / "ds"
    shutil.copytree(no_mcap, copy)
    spec = load_spec(SMOKE, [*RULE_ONLY, "generation.episodes_per_pair={train: 2, val: 1, "
                             "test: 1}", "generation.mcap=none"])  # fmt: skip
    summary = build(spec, copy, workers=1, report=False)
    assert summary.shards_run == 0 and summary.shards_skipped == len(plan_shards(spec))
    # an MCAP file nobody asked for is a stray to verify
    stray = copy / "mcap" / "level-1" / "part-train-rule-0.0-0.0-000.mcap"
    stray.parent.mkdir(parents=True)
    stray.write_bytes(b"\x89MCAP0\r\n")
    assert verify(copy) == ["mcap/level-1/part-train-rule-0.0-0.0-000.mcap: not listed in "
                            "manifest.json"]  # fmt: skip


def test_test_shards_alone_have_mcap_and_the_card_prices_the_rest(rule_only: Path):
    doc = json.loads((rule_only / "manifest.json").read_text())
    spec = load_spec(SMOKE, [*RULE_ONLY, "generation.episodes_per_pair={train: 4, val: 1, "
                             "test: 2}"])  # fmt: skip
    want = {s.files(rule_only)["mcap"].relative_to(rule_only).as_posix()
            for s in plan_shards(spec) if s.split == "test"}  # fmt: skip
    listed = {e["path"] for e in doc["files"] if e["path"].startswith("mcap/")}
    on_disk = {p.relative_to(rule_only).as_posix() for p in (rule_only / "mcap").rglob("*")
               if p.is_file()}  # fmt: skip
    assert listed == on_disk == want and len(want) == 2 * 4 * 2  # levels x pairs x (test, scene)
    assert verify(rule_only) == []
    card = (rule_only / "README.md").read_text()
    assert f"an MCAP file per shard of `generation.mcap: test` ({len(want)} of " in card
    assert "GiB more" in card and "`generation.mcap: all`" in card


def test_one_shard_without_mcap_gets_its_file_afterwards(rule_only: Path, tmp_path: Path):
    """``pemn-datagen mcap``: a shard rolled out again is the shard the build wrote (a test
    shard's MCAP file comes out byte for byte the build's), and a train shard, which has none,
    gets one with its episodes."""
    from typer.testing import CliRunner

    from pemn_datagen.cli import app
    from pemn_datagen.data.mcap_writer import read_mcap_summary
    from pemn_datagen.io import sha256_file
    from pemn_datagen.pipeline.build import shard_mcap

    built = rule_only / "mcap" / "level-3" / "part-test-rule-1.0-0.0-000.mcap"
    again, shard = shard_mcap(rule_only, "level-3/part-test-rule-1.0-0.0-000", tmp_path / "t.mcap")
    assert shard.split == "test" and sha256_file(again) == sha256_file(built)
    train = "steps/level-1/part-train-rule-0.0-1.0-000.parquet"
    assert not (rule_only / "mcap" / "level-1" / "part-train-rule-0.0-1.0-000.mcap").exists()
    r = CliRunner().invoke(app, ["mcap", str(rule_only), train, "--out", str(tmp_path / "x.mcap")])
    assert r.exit_code == 0, r.output
    ids = read_mcap_summary(tmp_path / "x.mcap")["episode_ids"]
    assert ids == [f"L1-train-rule-0.0-1.0-{i:06d}" for i in range(4, 8)]
    assert verify(rule_only) == []  # the dataset is as its manifest lists it
    r = CliRunner().invoke(app, ["mcap", str(rule_only), "level-2/part-train-rule-0.0-1.0-000"])
    assert r.exit_code == 1 and "no shard 'part-train-rule-0.0-1.0-000' of level 2" in r.output
