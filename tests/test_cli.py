from __future__ import annotations

import re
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


def test_the_command_defaults_the_openmp_settings_to_the_scripts_ones():
    """The command defaults OMP_NUM_THREADS to 1 and OMP_WAIT_POLICY to PASSIVE (what
    scripts/*.sh export: the OpenMP runtime's start-up count changes torch's float results)
    and keeps a user's own; importing the package sets neither (tests/test_install.py)."""
    import os

    code = (
        "import os, sys\nfrom pemn_datagen import cli\nsys.argv = ['pemn-datagen', '--version']\n"
        "try:\n    cli.main()\nexcept SystemExit:\n    pass\n"
        "print(os.environ['OMP_NUM_THREADS'], os.environ['OMP_WAIT_POLICY'])"
    )
    for user, want in (({}, "1 PASSIVE"), ({"OMP_NUM_THREADS": "2"}, "2 PASSIVE"),
                       ({"OMP_WAIT_POLICY": "ACTIVE"}, "1 ACTIVE")):  # fmt: skip
        env = {k: v for k, v in os.environ.items() if not k.startswith("OMP_")} | user
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           env=env, cwd=ROOT, timeout=60)  # fmt: skip
        assert r.returncode == 0, r.stderr
        assert r.stdout.splitlines()[-1] == want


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


# ------------------------------------------------------------------ help for a new user


def _commands():
    """Every command of the app as (words after pemn-datagen, click command), groups too."""
    import typer

    from pemn_datagen.cli import app

    out = []

    def walk(cmd, path):
        out.append((path, cmd))
        for name, sub in getattr(cmd, "commands", {}).items():  # a group's commands
            walk(sub, [*path, name])

    walk(typer.main.get_command(app), [])
    return out


def _help(*words: str) -> str:
    from typer.testing import CliRunner

    from pemn_datagen.cli import app

    r = CliRunner().invoke(app, [*words, "-h"], env={"COLUMNS": "200", "NO_COLOR": "1"})
    assert r.exit_code == 0, r.output
    return r.stdout


def test_every_option_and_argument_of_every_command_is_described():
    commands = _commands()
    assert len(commands) >= 13  # the app, 9 commands, the ego group and its 2 commands
    undocumented = [
        f"pemn-datagen {' '.join(path)} {p.opts[0] if p.opts else p.name}"
        for path, cmd in commands
        for p in cmd.params
        if not (getattr(p, "help", None) or "").strip()
    ]
    assert not undocumented, undocumented


def test_every_command_shows_an_example_of_itself_on_its_own_line():
    for path, _ in _commands():
        if not path:
            continue
        text = _help(*path)
        lines = [line.strip() for line in text.splitlines()]
        assert "Example:" in lines, (path, text)
        after = lines[lines.index("Example:") + 1 :]
        assert any(line.startswith(f"pemn-datagen {' '.join(path)} ") for line in after), text
        assert "[bold]" not in text  # the markup renders, it is not shown


def test_the_top_level_help_shows_the_typical_flow_in_order():
    text = _help()
    assert "thin call" not in text and "library" not in text
    steps = ["validate", "build", "verify", "report", "ego train", "ego eval"]
    at = [text.index(f"pemn-datagen {s} ") for s in steps]
    assert at == sorted(at), text


def test_set_help_shows_both_index_forms():
    text = " ".join(_help("validate").split())
    assert "levels.0.horizon_steps=300" in text and "levels[0].horizon_steps=300" in text


def test_help_reads_well_at_80_columns():
    """At a terminal's 80 columns: paragraphs wrap whole (no orphan word where the
    docstring broke its line), options show what their value is rather than its type and
    range, --set's help is whole, and examples use the packaged spec names that work from
    any directory."""
    from typer.testing import CliRunner

    from pemn_datagen.cli import app

    for path, _ in _commands():
        r = CliRunner().invoke(app, [*path, "-h"], env={"COLUMNS": "80", "NO_COLOR": "1"})
        assert r.exit_code == 0, r.output
        text = r.stdout
        for tag in ("<int", "<float", "<str>", "<list[", "[x>=", "…"):
            assert tag not in text, (path, tag, text)
        assert "specs/" not in text.split("Example:")[-1], (path, text)
    # each paragraph of a command's description is one line, wrapped by the help alone
    import typer

    group = typer.main.get_command(app)
    for name in group.commands:
        cmd = group.get_command(None, name)
        if hasattr(cmd, "commands"):
            continue  # a group's help keeps its examples' lines
        for para in (cmd.help or "").split("\n\n"):
            assert "\n" not in para, (name, para)
    text = CliRunner().invoke(app, ["build", "-h"], env={"COLUMNS": "80"}).stdout
    assert "shards, writes the manifest and renders the report. A rerun reuses every" in text
    build = " ".join(_help("build").split())
    assert "pemn-datagen build smoke --jobs 2" in build and "--workers 2" not in build
    assert "packaged spec by name: level1-6, quick, smoke" in build


# ------------------------------------------------------------------ --out defaults


