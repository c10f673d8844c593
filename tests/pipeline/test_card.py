"""The dataset card (README.md) a build writes, `pemn-datagen card`, and docs/schema.md."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import polars as pl
import pytest
import yaml

from pemn_datagen.data.manifest import verify
from pemn_datagen.data.schema import OPTIONAL_COLUMNS, SCHEMA_VERSION, TABLES
from pemn_datagen.pipeline.card import (
    CARD,
    MARKER,
    card_text,
    schema_markdown,
    schema_page,
    write_card,
)
from pemn_datagen.pipeline.outdir import own_files, remove_dataset, temp_files
from pemn_datagen.sim.codes import OUTCOMES

ROOT = Path(__file__).resolve().parents[2]


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pemn_datagen.cli", *args],
                          capture_output=True, text=True, cwd=ROOT, timeout=300)  # fmt: skip


def _yaml_header(text: str) -> dict:
    m = re.match(r"^---\n(.*?)\n---\n", text, re.S)
    assert m, "the card starts with a YAML header"
    return yaml.safe_load(m[1])


@pytest.fixture
def copy(built: Path, tmp_path: Path) -> Path:
    out = tmp_path / "ds"
    shutil.copytree(built, out)
    return out


@pytest.fixture(scope="module")
def card(built: Path) -> str:
    return (built / CARD).read_text(encoding="utf-8")


def test_docs_schema_page_is_the_generated_one():
    """docs/schema.md is regenerated with python -m pemn_datagen.pipeline.card --schema."""
    assert (ROOT / "docs" / "schema.md").read_text(encoding="utf-8") == schema_page()


def test_the_schema_section_lists_every_column_with_type_unit_and_description(card: str):
    assert schema_markdown(3) in card  # the same text as docs/schema.md's
    for name, sch in TABLES.items():
        section = card.split(f"### `{name}`\n")[1].split("\n### ")[0].split("\n## ")[0]
        rows = {line.split(" | ")[0][3:-1]: line for line in section.splitlines()
                if line.startswith("| `")}  # fmt: skip
        fields = [*sch, *OPTIONAL_COLUMNS.get(name, ())]
        assert list(rows) == [f.name for f in fields], name
        for f in fields:
            unit = f.metadata[b"unit"].decode()
            desc = f.metadata[b"description"].decode().replace("<", "&lt;")
            cells = rows[f.name].split(" | ")
            assert cells[2] == {"1": "count"}.get(unit, unit) and desc in cells[4], cells
    steps = card.split("### `steps`")[1].split("### `maps`")[0]
    assert "| `speed` | `float32` | m/s |" in steps
    assert "| `yaw_rate` | `float32` | rad/s |" in steps
    assert "| `level` | `int32` |" in steps and "| `policy` | `string` |" in steps


def test_the_build_writes_the_card_and_verify_passes(built: Path, card: str):
    assert MARKER in card and card == card_text(built)  # written from the finished dataset
    assert verify(built) == []  # not listed in the manifest, and not a problem
    doc = json.loads((built / "manifest.json").read_text())
    assert CARD not in {e["path"] for e in doc["files"]}
    assert f"spec hash `{doc['spec_hash']}`" in card
    assert f"built by pemn-datagen {doc['package_version']}" in card
    assert f"schema version {SCHEMA_VERSION}" in card


def test_the_counts_are_those_of_the_tables(built: Path, card: str):
    """The "all" row of the counts table against the agents and steps tables read here."""
    a = pl.read_parquet(built / "agents" / "*" / "*.parquet").filter(pl.col("present"))
    s = pl.read_parquet(built / "steps" / "*" / "*.parquet")
    doc = json.loads((built / "manifest.json").read_text())
    assert int(s["valid"].sum()) == doc["counts"]["agent_steps"]
    outcomes = [int((a["outcome"] == o).sum()) for o in OUTCOMES]
    want = (f"| all |  |  |  | {a.height:,} | {int(s['valid'].sum()):,} | "
            + " | ".join(f"{n:,}" for n in outcomes) + " |")  # fmt: skip
    assert want in card
    for (lv, split, policy), g in a.group_by("level", "split", "policy"):
        cells = f"| {lv} | {split} | {policy} | {g['episode_id'].n_unique():,} | {g.height:,} |"
        assert cells in card
    assert f"{doc['counts']['episodes']:,} episodes" in card


def test_alpha_is_explained_as_the_code_defines_it(card: str):
    """The engine mixes r = alpha r_d,i + (1 - alpha) sum_j r_d,j + r_p (sim.kernels):
    alpha weights the car's own progress, so 1 is selfish."""
    assert "r_i = alpha_i r_d,i + (1 - alpha_i) sum over those cars j of r_d,j + r_p,i" in card
    assert "**alpha = 1 is fully selfish**" in card
    assert "**alpha = 0 fully cooperative**" in card


def test_the_yaml_header_configs_cover_every_table_file(built: Path, card: str):
    head = _yaml_header(card)
    assert head["license"] == "mit"
    doc = json.loads((built / "manifest.json").read_text())
    for cfg in head["configs"]:
        table = cfg["config_name"]
        matched = set()
        for df in cfg["data_files"]:
            got = {p.relative_to(built).as_posix() for p in built.glob(df["path"])}
            assert got and all(f"/part-{df['split']}-" in g for g in got)
            matched |= got
        listed = {e["path"] for e in doc["files"] if e["path"].startswith(f"{table}/")}
        assert matched == listed, table
    assert {c["config_name"] for c in head["configs"]} == set(TABLES)


