from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "pemn_datagen.cli", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )


def test_validate_ok():
    r = _cli("validate", "specs/level1-6.yaml")
    assert r.returncode == 0, r.stderr
    assert "ok (6 levels, 36 personality pairs" in r.stdout


def test_validate_reports_every_problem_and_exits_2(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "levels:\n  - level: 1\n    road: {width_m: [8, 7]}\n  - level: 2\n"
        "    obstacles: {gap_m: [-1, 5]}\nengine: {lidar_rays: 2}\n"
    )
    r = _cli("validate", str(bad))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert "levels[0].road.width_m" in r.stderr
    assert "levels[1].obstacles.gap_m[0]" in r.stderr
    assert "engine.lidar_rays" in r.stderr


def test_missing_spec_is_one_clear_line(tmp_path):
    r = _cli("validate", str(tmp_path / "nope.yaml"))
    assert r.returncode == 2
    assert "no such spec file" in r.stderr and "Traceback" not in r.stderr


def test_maps_draws_a_png(tmp_path):
    out = tmp_path / "maps.png"
    r = _cli("maps", "specs/smoke.yaml", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rule_check_unknown_level(tmp_path):
    r = _cli("rule-check", "specs/smoke.yaml", "--level", "4", "--maps", "2")
    assert r.returncode == 2
    assert "--level: level: unknown level 4" in r.stderr


def test_rule_check_prints_the_personality_prior_table():
    r = _cli("rule-check", "specs/level1-6.yaml", "--level", "3", "--maps", "40", "--prior",
             "--set", "training.bc_prior.commit_span_m=25")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "'commit_span_m': 25.0" in r.stdout
    rows = r.stdout.split("with the personality prior")[1].splitlines()
    coll = [float(x) for x in rows[2].split("|")[1].split()]  # (0,0) ... (1,1), (0,1), (1,0)
    assert len(coll) == 8
    assert coll[0] == 0.0 and coll[5] > coll[0], r.stdout


def test_the_openmp_start_up_thread_count_defaults_to_the_scripts_one():
    """Importing the package defaults OMP_NUM_THREADS to 1 (what scripts/*.sh export: the
    OpenMP runtime's start-up count changes torch's float results) and keeps a user's own."""
    import os

    code = "import os, pemn_datagen; print(os.environ['OMP_NUM_THREADS'])"
    for env_value, want in ((None, "1"), ("2", "2")):
        env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
        if env_value is not None:
            env["OMP_NUM_THREADS"] = env_value
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           env=env, cwd=ROOT, timeout=60)  # fmt: skip
        assert r.returncode == 0, r.stderr
        assert r.stdout.strip() == want


def test_version_and_short_help():
    from typer.testing import CliRunner

    from pemn_datagen import __version__
    from pemn_datagen.cli import app

    r = CliRunner().invoke(app, ["--version"])
    assert r.exit_code == 0 and r.stdout.strip() == f"pemn-datagen {__version__}"
    r = CliRunner().invoke(app, ["-h"])
    assert r.exit_code == 0 and "build" in r.stdout and "validate" in r.stdout
    r = CliRunner().invoke(app, ["build", "-h"])
    assert r.exit_code == 0 and "--overwrite" in r.stdout
