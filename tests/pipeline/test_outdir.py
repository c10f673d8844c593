"""Nothing lost, nothing re-blessed: a build writes only into a directory of its own, removes
only what it wrote, rebuilds what was damaged, never deletes its manifest first, and one
build at a time; ``verify`` sees every file and every edit of the manifest."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pemn_datagen.config import load_spec
from pemn_datagen.data.manifest import verify
from pemn_datagen.io import sha256_file
from pemn_datagen.pipeline.build import BUILD_FILE, MANIFEST, BuildError, build, plan_shards
from pemn_datagen.pipeline.outdir import locked
from tests.pipeline.test_build import data_hashes

ROOT = Path(__file__).resolve().parents[2]
SMOKE = ROOT / "specs" / "smoke.yaml"


def _cli(*args: str, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT), NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "pemn_datagen.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=cwd, timeout=timeout)


def _one_error_line(r: subprocess.CompletedProcess) -> str:
    assert r.returncode == 1, r.stderr[-2000:]
    assert "Traceback" not in r.stderr, r.stderr[-2000:]
    lines = [x for x in r.stderr.splitlines() if x.startswith("error:")]
    assert len(lines) == 1, r.stderr[-2000:]
    return lines[0]


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


@pytest.fixture
def copy(built: Path, tmp_path: Path) -> Path:
    """A private copy of the built smoke dataset, free to damage."""
    out = tmp_path / "ds"
    shutil.copytree(built, out)
    return out


# ------------------------------------------------------------------ whose directory
@pytest.mark.parametrize("overwrite", [False, True])
def test_a_foreign_directory_is_refused_and_left_as_it_was(tmp_path: Path, overwrite: bool):
    """A web app's folder (its own manifest.json) and a folder of photos and a thesis: refused
    with the path named, --overwrite or not; not a byte of it changes, no lock file is left."""
    app = tmp_path / "app"
    (app / "maps" / "europe").mkdir(parents=True)
    (app / "maps" / "europe" / "holiday.png").write_bytes(b"\x89PNG holiday")
    (app / "report").mkdir()
    (app / "report" / "thesis.docx").write_bytes(b"chapter one")
    (app / "steps").mkdir()
    (app / "steps" / "notes.tmp-1-ab").write_text("mine, not a temp file")
    (app / MANIFEST).write_text(json.dumps({"name": "My PWA", "start_url": "/"}))
    before = _tree(app)
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "draft.txt").write_text("keep me")
    for d in (app, plain):
        r = _cli("build", str(SMOKE), "--out", str(d), *(["--overwrite"] if overwrite else []))
        line = _one_error_line(r)
        assert str(d) in line and "nothing was written" in line
    if not overwrite:  # train writes population/ into --out: the same rule
        line = _one_error_line(_cli("train", str(SMOKE), "--out", str(app)))
        assert str(app) in line and "nothing was written" in line
    assert _tree(app) == before
    assert _tree(plain) == {"draft.txt": b"keep me"}


def test_overwrite_removes_only_what_the_dataset_wrote(copy: Path):
    """A user's files inside the data folders (one named like an old-style temp file) survive
    --overwrite with another spec; what the old dataset listed as its own is gone."""
    mine = {
        "maps/europe/holiday.png": b"\x89PNG",
        "report/thesis.docx": b"chapter one",
        "steps/level-1/notes.tmp-12-cafe": b"notes",
        "steps/notes.txt": b"a note in the data folder",
        "population/level=1/README": b"about my jobs",
    }
    for rel, data in mine.items():
        (copy / rel).parent.mkdir(parents=True, exist_ok=True)
        (copy / rel).write_bytes(data)
    old = json.loads((copy / MANIFEST).read_text())
    old_data = [e["path"] for e in old["files"] if not e["path"].startswith("population/")]
    other = load_spec(SMOKE, ["generation.seed=99", "generation.episodes_per_pair.val=0"])
    with pytest.raises(BuildError, match="another spec"):
        build(other, copy, workers=1)
    summary = build(other, copy, workers=1, overwrite=True)  # steps/notes.txt breaks nothing
    assert summary.shards_run == len(plan_shards(other))
    for rel, data in mine.items():
        assert (copy / rel).read_bytes() == data, rel
    new = json.loads((copy / MANIFEST).read_text())
    assert new["spec_hash"] == other.spec_hash()
    listed = {e["path"] for e in new["files"]}
    gone = [r for r in old_data if r not in listed]
    assert gone and not any((copy / r).exists() for r in gone)  # the val shards of seed 7
    assert (copy / "report" / "index.html").is_file()
    assert verify(copy) == [
        "maps/europe/holiday.png: not listed in manifest.json",
        "population/level=1/README: not listed in manifest.json",
        "steps/level-1/notes.tmp-12-cafe: not listed in manifest.json",
        "steps/notes.txt: not listed in manifest.json",
    ]


def test_an_unreadable_manifest_is_not_ours(copy: Path):
    (copy / BUILD_FILE).unlink()
    (copy / MANIFEST).write_text("[]")
    with pytest.raises(BuildError, match="not a pemn-datagen manifest"):
        build(load_spec(SMOKE), copy, workers=1, overwrite=True)
    assert (copy / MANIFEST).read_text() == "[]"


# ------------------------------------------------------------------ honest reruns
def test_a_damaged_shard_is_rebuilt_not_re_blessed(copy: Path, built: Path):
    want = data_hashes(built)
    shards = plan_shards(load_spec(SMOKE))
    parquet = shards[3].files(copy)["steps"]
    data = bytearray(parquet.read_bytes())
    data[len(data) // 2] ^= 0xFF
    parquet.write_bytes(bytes(data))
    mcap = next(s for s in shards if s.mcap).files(copy)["mcap"]  # a test shard
    mcap.write_bytes(mcap.read_bytes()[:-64])
    assert len(verify(copy)) == 2
    summary = build(load_spec(SMOKE), copy, workers=1, report=False)
    assert summary.shards_run == 2 and len(summary.shards_rebuilt) == 2
    assert any("sha256 differs" in w for w in summary.shards_rebuilt)
    assert data_hashes(copy) == want  # the bytes are right again ...
    assert verify(copy) == []  # ... and only therefore does verify pass


def test_a_dataset_without_shard_records_is_reused_against_its_manifest(copy: Path):
    """A dataset written before shard records: its shards match its manifest, so a rerun
    reuses them all and writes their records."""
    shutil.rmtree(copy / "shards")
    summary = build(load_spec(SMOKE), copy, workers=1, report=False)
    assert summary.shards_run == 0
    assert (copy / "shards").is_dir() and verify(copy) == []


def test_a_level_rerun_adds_to_the_dataset(copy: Path):
    """``--level 1`` after a full build: the manifest keeps vouching for level 3 (its files
    checked, still as listed), with the same entries and counts; verify passes."""
    before = json.loads((copy / MANIFEST).read_text())
    summary = build(load_spec(SMOKE), copy, workers=1, report=False, levels=[1])
    assert summary.shards_run == 0
    after = json.loads((copy / MANIFEST).read_text())
    assert after["files"] == before["files"]
    assert after["counts"] == before["counts"] and after["totals"] == before["totals"]
    assert verify(copy) == []


def test_a_level_rerun_refuses_a_damaged_level_it_does_not_rebuild(copy: Path):
    """A level-3 file damaged, then ``--level 1``: refused in one line naming the file (the
    manifest would otherwise vouch for it or shrink); the manifest and every file stay."""
    spec = load_spec(SMOKE)
    shard = next(s for s in plan_shards(spec) if s.level == 3)
    steps = shard.files(copy)["steps"]
    steps.write_bytes(steps.read_bytes()[:-10])
    ours = (BUILD_FILE, "build.lock")  # the marker and the lock: rewritten as they were
    before = {k: v for k, v in _tree(copy).items() if k not in ours}
    with pytest.raises(BuildError, match=r"level 3.*--level 3") as err:
        build(spec, copy, workers=1, report=False, levels=[1])
    assert steps.relative_to(copy).as_posix() in str(err.value)
    assert {k: v for k, v in _tree(copy).items() if k not in ours} == before


def test_a_rerun_keeps_the_first_builds_timings(copy: Path):
    first = json.loads((copy / MANIFEST).read_text())
    build(load_spec(SMOKE), copy, workers=1, report=False)
    build(load_spec(SMOKE), copy, workers=1, report=False)
    doc = json.loads((copy / MANIFEST).read_text())
    assert doc["timings"] == first["timings"]
    reruns = doc["extra"]["reruns"][len(first["extra"].get("reruns", [])) :]
    assert len(reruns) == 2 and all(r["shards_run"] == 0 for r in reruns)
    assert all(r["timings"]["population"] >= 0 for r in reruns)


def test_sigkill_during_a_no_op_rerun_leaves_a_verified_dataset(copy: Path):
    """Kill no-op reruns at points spread over one's whole length (timed first): after each,
    the dataset still has its manifest and verifies."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "pemn_datagen.cli", "build", str(SMOKE), "--out", str(copy),
           "--workers", "1"]  # fmt: skip
    t0 = time.monotonic()
    subprocess.run(cmd, env=env, capture_output=True, check=True, timeout=300)
    whole = time.monotonic() - t0
    for frac in (0.5, 0.7, 0.85, 0.95):
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + frac * whole
        # at that point of the run, or at once when the manifest is missing (a build that
        # removed it first would be killed inside that window)
        while time.monotonic() < deadline and (copy / MANIFEST).is_file():
            time.sleep(0.002)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert verify(copy) == [], frac


