"""Resources checked up front: the memory a build needs, estimated from its spec, against the
memory the machine has; refused with both figures before anything runs, unless forced."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from pemn_datagen.cli import app
from pemn_datagen.config import load_spec
from pemn_datagen.pipeline import build as build_module
from pemn_datagen.pipeline import resources
from pemn_datagen.pipeline.build import BuildSummary, build, plan_shards
from pemn_datagen.pipeline.resources import ResourceError, check_memory, estimate_memory

ROOT = Path(__file__).resolve().parents[2]
GIB = 2**30
# the spec: 16384 envs x 2049 steps x 2 cars x 107 floats = 26.8 GiB of observations
HUGE = ["training.num_envs=16384", "training.ppo.rollout_steps=2048"]


def _check(spec, **kwargs):
    return check_memory(spec, plan_shards(spec), **kwargs)


def _estimate(spec, **kwargs):
    return estimate_memory(spec, plan_shards(spec), **kwargs)


def test_a_rollout_past_the_machines_memory_is_refused_with_both_figures():
    spec = load_spec("smoke", HUGE)
    with pytest.raises(ResourceError) as err:
        _check(spec, jobs=2, workers=2, available=32 * GIB)
    msg = str(err.value)
    assert "population stage needs about 377.7 GiB" in msg
    assert "2 processes x 188.9 GiB" in msg and "26.8 GiB of observations" in msg
    assert "32.0 GiB available" in msg and "--force-resources" in msg
    # one job at a time halves it; still too much
    with pytest.raises(ResourceError, match="needs about 188.9 GiB"):
        _check(spec, jobs=1, workers=2, available=32 * GIB)


def test_real_specs_fit_a_small_machine():
    """The bounds leave real use room: the smoke spec in 1 GiB, level1-6 in 4 GiB (its
    largest process: behaviour cloning, under 1 GiB), both with 2 jobs and 2 workers."""
    _check(load_spec("smoke"), jobs=2, workers=2, available=1 * GIB)
    est = _check(load_spec(ROOT / "specs" / "level1-6.yaml"), jobs=2, workers=2, available=4 * GIB)
    assert max(e.per_process for e in est) < 1 * GIB


def test_the_estimate_grows_with_what_the_rollout_holds():
    envs = ["training.num_envs=2048"]
    small = _estimate(load_spec("smoke", envs))[0]
    big = _estimate(load_spec("smoke", [*envs, "levels.0.spawn.agents_per_end=2"]))[0]
    assert small.stage == big.stage == "population"
    # 4 cars instead of 2: twice the observations, and 2 more copies per other car
    assert big.per_process > 2 * small.per_process - resources.PROCESS_BYTES


def test_a_resumed_build_leaves_out_the_jobs_it_finished(built: Path):
    """Once the population is trained, only the rollouts are estimated: a rerun is not
    refused for training it will not do."""
    stages = [e.stage for e in _estimate(load_spec("smoke"), root=built)]
    assert stages == ["rollouts"]
    assert [e.stage for e in _estimate(load_spec("smoke"))] == ["population", "rollouts"]


def test_build_refuses_before_writing_anything(tmp_path: Path, monkeypatch):
    monkeypatch.setattr(resources, "available_memory", lambda: 32 * GIB)
    out = tmp_path / "ds"
    with pytest.raises(ResourceError, match="32.0 GiB available"):
        build(load_spec("smoke", HUGE), out, workers=1, jobs=2)
    assert not out.exists()


def test_the_cli_refuses_in_one_line_and_force_resources_goes_ahead(tmp_path, monkeypatch):
    monkeypatch.setattr(resources, "available_memory", lambda: 32 * GIB)
    calls = []

    def fake_build(spec, root, *args, **kwargs):  # the stages themselves, not run here
        calls.append(root)
        return BuildSummary(root)

    monkeypatch.setattr(build_module, "_build", fake_build)
    args = ["build", "smoke", "--out", str(tmp_path / "ds"), "--workers", "1"]
    args += [x for s in HUGE for x in ("--set", s)]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 1 and calls == []
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: memory: the population stage needs")
    assert "32.0 GiB available" in lines[0]
    r = CliRunner().invoke(app, [*args, "--force-resources"])
    assert r.exit_code == 0, r.output
    assert calls == [(tmp_path / "ds").absolute()]


def test_train_refuses_the_same_way(tmp_path, monkeypatch):
    """``train`` trains the same population: refused in one line before anything is
    written."""
    monkeypatch.setattr(resources, "available_memory", lambda: 32 * GIB)
    out = tmp_path / "pop"
    args = ["train", "smoke", "--out", str(out), "--level", "1", "--algo", "ippo"]
    r = CliRunner().invoke(app, [*args, *(x for s in HUGE for x in ("--set", s))])
    assert r.exit_code == 1, r.output
    lines = r.stderr.strip().splitlines()
    assert lines[-1].startswith("error: memory: the population stage needs about 188.9 GiB")
    assert "32.0 GiB available" in lines[-1]
    assert not out.exists()