def test_every_dataset_command_of_a_spec_defaults_out_to_datasets_spec_name(tmp_path, monkeypatch):
    """train, grid and build, given specs/smoke.yaml and no --out, all work in
    datasets/smoke (build's default): never in another spec's directory."""
    from typer.testing import CliRunner

    import pemn_datagen.pipeline.build as build_module
    import pemn_datagen.pipeline.checks as checks_module
    import pemn_datagen.rl.population as population_module
    from pemn_datagen.cli import app

    seen = {}

    def fake_train(spec, root, jobs, on_job, on_iter, **kwargs):
        seen["train"] = root

    def fake_grid(root, spec, level, episodes, seed=0, on_progress=None):
        seen["grid"] = root
        raise FileNotFoundError(f"{root}: no population (stopped by the test)")

    def fake_build(spec, root, *args, **kwargs):
        seen["build"] = root
        raise build_module.BuildError(f"{root}: stopped by the test")

    monkeypatch.setattr(population_module, "train_population", fake_train)
    monkeypatch.setattr(checks_module, "grid_report", fake_grid)
    monkeypatch.setattr(build_module, "build", fake_build)
    monkeypatch.chdir(tmp_path)
    smoke = str(ROOT / "specs" / "smoke.yaml")
    runner = CliRunner()
    r = runner.invoke(app, ["train", smoke, "--level", "1", "--pair", "0,1", "--algo", "pemn"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["grid", smoke, "--level", "1", "--episodes", "2"])
    assert r.exit_code == 2 and "datasets/smoke: no population" in r.output, r.output
    r = runner.invoke(app, ["build", smoke])
    assert r.exit_code == 1 and "datasets/smoke: stopped by the test" in r.output, r.output
    assert seen == {k: Path("datasets") / "smoke" for k in ("train", "grid", "build")}
    r = runner.invoke(app, ["grid", smoke, "--out", str(tmp_path / "elsewhere")])
    assert seen["grid"] == tmp_path / "elsewhere"


# ------------------------------------------------------------------ --set paths


def test_set_takes_a_list_index_written_either_way():
    from pemn_datagen.config import load_spec

    smoke = ROOT / "specs" / "smoke.yaml"
    dotted = load_spec(smoke, ["levels.1.horizon_steps=300", "levels.0.road.width_m.1=7.3"])
    bracketed = load_spec(smoke, ["levels[1].horizon_steps=300", "levels[0].road.width_m[1]=7.3"])
    assert dotted.levels[1].horizon_steps == 300 and dotted.levels[0].road.width_m[1] == 7.3
    assert dotted.spec_hash() == bracketed.spec_hash() != load_spec(smoke).spec_hash()
    r = _cli("validate", "specs/smoke.yaml", "--set", "levels.0.horizon_steps=300")
    assert r.returncode == 0, r.stderr


def test_a_set_path_that_the_spec_lacks_names_the_path():
    cases = {
        "levels.5.horizon_steps=1": "levels.5.horizon_steps: levels has 2 item(s) (0 to 1), "
        "no item 5",
        "seed.x=1": "seed.x: seed is a value (7), not a section or a list",
        "levels.first.level=1": "levels.first.level: levels is a list: name an item by its index",
        "levels..x=1": "levels..x: not a spec path: write it like levels.0.horizon_steps=300",
        "levels.0.horizon_steps": "--set: expected PATH=VALUE like levels.0.horizon_steps=300",
    }
    for item, message in cases.items():
        r = _cli("validate", "specs/smoke.yaml", "--set", item)
        assert r.returncode == 2, (item, r.stdout)
        assert message in r.stderr, (item, r.stderr)
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


# ------------------------------------------------------------------ rule-check verdict


def _verdicts(stdout: str) -> dict[str, str]:
    """The verdict lines: {"level 3": "FAIL", ...}."""
    return dict(re.findall(r"^(level \d+): (PASS|FAIL)\b", stdout, flags=re.MULTILINE))


def test_rule_check_passes_the_default_spec_at_its_hardest_level():
    r = _cli("rule-check", "specs/level1-6.yaml", "--level", "6")
    assert r.returncode == 0, r.stdout + r.stderr
    assert _verdicts(r.stdout) == {"level 6": "PASS"}
    assert "rule-check: all 1 level(s) PASS" in r.stdout


def test_rule_check_fails_a_level_below_its_thresholds_and_exits_1():
    # a horizon of 20 steps (2 s) lets no car reach its goal on level 3 (index 1)
    r = _cli("rule-check", "specs/smoke.yaml", "--maps", "20", "--set",
             "levels.1.horizon_steps=20", "--min-both-goal", "0.5")  # fmt: skip
    assert r.returncode == 1, r.stdout + r.stderr
    assert _verdicts(r.stdout) == {"level 1": "PASS", "level 3": "FAIL"}, r.stdout
    fail = next(line for line in r.stdout.splitlines() if line.startswith("level 3"))
    assert "lone goal 0.000 < 0.990" in fail and "timeout 1.000" in fail, fail
    assert "rule-check: level(s) 3 FAIL" in r.stderr and "Traceback" not in r.stderr


def test_rule_check_thresholds_decide_the_verdict():
    """The smoke spec's short horizon leaves some two-car episodes in a timeout: the default
    both-goal share fails it, a lower one passes it."""
    args = ("rule-check", "specs/smoke.yaml", "--level", "1", "--maps", "40")
    strict = _cli(*args)
    assert strict.returncode == 1 and "level 1: FAIL: both goal" in strict.stdout, strict.stdout
    lenient = _cli(*args, "--min-both-goal", "0.5")
    assert lenient.returncode == 0 and "level 1: PASS" in lenient.stdout, lenient.stdout
    r = _cli(*args, "--max-collision", "1.5")
    assert r.returncode == 2 and "--max-collision" in r.stderr


# ------------------------------------------------------------------ report figures


def test_the_reports_manifest_summary_labels_and_rounds_its_figures(tmp_path):
    import json

    from pemn_datagen.pipeline.report.html import _manifest_html, fmt_number, fmt_value

    manifest = {
        "spec_hash": "28ea473252821ea4",
        "spec": {"name": "smoke", "seed": 7},
        "created_by": "pemn-datagen 0.1.0",
        "schema_version": 2,
        "counts": {"episodes": 56, "agent_steps": 7064},
        "timings": {
            "manifest": 0.5232827019999604,
            "population": 12.12627039400104,
            "rollouts": 3.0122559719999344,
            "rollouts.rollout": 4.276649311000142,
            "rollouts.mcap": 0.6643826590043318,
        },  # fmt: skip
        "totals": {"bytes": 3832882, "files": 308},
        "extra": {"executor": "local", "workers": 2},
    }
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    page = _manifest_html(tmp_path)
    shown = dict(re.findall(r"<dt>([^<]*)</dt><dd>([^<]*)</dd>", page))
    assert shown["spec"] == "smoke, hash 28ea473252821ea4"
    assert shown["built by"] == "pemn-datagen 0.1.0, schema version 2"
    assert shown["episodes"] == "56" and shown["agent-steps"] == "7,064"
    assert shown["files"] == "308, 3.7 MiB in all"
    assert shown["executor"] == "local, 2 rollout workers"
    assert shown["time: manifest (wall)"] == "0.5 s"
    assert shown["time: population (wall)"] == "12.1 s"
    # the workers' parts are labelled as sums, so that 4.3 s above the 3.0 s wall reads right
    assert shown["time: rollouts (wall)"] == "3.0 s"
    assert shown["time: rollouts: simulation (summed over workers)"] == "4.3 s"
    assert shown["time: rollouts: MCAP writing (summed over workers)"] == "0.7 s"
    assert not any("." in k.split(":")[0] for k in shown), shown  # no dotted keys
    assert not re.search(r"\d\.\d{4,}", page), page
    assert fmt_value("stage_s", 3599.96) == "3,600.0 s" and fmt_number(0.0) == "0.000"


def test_grid_shows_its_progress_pair_by_pair(built):
    from typer.testing import CliRunner

    from pemn_datagen.cli import app

    smoke = str(ROOT / "specs" / "smoke.yaml")
    r = CliRunner().invoke(app, ["grid", smoke, "--out", str(built), "-l", "1", "--episodes", "2"])
    assert r.exit_code == 0, r.output
    assert "grid 4/4 level 1 pair (1, 1)" in r.output and "trend:" in r.output, r.output


def test_no_user_named_output_writes_over_a_datasets_own_files(built, tmp_path):
    """show --out, diversity --json, grid --json, maps --out and ego eval --out refuse a
    path among a dataset's tables, records or population, or over its manifest or card,
    before any work, and leave the file as it was; report/ and other folders are the user's."""
    import shutil

    from typer.testing import CliRunner

    from pemn_datagen.cli import app

    ds = tmp_path / "ds"
    shutil.copytree(built, ds)
    part = sorted((ds / "steps").rglob("*.parquet"))[0]
    eid = sorted(p.name for p in (ds / "report" / "episodes").iterdir())[0].removesuffix(".html")
    smoke = str(ROOT / "specs" / "smoke.yaml")
    before = {p: p.read_bytes() for p in (ds / "manifest.json", ds / "README.md", part)}
    cases = [
        ["show", str(ds), eid, "--out", str(ds / "manifest.json")],
        ["diversity", str(ds), "--json", str(part)],
        ["grid", smoke, "--out", str(ds), "--json", str(ds / "manifest.json")],
        ["maps", smoke, "--out", str(ds / "README.md")],
        ["ego", "eval", str(ds), "--out", str(ds / "agents" / "table.csv")],
        ["ego", "eval", str(ds), "--out", str(ds / "manifest.csv")],  # its .json beside it
    ]
    for args in cases:
        r = CliRunner().invoke(app, args)
        assert r.exit_code == 2, (args, r.output)
        assert "is a file of the dataset" in r.output and "Traceback" not in r.output, r.output
        assert len(r.output.strip().splitlines()) == 1, r.output
    assert {p: p.read_bytes() for p in before} == before
    r = CliRunner().invoke(app, ["show", str(ds), eid, "--out", str(ds / "report" / "mine.html")])
    assert r.exit_code == 0 and (ds / "report" / "mine.html").is_file(), r.output
