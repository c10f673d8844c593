"""The scripts in ``examples/`` that the README points a user to run on the data the
Quickstart makes (rule drivers, no trained population)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _example(name: str, *args: str | Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(ROOT / "examples" / name), *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)


def test_av2_baseline_scores_an_export_per_alpha(rule_only, tmp_path):
    from pemn_datagen.export import export_dataset

    export = tmp_path / "av2"
    export_dataset(rule_only, "av2", export, where={"split": "test"})  # as the README does
    scenarios = len(list((export / "test").glob("*/scenario_*.parquet")))
    out = tmp_path / "table.json"
    r = _example("av2_baseline.py", export, "--json", out)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    assert f"read {scenarios:,} of {scenarios:,} scenarios" in r.stderr
    lines = r.stdout.splitlines()
    assert lines[0] == f"{scenarios} test scenarios of {export}: constant velocity, focal track"
    total = lines[-1].split()
    assert total[0] == "all" and int(total[1]) == scenarios, lines[-1]
    ade, fde = map(float, total[2:])
    assert 0 < ade < fde < 50, lines[-1]  # [m]: a car drifts from a straight line over seconds
    rows = json.loads(out.read_text())
    assert len(rows) == len(lines) - 3  # a row of the table for each
    assert sum(row["scenarios"] for row in rows) == scenarios
    assert {row["policy"] for row in rows} == {"rule"}
    assert {row["alpha"] for row in rows} == {0.0, 1.0}  # the smoke grid
