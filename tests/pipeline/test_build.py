"""End to end: ``build`` on specs/smoke.yaml, its manifest, resume after SIGKILL,
determinism, the Ray executor, and refusing what must be refused."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import polars as pl
import pytest

from pemn_datagen.config import load_spec
from pemn_datagen.data.manifest import verify
from pemn_datagen.io import sha256_file
from pemn_datagen.pipeline.build import BUILD_FILE, MANIFEST, BuildError, build, plan_shards

ROOT = Path(__file__).resolve().parents[2]
SMOKE = ROOT / "specs" / "smoke.yaml"


def data_hashes(root: Path) -> dict[str, str]:
    """sha256 of every data file (tables, MCAP) and checkpoint, by relative path (training
    curves and job.json hold wall-clock timings, so they are left out)."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        top = rel.split("/")[0]
        if p.is_file() and (top in ("steps", "agents", "episodes", "maps", "mcap")
                            or (top == "population" and p.suffix == ".pt")):  # fmt: skip
            out[rel] = sha256_file(p)
    return out


def test_build_writes_a_verified_dataset(built: Path):
    spec = load_spec(SMOKE)
    manifest = json.loads((built / MANIFEST).read_text())
    assert manifest["spec_hash"] == spec.spec_hash()
    assert verify(built) == []
    shards = plan_shards(spec)
    n_pairs = len(spec.personality.alphas) ** 2 + 3
    scenes = spec.generation.counterfactual.scenes
    per_level = (sum(spec.generation.episodes_per_pair.values()) + scenes) * n_pairs
    episodes = pl.read_parquet(built / "episodes", hive_partitioning=True)
    assert episodes.height == per_level * len(spec.levels)
    cf = episodes.filter(pl.col("scene_id").is_not_null())
    assert cf.height == scenes * n_pairs * len(spec.levels) > 0
    assert episodes["episode_id"].n_unique() == episodes.height
    assert sorted(episodes["split"].unique()) == ["test", "train", "val"]
    # disjoint map streams per split
    seeds = episodes.group_by("split").agg(pl.col("map_seed").unique())
    sets = [set(x) for x in seeds["map_seed"]]
    assert not (sets[0] & sets[1]) and not (sets[0] & sets[2]) and not (sets[1] & sets[2])
    for s in shards:
        for p in s.files(built).values():
            assert p.is_file(), p
    # MCAP for the test shards alone (smoke's generation.mcap: test), scenes included
    assert {s.split for s in shards if s.mcap} == {"test"} and any(s.scenes for s in shards)
    mcap = {p.relative_to(built).as_posix() for p in (built / "mcap").rglob("*.mcap")}
    assert mcap == {s.files(built)["mcap"].relative_to(built).as_posix()
                    for s in shards if s.split == "test"}  # fmt: skip
    assert mcap == {e["path"] for e in manifest["files"] if e["path"].startswith("mcap/")}
    agents = pl.read_parquet(built / "agents", hive_partitioning=True)
    pemn = agents.filter(pl.col("policy") == "pemn")
    assert pemn["alpha"].null_count() == 0
    assert agents.filter(pl.col("policy") == "ippo")["alpha"].null_count() > 0
    steps = pl.scan_parquet(built / "steps", hive_partitioning=True)
    rows = steps.select(pl.len()).collect().item()
    assert rows > 0
    # the manifest's per-file rows match the files
    entries = {f["path"]: f for f in manifest["files"]}
    one = next(k for k in entries if k.startswith("steps/"))
    assert entries[one]["rows"] == pl.read_parquet(built / one).height
    assert (built / "report" / "index.html").is_file()


def test_rerun_is_a_no_op_and_other_specs_are_refused(built: Path):
    before = data_hashes(built)
    spec = load_spec(SMOKE)
    summary = build(spec, built, workers=1)
    assert summary.shards_run == 0
    assert data_hashes(built) == before
    other = load_spec(SMOKE, ["generation.seed=99"])
    with pytest.raises(BuildError, match="another spec"):
        build(other, built, workers=1)
    assert data_hashes(built) == before


