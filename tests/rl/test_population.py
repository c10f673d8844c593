"""Training the population: resumable jobs and safe checkpoints, checkpoint selection."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pemn_datagen.config import SelectSpec
from pemn_datagen.rl.checkpoints import load_policy
from pemn_datagen.rl.jobs import plan
from pemn_datagen.rl.population import train_population
from pemn_datagen.stats import alpha_trend, by_alpha

ROOT = Path(__file__).resolve().parents[2]


def test_training_is_deterministic(smoke, tmp_path):
    """Same spec, seed and threads: the same checkpoint bytes."""
    jobs = [j for j in plan(smoke, [1], [(0.2, 0.8)], ["pemn"])]
    a = train_population(smoke, tmp_path / "a", jobs)
    b = train_population(smoke, tmp_path / "b", jobs)
    for name in a:
        assert a[name].name == b[name].name  # same config hash
        pa, pb = (a[name] / "policy.pt").read_bytes(), (b[name] / "policy.pt").read_bytes()
        assert pa == pb, name


def test_train_cli_writes_resumable_jobs_and_safe_checkpoints(tmp_path):
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "pemn_datagen.cli", "train", "specs/smoke.yaml", "--level", "1",
           "--pair", "0.0,1.0", "--algo", "pemn", "--algo", "ippo", "--out", str(out)]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    dirs = sorted((out / "population" / "level=1").iterdir())
    names = [p.name.rsplit("-", 1)[0] for p in dirs]
    # the two warm starts (one per actor kind), then the jobs
    assert names == ["bc-conditioned", "bc-plain", "ippo", "pemn-0.0-1.0", "pemn-base"]
    for d in dirs[2:]:
        meta = json.loads((d / "job.json").read_text())
        assert meta["agent_steps"] >= meta["job"]["budget"]
        assert (d / "curve.parquet").is_file()
        pol = load_policy(d)
        assert pol.algo == meta["policy"]["algo"]
    r2 = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r2.returncode == 0 and r2.stdout.count("skipped (done)") == 3, r2.stdout
    bad = subprocess.run(cmd[:5] + ["--pair", "0.5,1.5"], capture_output=True, text=True,
                         cwd=ROOT, timeout=60)  # fmt: skip
    assert bad.returncode == 2 and "--pair: personality must lie in [0, 1]" in bad.stderr
    # the grid over the trained population: the fine-tuned pair drives (0, 1), the base the rest
    js = tmp_path / "grid" / "level1.json"
    g = subprocess.run([sys.executable, "-m", "pemn_datagen.cli", "grid", "specs/smoke.yaml",
                        "--level", "1", "--episodes", "3", "--out", str(out), "--json", str(js)],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)  # fmt: skip
    assert g.returncode == 0, g.stderr
    assert "1 of 4 pairs fine-tuned" in g.stdout and "trend:" in g.stdout, g.stdout
    lv = json.loads(js.read_text())["levels"]["1"]
    assert [s.rsplit("-", 1)[0] for s in lv["sources"]] == [
        "pemn-base", "pemn-0.0-1.0", "pemn-base", "pemn-base"]  # fmt: skip
    coll, se = np.array(lv["collision"]), np.array(lv["collision_se"])
    assert coll.shape == se.shape == (2, 2) and ((coll >= 0) & (coll <= 1)).all()
    assert lv["collision_by_alpha"] == pytest.approx(by_alpha(coll))
    assert lv["collision_slope"] == pytest.approx(alpha_trend([0.0, 1.0], coll, se)[0])
    bad = subprocess.run([sys.executable, "-m", "pemn_datagen.cli", "grid", "specs/smoke.yaml",
                          "--out", str(out), "--json", str(tmp_path)],
                         capture_output=True, text=True, cwd=ROOT, timeout=60)  # fmt: skip
    assert bad.returncode == 2 and "--json: " in bad.stderr and "Traceback" not in bad.stderr


def test_checkpoint_selection_keeps_the_best_validation_checkpoint(smoke, tmp_path):
    """With training.select, the base and each pair keep the checkpoint with the best
    validation success; the saved policy is that checkpoint (its score, re-measured, is the
    chosen candidate's), and the job records every candidate."""
    from pemn_datagen.rl.evaluate import pair_success

    spec = smoke.model_copy(update={"training": smoke.training.model_copy(update={
        "select": SelectSpec(every_iters=1, episodes=4, pair_episodes=8,
                             pair_max_budget_agent_steps=6000)})})  # fmt: skip
    dirs = train_population(spec, tmp_path, plan(spec, [1], [(0.0, 1.0)], ["pemn"]))
    base = json.loads((dirs["level1/pemn-base"] / "job.json").read_text())["selection"]
    steps = [c["agent_steps"] for c in base["candidates"]]
    assert steps[0] == 0 and steps == sorted(steps) and len(steps) >= 3
    best = max(c["score"] for c in base["candidates"])
    chosen = [c for c in base["candidates"] if c["agent_steps"] == base["chosen_agent_steps"]]
    assert chosen and chosen[0]["score"] == best
    grid = spec.personality.alphas
    pol = load_policy(dirs["level1/pemn-base"])
    again = pair_success(spec, 1, pol, [(a, b) for a in grid for b in grid], 4).mean()
    assert again == pytest.approx(best)
    pair = json.loads((dirs["level1/pemn-0.0-1.0"] / "job.json").read_text())["selection"]
    scores = {c["agent_steps"]: c["score"] for c in pair["candidates"]}
    assert scores[pair["chosen_agent_steps"]] == max(scores.values())
    # it stops at the rule driver's success (less the tolerance), or at the longest budget
    last = pair["candidates"][-1]
    assert max(scores.values()) >= pair["rule_score"] - 0.02 or last["agent_steps"] >= 6000
    again = pair_success(spec, 1, load_policy(dirs["level1/pemn-0.0-1.0"]), [(0.0, 1.0)], 8)[0]
    assert again == pytest.approx(max(scores.values()))


class _Payload:
    """An object a checkpoint must never bring back (torch.save pickles it)."""

    def __reduce__(self):
        return (print, ("this must not run",))


def test_a_checkpoint_with_objects_beyond_tensors_is_refused_as_foreign(tmp_path):
    """The safe loader refuses a pickle of other objects unread, and says it is not a
    checkpoint of this package, never torch's hint that weights_only=False would load it."""
    import torch

    from pemn_datagen.rl.checkpoints import CheckpointError, load_state

    path = tmp_path / "policy.pt"
    torch.save({"net": _Payload()}, path)
    with pytest.raises(CheckpointError) as err:
        load_state(path)
    msg = str(err.value)
    assert str(path) in msg and "not a pemn-datagen checkpoint" in msg
    assert "will likely succeed" not in msg and "do not load it" in msg
