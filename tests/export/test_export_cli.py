"""``pemn-datagen export``: the summary it prints, and one-line errors (exit 2, no
traceback) for what a user can get wrong."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pemn_datagen.cli import app

ROOT = Path(__file__).resolve().parents[2]


def test_export_prints_its_summary_and_resumes(built, tmp_path):
    out = tmp_path / "av2"
    args = [sys.executable, "-m", "pemn_datagen.cli", "export", str(built), "--format", "av2",
            "--out", str(out), "--where", "level=1", "--history", "10",
            "--future", "20"]  # fmt: skip
    r = subprocess.run(args, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    n = len(list(out.glob("*/*/scenario_*.parquet")))
    assert n > 10
    lines = {ln.strip("│ ").split("│")[0].strip(): ln for ln in r.stdout.splitlines()}
    assert f"{n:,}" in lines["scenarios"] and f"{n:,}" in lines["written"]
    r = subprocess.run(args, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    lines = {ln.strip("│ ").split("│")[0].strip(): ln for ln in r.stdout.splitlines()}
    assert lines["written"].split("│")[2].strip() == "0"
    assert f"{n:,}" in lines["skipped (done before)"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["{missing}", "--format", "av2"], "no such dataset directory"),
        (["{empty}", "--format", "av2"], "manifest.json: missing: not a finished dataset"),
        (["{built}", "--format", "csv"], "--format: unknown format 'csv'; use av2 or scenarionet"),
        (["{built}", "--format", "av2", "--where", "level"], "--where: expected KEY=VALUE"),
        (["{built}", "--format", "av2", "--where", "size=3"], "unknown keys ['size']"),
        (["{built}", "--format", "av2", "--where", "alpha=[1,"], "not a YAML value"),
        (["{built}", "--format", "scenarionet", "--history", "20"], "only for --format av2"),
        (["{built}", "--format", "av2", "--future", "0"], "--future: must be a whole number"),
    ],
)
def test_user_errors_are_one_line_and_exit_2(built, tmp_path, args, message):
    (tmp_path / "empty").mkdir()
    paths = {"missing": tmp_path / "nope", "empty": tmp_path / "empty", "built": built}
    argv = ["export", *(a.format(**paths) for a in args), "--out", str(tmp_path / "out")]
    r = CliRunner().invoke(app, argv)
    assert r.exit_code == 2, r.output
    err = r.stderr.strip()
    assert "\n" not in err and "Traceback" not in r.output and message in err, err
    assert err.startswith("error: ")
    assert not (tmp_path / "out").exists()


def test_an_out_that_is_not_an_export_is_refused(built, tmp_path):
    (tmp_path / "mine.txt").write_text("keep me")
    r = CliRunner().invoke(app, ["export", str(built), "--format", "av2", "--out", str(tmp_path)])
    assert r.exit_code == 2
    assert "not empty and not an export (no export.json)" in r.stderr
    assert [p.name for p in tmp_path.iterdir()] == ["mine.txt"]
