"""One owner of a dataset's layout: no module but ``layout`` spells a dataset's folder names,
the :class:`Dataset` handle lists, checks, scans and counts a table's files from the
manifest, and the resumable directory finds its records and temp files."""

from __future__ import annotations

import ast
import json
import shutil
from pathlib import Path

import pytest

from pemn_datagen.data.dataset import Dataset
from pemn_datagen.data.manifest import DatasetError
from pemn_datagen.io import temp_path
from pemn_datagen.layout import (
    POPULATION,
    RECORDS,
    Layout,
    data_level,
    level_of_data_folder,
    level_of_state_folder,
    state_level,
)
from pemn_datagen.resumable import ResumableDir

PACKAGE = Path(__file__).resolve().parents[1] / "pemn_datagen"
# the folder names a dataset's paths are made of, and the level folders' two spellings
FOLDERS = {POPULATION, RECORDS, "steps", "agents", "episodes", "maps", "mcap"}


def _path_literals(tree: ast.AST) -> list[str]:
    """String constants that build a path: ``"level="``/``"level-"`` before a formatted value,
    and a dataset folder's name joined with ``/`` or written as ``"<folder>/"``."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.JoinedStr):
            parts = node.values
            for a, b in zip(parts, parts[1:], strict=False):
                if isinstance(a, ast.Constant) and isinstance(b, ast.FormattedValue):
                    if str(a.value) in ("level=", "level-") or str(a.value).endswith(
                        ("/level=", "/level-")
                    ):
                        found.append(f"{a.value}{{...}}")
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
            for side in (node.left, node.right):
                if isinstance(side, ast.Constant) and side.value in FOLDERS:
                    found.append(f"/ {side.value!r}")
    return found


def test_only_the_layout_module_spells_a_datasets_paths():
    wrong = []
    for p in sorted(PACKAGE.rglob("*.py")):
        if p.name == "layout.py" and p.parent == PACKAGE:
            continue
        wrong += [
            f"{p.relative_to(PACKAGE)}: {x}" for x in _path_literals(ast.parse(p.read_text()))
        ]
    assert not wrong, "paths built outside pemn_datagen.layout:\n" + "\n".join(wrong)


def test_level_folder_names_round_trip():
    assert data_level(3) == "level-3" and level_of_data_folder("level-3") == 3
    assert state_level(3) == "level=3" and level_of_state_folder("level=3") == 3
    assert level_of_data_folder("level=3") is None and level_of_state_folder("level-3") is None
    at = Layout("/d")
    assert at.shard_file("mcap", 2, "part-test-rule-000") == Path(
        "/d/mcap/level-2/part-test-rule-000.mcap"
    )
    assert at.record(2, "part-x") == Path("/d/shards/level=2/part-x.json")
    assert at.job(2, "pemn-base-k") == Path("/d/population/level=2/pemn-base-k")


def test_the_handle_lists_checks_scans_and_counts_from_the_manifest(rule_only, tmp_path):
    ds = Dataset(rule_only)
    listed = sorted(e["path"] for e in ds.entries if e["path"].startswith("steps/"))
    assert [p.relative_to(rule_only).as_posix() for p in ds.files("steps")] == listed
    ones = ds.files("episodes", [1])
    assert ones and all(p.parent.name == "level-1" for p in ones)
    assert len(ones) < len(ds.files("episodes"))
    assert ds.counts() == {
        k: ds.manifest["counts"][k] for k in ("episodes", "agent_steps", "outcomes")
    }
    assert ds.scan("agents").select("level").unique().collect()["level"].sort().to_list() == [1, 3]
    assert ds.verify() == []
    # a stray file is not listed, and a changed one is named before anything reads it
    copy = tmp_path / "ds"
    shutil.copytree(rule_only, copy)
    stray = copy / "steps" / "level-1" / "part-train-stray-000.parquet"
    shutil.copy(ds.files("steps")[0], stray)
    again = Dataset(copy)
    assert stray not in again.files("steps")
    victim = again.files("agents")[0]
    victim.write_bytes(victim.read_bytes()[:-1] + b"\0")
    with pytest.raises(DatasetError, match=victim.name):
        again.checked_files("agents")
    doc = json.loads((copy / "manifest.json").read_text())
    (copy / "manifest.json").write_text(json.dumps(doc | {"schema_version": 1}))
    with pytest.raises(DatasetError, match="schema version 1 is not supported"):
        Dataset(copy)
    with pytest.raises(DatasetError, match="no such dataset directory"):
        Dataset(tmp_path / "nope")


def test_the_resumable_directory_finds_its_records_and_temp_files(tmp_path):
    d = ResumableDir(tmp_path, "export.json")
    d.write_marker({"tool": "pemn-datagen"}, indent=2)
    assert d.read_marker() == {"tool": "pemn-datagen"}
    rec = d.record(1, "part-test-rule-000")
    d.write_record(rec, "{}")
    (tmp_path / RECORDS / "notalevel").mkdir()
    (tmp_path / RECORDS / "notalevel" / "x.json").write_text("{}")
    assert d.records() == [rec]
    junk_file = temp_path(tmp_path / "steps" / "level-1" / "a.parquet")
    junk_file.parent.mkdir(parents=True)
    junk_file.write_text("half")
    junk_dir = temp_path(tmp_path / "job")
    (junk_dir / "inside").mkdir(parents=True)
    keep = tmp_path / "steps" / "level-1" / "a.parquet.pemn-tmp-x"  # not the exact form
    keep.write_text("a user's")
    assert d.temp_files() == sorted([junk_file, junk_dir])
    assert d.temp_files(["mcap"]) == []  # the root's own temp files only: none
    assert d.remove_temps() == 2
    assert not junk_file.exists() and not junk_dir.exists() and keep.exists()