def test_invalid_spec_changes_nothing(tmp_path: Path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(SMOKE.read_text().replace("seed: 7", "seed: seven"))
    out = tmp_path / "ds"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run(
        [sys.executable, "-m", "pemn_datagen.cli", "build", str(bad), "--out", str(out)],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2
    assert "seed" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()


def _cli_build(out: Path, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT), NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")
    # a relative --out (from the output's parent directory): the manifest's paths must not
    # depend on how the directory was named
    cmd = [sys.executable, "-m", "pemn_datagen.cli", "build", str(SMOKE), "--out", out.name,
           "--workers", "1", *extra]  # fmt: skip
    return subprocess.Popen(cmd, env=env, cwd=out.parent, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)  # fmt: skip


def _count_files(root: Path) -> int:
    """Files under root while a build runs (os.walk skips a directory renamed or removed
    under it, where Path.rglob raises)."""
    return sum(len(files) for _, _, files in os.walk(root))


def test_sigkill_then_rerun_equals_an_uninterrupted_build(built: Path, tmp_path: Path):
    """Kill the build of one level at several points (while training, while writing shards),
    rerun it each time: the result equals that level of the uninterrupted build, and no
    partial file remains."""
    out = tmp_path / "ds"
    want = {k: v for k, v in data_hashes(built).items() if "level=3/" in k or "level-3/" in k}
    total = len(want)
    kills = 0
    for target in (0.05, 0.3, 0.6, 0.85):
        if (out / MANIFEST).is_file():
            break
        proc = _cli_build(out, "--level", "3")
        deadline = time.monotonic() + 300
        while proc.poll() is None and time.monotonic() < deadline:
            if _count_files(out) >= target * total:
                break
            time.sleep(0.02)
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            kills += 1
        proc.wait()
        assert not (out / MANIFEST).is_file() or proc.returncode == 0
    assert kills >= 2, "the build finished before it could be killed twice"
    proc = _cli_build(out, "--level", "3")
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err.decode()[-2000:]
    assert data_hashes(out) == want
    assert verify(out) == []
    leftovers = [p for p in out.rglob("*") if ".tmp" in p.name]
    assert leftovers == []


def test_ray_executor_equals_local(built: Path, tmp_path: Path):
    import ray  # noqa: F401  (in the test extra: a missing Ray fails here, never skips)

    out = tmp_path / "ray"
    # reuse the trained population: only the rollouts run on Ray
    import shutil

    shutil.copytree(built / "population", out / "population")
    spec = load_spec(SMOKE)
    (out / BUILD_FILE).write_text(json.dumps({"spec_hash": spec.spec_hash()}))
    build(spec, out, executor="ray", workers=2)
    want = {k: v for k, v in data_hashes(built).items()}
    assert data_hashes(out) == want


def test_process_pool_equals_in_process(built: Path, tmp_path: Path):
    out = tmp_path / "pool"
    import shutil

    shutil.copytree(built / "population", out / "population")
    build(load_spec(SMOKE), out, workers=2, report=False)
    assert data_hashes(out) == data_hashes(built)


def test_unwritable_output_is_one_clear_line(tmp_path: Path):
    """An output path that cannot be created (here: below a regular file; as root, mode bits
    would not stop a write) fails with one line naming the path, exit 1, no traceback."""
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = blocker / "ds"
    r = subprocess.run(
        [sys.executable, "-m", "pemn_datagen.cli", "build", str(SMOKE), "--out", str(out)],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert r.returncode == 1
    assert "Traceback" not in r.stderr
    lines = [x for x in r.stderr.splitlines() if x.startswith("error:")]
    assert len(lines) == 1 and str(blocker) in lines[0], r.stderr
