"""The manifest: atomic writes, per-file entries, deterministic JSON, verify()."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from mcap.writer import Writer

from pemn_datagen.data.manifest import MANIFEST, DatasetError, verify, write_manifest
from pemn_datagen.data.record import record
from pemn_datagen.data.schema import SCHEMA_VERSION
from pemn_datagen.data.tables import batch_tables, write_parquet
from pemn_datagen.io import sha256_file
from pemn_datagen.sim.rollout import held_out_maps
from pemn_datagen.sim.rule import RuleDriver

STEM = "part-train-rule-000"


@pytest.fixture(scope="module")
def tables(smoke) -> dict[str, pa.Table]:
    maps = held_out_maps(smoke, 1, 3, split="train")
    ids = [f"L1-train-rule-{i:06d}" for i in range(3)]
    b = record(smoke, 1, "train", maps, RuleDriver(), np.nan, ["rule"] * 2, [""] * 2, ids, 1)
    return batch_tables(b)


def _write_mcap(path: Path, n: int) -> None:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("test.Msg", "jsonschema", b'{"type": "object"}')
        ch = w.register_channel("/test", "json", sid)
        for i in range(n):
            w.add_message(ch, log_time=i * 100_000_000, data=b"{}", publish_time=i)
        w.finish()


def _build(root: Path, tables: dict[str, pa.Table], smoke) -> list[Path]:
    files = []
    for name, table in tables.items():
        p = root / name / "level=1" / f"{STEM}.parquet"
        p.parent.mkdir(parents=True)
        files.append(write_parquet(table, p))
    m = root / "mcap" / "level=1" / f"{STEM}.mcap"
    m.parent.mkdir(parents=True)
    _write_mcap(m, 5)
    ckpt = root / "population" / "level=1" / "pemn" / "actor.pt"
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"\x00weights\x01" * 10)
    files += [m, ckpt]
    counts = {"episodes": 3, "agent_steps": int(np.sum(tables["steps"]["valid"].to_numpy()))}
    write_manifest(
        root, smoke.model_dump(mode="json"), smoke.spec_hash(), files, counts,
        {"rollouts": 1.25}, {"executor": "local"},
    )  # fmt: skip
    return files


@pytest.fixture
def dataset(tmp_path, tables, smoke) -> Path:
    root = tmp_path / "ds"
    _build(root, tables, smoke)
    return root


def _manifest(root: Path) -> dict:
    return json.loads((root / MANIFEST).read_text())


def test_manifest_contents(dataset, tables, smoke):
    doc = _manifest(dataset)
    assert doc["schema_version"] == SCHEMA_VERSION
    assert doc["spec_hash"] == smoke.spec_hash() and doc["spec"]["name"] == "smoke"
    assert doc["package_version"] and doc["created_by"].startswith("pemn-datagen")
    assert doc["timings"] == {"rollouts": 1.25} and doc["extra"] == {"executor": "local"}
    by_path = {e["path"]: e for e in doc["files"]}
    assert list(by_path) == sorted(by_path)
    for name, table in tables.items():
        e = by_path[f"{name}/level=1/{STEM}.parquet"]
        p = dataset / e["path"]
        assert e["rows"] == table.num_rows and e["episodes"] == 3
        assert e["bytes"] == p.stat().st_size and e["sha256"] == sha256_file(p)
    assert by_path[f"mcap/level=1/{STEM}.mcap"]["rows"] == 5
    pt = by_path["population/level=1/pemn/actor.pt"]
    assert pt["rows"] is None and pt["episodes"] is None
    assert doc["totals"]["files"] == 6
    assert doc["totals"]["by_kind"]["steps"]["rows"] == tables["steps"].num_rows
    assert doc["counts"]["episodes"] == 3


def test_manifest_deterministic(tmp_path, tables, smoke):
    a, b = tmp_path / "a", tmp_path / "b"
    _build(a, tables, smoke)
    _build(b, tables, smoke)
    text = (a / MANIFEST).read_bytes()
    assert text == (b / MANIFEST).read_bytes()
    doc = json.loads(text)
    assert text.decode() == json.dumps(doc, sort_keys=True, indent=2) + "\n"


def test_verify_ok(dataset):
    assert verify(dataset) == []


def test_verify_deleted_file(dataset):
    (dataset / "agents" / "level=1" / f"{STEM}.parquet").unlink()
    assert verify(dataset) == [f"agents/level=1/{STEM}.parquet: missing (listed in manifest.json)"]


def test_verify_truncated_file(dataset):
    p = dataset / "steps" / "level=1" / f"{STEM}.parquet"
    p.write_bytes(p.read_bytes()[:-100])
    (problem,) = verify(dataset)
    assert problem.startswith(f"steps/level=1/{STEM}.parquet: truncated")


def test_verify_flipped_byte(dataset):
    p = dataset / "maps" / "level=1" / f"{STEM}.parquet"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    assert verify(dataset) == [
        f"maps/level=1/{STEM}.parquet: altered: sha256 differs from the manifest"
    ]


def test_verify_extra_and_temp_files(dataset, tables):
    extra = dataset / "episodes" / "level=3" / "part-extra.parquet"
    extra.parent.mkdir(parents=True)
    write_parquet(tables["episodes"], extra)
    (dataset / "mcap" / "level=1" / "stray.mcap").write_bytes(b"x")
    tmp = f"steps/level=1/{STEM}.parquet.pemn-tmp-123-abcd0123"
    (dataset / tmp).write_bytes(b"h")
    assert verify(dataset) == [
        "episodes/level=3/part-extra.parquet: not listed in manifest.json",
        "mcap/level=1/stray.mcap: not listed in manifest.json",
        f"{tmp}: leftover temp file (interrupted write)",
    ]


def test_verify_unreadable_parquet_and_manifest(dataset):
    p = dataset / "episodes" / "level=1" / f"{STEM}.parquet"
    p.write_bytes(b"not parquet")
    doc = _manifest(dataset)
    for e in doc["files"]:
        if e["path"].startswith("episodes/"):
            e["bytes"], e["sha256"] = p.stat().st_size, sha256_file(p)
    (dataset / MANIFEST).write_text(json.dumps(doc))
    (problem,) = verify(dataset)
    assert problem.startswith(f"episodes/level=1/{STEM}.parquet: unreadable Parquet")

    (dataset / MANIFEST).write_text("{ not json")
    (problem,) = verify(dataset)
    assert problem.startswith("manifest.json: unreadable")
    (dataset / MANIFEST).unlink()
    assert verify(dataset) == [f"manifest.json: missing in {dataset}"]


def test_write_manifest_refuses_outside_and_unreadable(tmp_path, smoke):
    root = tmp_path / "ds"
    root.mkdir()
    outside = tmp_path / "elsewhere.parquet"
    outside.write_bytes(b"x")
    with pytest.raises(DatasetError, match="not under the dataset root"):
        write_manifest(root, {}, "h", [outside], {}, {}, {})
    bad = root / "steps" / "bad.parquet"
    bad.parent.mkdir()
    bad.write_bytes(b"garbage")
    with pytest.raises(DatasetError, match="bad.parquet: unreadable Parquet"):
        write_manifest(root, {}, "h", [bad], {}, {}, {})
    assert not (root / MANIFEST).exists()


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("bytes", "abc", "'bytes' is 'abc', not a whole number of bytes"),
        ("bytes", True, "'bytes' is True, not a whole number of bytes"),
        ("sha256", 7, "'sha256' is '7', not 64 hex digits"),
        ("rows", "many", "'rows' is 'many', not a whole number or null"),
    ],
)
def test_verify_names_a_malformed_entry(dataset, field, value, words):
    """A manifest entry whose facts are of the wrong type: one problem naming the entry (no
    TypeError from comparing sizes), for a table file and for the MCAP file alike."""
    doc = _manifest(dataset)
    for e in doc["files"]:
        if e["path"].startswith(("steps/", "mcap/")):
            e[field] = value
    (dataset / MANIFEST).write_text(json.dumps(doc))
    problems = verify(dataset)
    assert problems == [
        f"{MANIFEST}: file entry mcap/level=1/{STEM}.mcap: {words}",
        f"{MANIFEST}: file entry steps/level=1/{STEM}.parquet: {words}",
    ]


def test_a_manifest_nested_past_the_recursion_limit_is_unreadable(dataset, smoke):
    """A 100k-deep JSON manifest: one problem naming manifest.json, no RecursionError; a
    build into its directory refuses it as not ours."""
    from pemn_datagen.pipeline.build import BuildError, build

    deep = "[" * 100_000 + "]" * 100_000
    (dataset / MANIFEST).write_text('{"created_by": "pemn-datagen", "files": ' + deep + "}")
    (problem,) = verify(dataset)
    assert problem.startswith(f"{MANIFEST}: unreadable")
    with pytest.raises(BuildError, match="not a pemn-datagen manifest"):
        build(smoke, dataset, workers=1)
