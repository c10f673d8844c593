"""The study scripts in ``experiments/``, each run end to end on the smoke spec with tiny
budgets (a couple of validation episodes a pair): they run, and print what they say."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

from pemn_datagen.config import load_spec
from pemn_datagen.rl.clone import clone_dir
from pemn_datagen.rl.ppo import Policy
from pemn_datagen.sim.engine import NarrowRoadEngine

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "specs" / "smoke.yaml"


def _experiment(name: str, *args: str | Path) -> str:
    """The script's stdout, once it has exited 0 without a traceback."""
    cmd = [sys.executable, str(ROOT / "experiments" / name), "--spec", str(SMOKE),
           *map(str, args)]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    return r.stdout


def _rates(line: str) -> list[float]:
    """The rates of a ``collision by alpha: a / b ...`` line, each checked to be one."""
    m = re.search(r"collision by alpha:? ((?:\d\.\d{3}(?: / )?)+)", line)
    assert m, line
    rates = [float(v) for v in m.group(1).split(" / ")]
    assert all(0.0 <= v <= 1.0 for v in rates), line
    return rates


def _line(out: str, start: str) -> str:
    """The one line of ``out`` that begins with ``start``."""
    lines = [ln for ln in out.splitlines() if ln.startswith(start)]
    assert len(lines) == 1, f"{start!r} in {out}"
    return lines[0]


def test_rule_grid_prints_the_grid_with_the_override():
    out = _experiment("rule_grid.py", "--episodes", "2", "--set", "oncoming_min_mps=8")
    assert "level 1, rule driver {'oncoming_min_mps': 8.0}, 2 validation episodes" in out
    assert len(_rates(_line(out, "collision by alpha: "))) == 2  # the smoke grid: alphas 0, 1
    assert len(_line(out, "collision (a, a): ").split()[3:]) == 2
    tail = _line(out, "collision (1, 0)")
    success = float(re.search(r"episode success (\d\.\d{3})", tail).group(1))
    length = int(re.search(r"mean length (\d+) steps", tail).group(1))
    assert 0.5 <= success <= 1.0, tail  # the rule driver reaches its goal on the smoke maps
    assert 0 < length <= 400, tail  # the smoke levels' horizon


def test_clone_weight_fits_the_warm_starts_clone(tmp_path):
    over = ["training.bc_lr_schedule=cosine", "training.bc_over_accel_weight=4"]
    out = _experiment("clone_weight.py", "--episodes", "2", "--weight", "4", "--clones",
                      tmp_path, "--set", over[0])  # fmt: skip
    assert re.search(r"clone ready in \d+ s \(cosine step size\)", out), out
    assert "level 1, clone, weight 4, 2 validation episodes a pair" in out
    assert len(_rates(_line(out, "collision by alpha: "))) == 2
    assert re.search(r"mean episode success [01]\.\d{3}; collision \(0, 0\) [01]\.\d\d", out)
    # the clone is the one the warm start caches for this spec: its key holds the schedule
    spec = load_spec(SMOKE, over)
    eng = NarrowRoadEngine(spec, 1, 1)
    tr = spec.training
    policy = Policy("pemn", eng.obs_dim, eng.num_agents, tr.ppo.hidden, True, tr.ppo.init_log_std)
    (fitted,) = (tmp_path / "population" / "level=1").iterdir()
    assert fitted == clone_dir(spec, 1, policy, tmp_path)
    assert (fitted / "bc.json").is_file() and (fitted / "actor.pt").is_file()


def test_clone_weight_scores_the_rule_driver_without_fitting(tmp_path):
    out = _experiment("clone_weight.py", "--rule", "--episodes", "2", "--clones", tmp_path)
    assert "clone ready" not in out and not any(tmp_path.iterdir())
    assert "level 1, rule driver, 2 validation episodes a pair" in out
    assert len(_rates(_line(out, "collision by alpha: "))) == 2


def test_base_seeds_scores_the_clone_and_its_base(tmp_path):
    out = _experiment("base_seeds.py", "--level", "3", "--seeds", "1", "--episodes", "2",
                      "--clones", tmp_path)  # fmt: skip
    clone, base = _line(out, "seed 1 clone ("), _line(out, "seed 1 base (")
    for line in (clone, base):
        assert len(_rates(line)) == 2
        assert re.search(r"success [01]\.\d{3}; slope [+-]\d\.\d{3} \+- \d\.\d{3} .*, [01]/1 up",
                         line), line  # fmt: skip
    steps = int(re.search(r"(\d+) steps; training collision", base).group(1))
    assert steps >= load_spec(SMOKE).training.budget_agent_steps
    assert list((tmp_path / "population").glob("level=3/bc-conditioned-*/bc.json"))


def test_reward_study_builds_an_arm_and_tabulates_it(tmp_path):
    args = ["--levels", "1", "--seeds", "0", "--arms", "reward@2000", "--out", tmp_path,
            "--grid-episodes", "2"]  # fmt: skip
    out = _experiment("reward_study.py", *args, "--parallel", "1")
    rows = [ln.split(" | ") for ln in out.splitlines() if ln.startswith("| 1 |")]
    assert [r[1] for r in rows] == ["reward@2000"]
    assert len(_rates("collision by alpha " + rows[0][4])) == 2  # the smoke grid: alphas 0, 1
    assert all(0.0 <= float(v) <= 1.0 for v in (rows[0][3], rows[0][6], rows[0][7])), rows
    assert [p.name for p in tmp_path.iterdir() if p.is_dir()] == ["L1-seed0-blind"]
    spec = json.loads((tmp_path / "L1-seed0-blind" / "manifest.json").read_text())["spec"]
    assert spec["training"]["bc_prior"]["strength"] == 0 and spec["training"]["bc_anchor"] == 0
    # a rerun reads the measured arm back (one measurement, named by what it measured) and
    # builds nothing
    files = sorted(p.name for p in tmp_path.iterdir())
    again = _experiment("reward_study.py", *args)
    assert [ln.split(" | ") for ln in again.splitlines() if ln.startswith("| 1 |")] == rows
    assert sorted(p.name for p in tmp_path.iterdir()) == files
    assert (
        len([f for f in files if f.startswith("L1-seed0-reward@2000-") and f.endswith(".json")])
        == 1
    )