def test_a_damaged_checkpoint_is_one_line_and_nothing_is_deleted(copy: Path):
    """A damaged training curve or checkpoint that the manifest vouched for: the rerun stops
    with one line naming the file; the manifest and every shard stay."""
    job = next(p for p in (copy / "population" / "level=1").iterdir() if p.name.startswith("ippo"))
    (job / "curve.parquet").write_bytes(b"not parquet any more")
    before = {p: sha256_file(copy / p) for p in data_hashes(copy)}
    line = _one_error_line(_cli("build", str(SMOKE), "--out", str(copy), "--workers", "1"))
    assert "curve.parquet" in line and str(job) in line
    assert (copy / MANIFEST).is_file()
    assert {p: sha256_file(copy / p) for p in before} == before


def test_a_checkpoint_that_cannot_be_loaded_names_the_file(copy: Path):
    """A shard to rebuild whose policy was replaced by one that is no state dict (the job's
    record, the manifest and its entries edited to match, so only loading can tell): one
    line, exit 1."""
    import torch

    spec = load_spec(SMOKE)
    shard = next(s for s in plan_shards(spec) if s.algo == "mappo" and s.mcap)
    job = next(p for p in (copy / "population" / f"level={shard.level}").iterdir()
               if p.name.startswith("mappo"))  # fmt: skip
    torch.save([1, 2, 3], job / "policy.pt")
    meta = json.loads((job / "job.json").read_text())
    meta["files"]["policy.pt"] = {
        "bytes": (job / "policy.pt").stat().st_size,
        "sha256": sha256_file(job / "policy.pt"),
    }
    (job / "job.json").write_text(json.dumps(meta))
    doc = json.loads((copy / MANIFEST).read_text())
    for e in doc["files"]:
        if e["path"] in {(job / n).relative_to(copy).as_posix() for n in ("policy.pt", "job.json")}:
            p = copy / e["path"]
            e["bytes"], e["sha256"] = p.stat().st_size, sha256_file(p)
    (copy / MANIFEST).write_text(json.dumps(doc))
    shard.files(copy)["mcap"].unlink()
    line = _one_error_line(_cli("build", str(SMOKE), "--out", str(copy), "--workers", "1"))
    assert "policy.pt" in line and "not a state dict" in line
    assert (copy / MANIFEST).is_file()