def test_every_loading_snippet_runs(built: Path, card: str, tmp_path: Path, monkeypatch):
    """Each Python block of "How to load it" runs in the dataset's directory, and leaves it
    as it was."""
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    monkeypatch.chdir(built)
    section = card.split("## How to load it")[1].split("\n## ")[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 5  # polars, pandas, DuckDB, Hugging Face datasets, torch loaders
    for code in blocks:
        scope: dict = {}
        exec(compile(code, "README.md", "exec"), scope)
    # what the snippets built holds the dataset's rows
    assert len(scope["windows"]) > 0 and scope["batch"].history.shape[1:2] == (10,)
    assert verify(built) == []


def test_the_card_command_rewrites_it_the_same(copy: Path, card: str):
    (copy / CARD).unlink()
    r = _cli("card", str(copy))
    assert r.returncode == 0, r.stderr
    assert (copy / CARD).read_text(encoding="utf-8") == card  # deterministic, from the data


def test_a_readme_of_the_users_is_never_touched(copy: Path):
    mine = copy / CARD
    mine.write_text("# my notes about this data\n")
    r = _cli("card", str(copy))
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [
        f"error: {mine}: exists and is not a pemn-datagen dataset card; move it away to "
        "write the card"
    ]
    assert mine.read_text() == "# my notes about this data\n"
    assert mine not in own_files(copy)
    remove_dataset(copy)  # what --overwrite does with the old dataset
    assert mine.read_text() == "# my notes about this data\n"
    assert not (copy / "manifest.json").exists()


def test_the_card_is_the_builds_own_file(copy: Path):
    """Its file and the temp file of an interrupted write of it: removed by --overwrite
    (and the temp file by the next build, as every temp file of its own)."""
    tmp = copy / f"{CARD}.pemn-tmp-123-abcd0123"
    tmp.write_text("half a card")
    assert {copy / CARD, tmp} <= set(own_files(copy)) and tmp in temp_files(copy)
    remove_dataset(copy)
    assert not (copy / CARD).exists() and not tmp.exists()


@pytest.mark.parametrize("case", ["no manifest", "old schema"])
def test_a_directory_without_a_current_dataset_is_one_line(copy: Path, case: str):
    m = copy / "manifest.json"
    if case == "no manifest":
        m.unlink()
    else:
        doc = json.loads(m.read_text())
        doc["schema_version"] = 1
        m.write_text(json.dumps(doc))
    before = (copy / CARD).read_bytes()
    r = _cli("card", str(copy))
    assert r.returncode == 1 and "Traceback" not in r.stderr
    line = r.stderr.strip()
    assert "\n" not in line and str(m) in line
    assert ("missing" in line) if case == "no manifest" else ("schema version 1" in line)
    assert (copy / CARD).read_bytes() == before


def test_write_card_leaves_no_temp_file(copy: Path):
    (copy / CARD).unlink()
    assert write_card(copy) == copy / CARD
    assert sorted(p.name for p in copy.iterdir() if p.name.startswith(CARD)) == [CARD]


def test_the_card_of_a_rule_only_dataset_describes_no_training(rule_only: Path):
    """A dataset of rule drivers (``build quick``) has no population: its card says what it
    holds, with no training budget and no ``population/`` folder."""
    text = (rule_only / "README.md").read_text()
    assert "Training: none; every car is a rule driver" in text
    assert "driven by a rule-based driver, nothing learned" in text
    for trained in ("reinforcement learning", "population/level=", "agent-steps per base",
                    "as good as the training budget"):  # fmt: skip
        assert trained not in text, trained
    assert not (rule_only / "population").exists()


def test_a_build_over_a_readme_of_the_users_goes_on_to_the_report(copy: Path):
    """A README.md of the user's in the dataset directory is left as it is; the build
    finishes (the report too) and says why it wrote no card."""
    mine = copy / CARD
    mine.write_text("# my notes about this data\n")
    (copy / "report" / "index.html").unlink()
    r = _cli("build", str(ROOT / "specs" / "smoke.yaml"), "--out", str(copy))
    assert r.returncode == 0, r.stderr[-3000:]
    assert mine.read_text() == "# my notes about this data\n"
    assert (copy / "report" / "index.html").is_file()
    assert "card not written" in r.stdout + r.stderr


@pytest.mark.parametrize("edit", ["name", "hash", "version"])
def test_a_tampered_manifest_string_never_reaches_the_card(copy: Path, edit: str):
    """The card writes the manifest's spec name, spec hash and version into Markdown: an
    edited one (a name with markup, a hash that is not its spec's, a version with a line
    break) is refused, naming the manifest, and the card is left as it was."""
    before = (copy / CARD).read_text()
    path = copy / "manifest.json"
    doc = json.loads(path.read_text())
    bad = "<script>alert(1)</script>\n# owned"
    if edit == "name":
        doc["spec"]["name"] = bad
    elif edit == "hash":
        doc["spec_hash"] = "0123456789abcdef"
    else:
        doc["package_version"] = bad
    path.write_text(json.dumps(doc))
    r = _cli("card", str(copy))
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert str(path) in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert (copy / CARD).read_text() == before