def _flip_a_bit(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


def _lose_the_manifest(root: Path, how: str) -> None:
    """No manifest to trust: removed, or its spec_hash edited (another spec's)."""
    if how == "removed":
        (root / MANIFEST).unlink()
        return
    doc = json.loads((root / MANIFEST).read_text())
    doc["spec_hash"] = "0" * 16
    (root / MANIFEST).write_text(json.dumps(doc))


@pytest.mark.parametrize("how", ["removed", "spec_hash edited"])
def test_a_damaged_checkpoint_is_not_re_blessed_without_a_manifest(copy: Path, how: str):
    """One bit flipped in a policy.pt, then no manifest to trust: the build checks the file
    against its job's own record (job.json) and refuses it, naming it; no new manifest
    vouches for it."""
    job = next(p for p in (copy / "population" / "level=1").iterdir() if p.name.startswith("ippo"))
    _flip_a_bit(job / "policy.pt")
    _lose_the_manifest(copy, how)
    with pytest.raises(BuildError, match=r"ippo-[0-9a-f]+/policy\.pt: altered.*job\.json"):
        build(load_spec(SMOKE), copy, workers=1, report=False)
    assert verify(copy) != []


def test_a_checkpoint_is_loaded_only_as_its_job_recorded_it(built: Path, tmp_path: Path):
    """load_policy (a parent's policy for a fine-tune, a shard's policy) checks policy.pt
    against job.json first: a flipped bit that torch would load is refused, naming it."""
    from pemn_datagen.rl.checkpoints import CheckpointError, load_policy

    src = next(
        p for p in (built / "population" / "level=1").iterdir() if p.name.startswith("pemn-base")
    )
    job = tmp_path / src.name
    shutil.copytree(src, job)
    load_policy(job)
    _flip_a_bit(job / "policy.pt")
    with pytest.raises(CheckpointError, match=r"policy\.pt: altered.*job\.json"):
        load_policy(job)


@pytest.mark.parametrize("how", ["kept", "removed", "spec_hash edited"])
def test_a_file_planted_in_a_job_is_refused(copy: Path, how: str):
    """A pickle planted in a job directory is no file of the job (its job.json does not list
    it): refused with the file named, whether or not a manifest can be trusted."""
    job = next(
        p for p in (copy / "population" / "level=3").iterdir() if p.name.startswith("pemn-base")
    )
    (job / "extra.pt").write_bytes(b"\x80\x04cos\nsystem\n")
    if how != "kept":
        _lose_the_manifest(copy, how)
    with pytest.raises(BuildError, match=r"extra\.pt: not a file of the job"):
        build(load_spec(SMOKE), copy, workers=1, report=False)


def test_a_job_without_file_records_needs_the_manifest(copy: Path):
    """A job.json that records no file hashes (written by an earlier version) is reused
    while the manifest vouches for its files; without the manifest it is refused, naming
    the job and how to retrain it."""
    meta = next((copy / "population" / "level=1").glob("mappo-*/job.json"))
    doc = json.loads(meta.read_text())
    doc.pop("files", None)
    meta.write_text(json.dumps(doc))
    entry = next(e for e in json.loads((copy / MANIFEST).read_text())["files"]
                 if e["path"] == meta.relative_to(copy).as_posix())  # fmt: skip
    entry |= {"bytes": meta.stat().st_size, "sha256": sha256_file(meta)}
    doc = json.loads((copy / MANIFEST).read_text())
    doc["files"] = [entry if e["path"] == entry["path"] else e for e in doc["files"]]
    (copy / MANIFEST).write_text(json.dumps(doc))
    assert build(load_spec(SMOKE), copy, workers=1, report=False).shards_run == 0
    (copy / MANIFEST).unlink()
    with pytest.raises(BuildError, match=r"mappo-[0-9a-f]+/[a-z]+\.[a-z]+: no record of its bytes"):
        build(load_spec(SMOKE), copy, workers=1, report=False)


# ------------------------------------------------------------------ readers name the file
def _corrupt_the_footer(path: Path) -> None:
    """Zero the Parquet footer (the schema and column metadata every reader reads), keeping
    the closing magic bytes: the file still looks like Parquet."""
    data = bytearray(path.read_bytes())
    data[-300:-4] = bytes(296)
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("command, table", [("report", "agents"), ("diversity", "steps")])
def test_a_corrupt_table_file_is_one_line_naming_it(copy: Path, command: str, table: str):
    """report over a corrupt agents file, diversity over a corrupt steps file (polars raised
    a ComputeError with no file name): one line naming the file, exit 1; the file's
    checksum names it first, and where the manifest lists the corrupt bytes themselves, the
    read does."""
    import json

    from pemn_datagen.io import sha256_file

    shard = next(s for s in plan_shards(load_spec(SMOKE)) if s.algo == "pemn")
    bad = shard.files(copy)[table]
    _corrupt_the_footer(bad)
    line = _one_error_line(_cli(command, str(copy)))
    assert str(bad) in line and "altered" in line
    path = copy / "manifest.json"
    doc = json.loads(path.read_text())
    rel = bad.relative_to(copy).as_posix()
    for e in doc["files"]:
        if e["path"] == rel:
            e["sha256"], e["bytes"] = sha256_file(bad), bad.stat().st_size
    path.write_text(json.dumps(doc))
    line = _one_error_line(_cli(command, str(copy)))
    assert str(bad) in line and "unreadable Parquet" in line


def test_the_loaders_name_a_malformed_manifest_entry(copy: Path):
    """A manifest entry with "bytes": "abc": the loaders stop with DatasetError naming the
    file and the field (a TypeError from comparing sizes before)."""
    from pemn_datagen.data import TrajectoryWindows
    from pemn_datagen.data.manifest import DatasetError

    doc = json.loads((copy / MANIFEST).read_text())
    entry = next(e for e in doc["files"] if e["path"].startswith("steps/"))
    entry["bytes"] = "abc"
    (copy / MANIFEST).write_text(json.dumps(doc))
    with pytest.raises(DatasetError, match=r"'bytes' is 'abc'") as err:
        TrajectoryWindows(copy, history=10, future=30)
    assert entry["path"] in str(err.value)


def test_a_full_disk_while_rolling_out_names_the_file(copy: Path, monkeypatch):
    """A writer's OSError without a file name ("No space left on device" from the Parquet
    writer) reaches the command naming the file it was writing; the shard's files stay
    unfinished (no file of it looks finished)."""
    import errno

    from pemn_datagen.data import tables
    from pemn_datagen.pipeline.build import run_shard

    def full(table, tmp, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(tables.pq, "write_table", full)
    spec = load_spec(SMOKE)
    shard = plan_shards(spec)[0]
    for f in shard.files(copy).values():
        f.unlink()
    with pytest.raises(OSError, match="No space left") as err:
        run_shard(spec.model_dump(mode="json"), str(copy), shard)
    tables_of = {str(f) for t, f in shard.files(copy).items() if t != "mcap"}
    assert err.value.filename in tables_of
    assert not any(f.exists() for f in shard.files(copy).values())


def test_a_full_disk_while_saving_a_checkpoint_names_it(tmp_path: Path, monkeypatch):
    """torch reports a full disk as a RuntimeError of its zip writer ("unexpected pos 64 vs
    0", seen on a full tmpfs): raised as an OSError naming the checkpoint, and no temp file
    is left."""
    from pemn_datagen.rl import checkpoints

    def full(obj, f, *args, **kwargs):
        Path(f).write_bytes(b"PK")  # what torch leaves before it fails
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64 vs 0")

    monkeypatch.setattr(checkpoints.torch, "save", full)
    policy = checkpoints.Policy("ippo", 8, 2, [4], False, 0.0)
    path = tmp_path / "policy.pt"
    with pytest.raises(OSError, match="cannot write the checkpoint") as err:
        checkpoints.save_policy(policy, path)
    assert err.value.filename == str(path)
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ one build at a time
def test_a_second_concurrent_build_is_refused_at_once(copy: Path):
    before = data_hashes(copy)
    with locked(copy):
        t0 = time.monotonic()
        line = _one_error_line(_cli("build", str(SMOKE), "--out", str(copy)))
        assert "another build" in line and time.monotonic() - t0 < 60
        with pytest.raises(BuildError, match="another build"):
            build(load_spec(SMOKE), copy, workers=1)
    assert data_hashes(copy) == before
    assert build(load_spec(SMOKE), copy, workers=1, report=False).shards_run == 0


# ------------------------------------------------------------------ verify
def test_verify_sees_every_unlisted_file_and_every_edit(copy: Path, tmp_path: Path):
    job = next(p for p in (copy / "population" / "level=1").iterdir() if (p / "job.json").is_file())
    (job / "extra.pt").write_bytes(b"x")
    (copy / "README.txt").write_text("who put this here")
    (copy / "steps" / "level-1" / "notes.txt").write_text("n")
    other_job = copy / "population" / "level=1" / "ippo-0123456789abcdef"
    other_job.mkdir()
    (other_job / "job.json").write_text("{}")
    notes: list[str] = []
    problems = verify(copy, notes)
    assert problems == [
        "README.txt: not listed in manifest.json",
        f"{(job / 'extra.pt').relative_to(copy).as_posix()}: not listed in manifest.json",
        "steps/level-1/notes.txt: not listed in manifest.json",
    ]
    assert notes == [
        "population/level=1/ippo-0123456789abcdef: a population job not part of this dataset "
        "(1 files)"
    ]
    for p in (job / "extra.pt", copy / "README.txt", copy / "steps" / "level-1" / "notes.txt"):
        p.unlink()
    good = (copy / MANIFEST).read_text()

    def edited(change) -> list[str]:
        doc = json.loads(good)
        change(doc)
        (copy / MANIFEST).write_text(json.dumps(doc))
        return verify(copy)

    outside = tmp_path / "outside.txt"
    outside.write_text("secret")
    entry = {"path": "../outside.txt", "bytes": 6, "sha256": sha256_file(outside)}
    assert edited(lambda d: d["files"].append(entry)) == [
        "manifest.json: file entry '../outside.txt' is not a path inside the dataset"
    ]
    assert edited(lambda d: d["spec"].update(name="renamed")) == [
        "manifest.json: edited: its spec does not match its spec_hash"
    ]
    assert edited(lambda d: d.update(spec_hash="0" * 16)) == [
        "manifest.json: edited: its spec does not match its spec_hash"
    ]
    (msg,) = edited(lambda d: d["counts"].update(episodes=d["counts"]["episodes"] + 1))
    assert msg.startswith("manifest.json: edited: counts.episodes is")
    (msg,) = edited(lambda d: d["counts"]["outcomes"].update(goal=10**6))
    assert msg.startswith("manifest.json: edited: counts.outcomes is")
    assert edited(lambda d: d["totals"].update(bytes=1)) == [
        "manifest.json: edited: its totals do not match its file entries"
    ]
    (copy / MANIFEST).write_text(good)
    assert verify(copy) == []


def test_verify_cli_prints_notes_and_problems(copy: Path):
    (copy / "stray.bin").write_bytes(b"x")
    r = _cli("verify", str(copy))
    assert r.returncode == 1 and "stray.bin: not listed in manifest.json" in r.stderr
    (copy / "stray.bin").unlink()
    r = _cli("verify", str(copy))
    assert r.returncode == 0 and r.stdout.strip().endswith(": ok"), r.stderr


def test_the_dataset_spec_that_ego_and_replay_trust_is_checked(copy: Path):
    from pemn_datagen.data.logs import dataset_spec
    from pemn_datagen.sim.replay import ReplayError

    assert dataset_spec(copy).spec_hash() == load_spec(SMOKE).spec_hash()
    doc = json.loads((copy / MANIFEST).read_text())
    doc["spec"]["levels"] = doc["spec"]["levels"][:1]
    (copy / MANIFEST).write_text(json.dumps(doc))
    with pytest.raises(ReplayError, match="edited: its spec does not match its spec_hash"):
        dataset_spec(copy)
    (copy / MANIFEST).write_text("[]")
    with pytest.raises(ReplayError, match="not an object"):
        dataset_spec(copy)
