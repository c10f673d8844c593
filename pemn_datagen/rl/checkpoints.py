"""A finished job's directory and its policy: ``policy.pt`` (a state dict, loaded with
``weights_only=True``), ``curve.parquet`` (one row per PPO iteration) and ``job.json``
(written last: a job with it is finished and is skipped on a rerun), written atomically.

``job.json``'s ``files`` records the size and sha256 of every file written before it (a
clone's ``bc.json`` likewise): a checkpoint is loaded only while it still holds those bytes,
and a build without a manifest to trust checks a reused job's files against it."""

from __future__ import annotations

import errno
import json
import pickle
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import torch

from ..io import atomic_dir, atomic_output, sha256_file
from .ppo import Policy


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded; the message names the file and why."""


RECORD_KEY = "files"  # of job.json and bc.json: {file name: {"bytes", "sha256"}}


def file_record(path: Path) -> dict:
    """What a job's record says of one of its files: its size and sha256."""
    return {"bytes": path.stat().st_size, "sha256": sha256_file(path)}


def read_record(record_file: Path) -> dict[str, dict] | None:
    """The ``files`` record of a job's ``job.json`` or a clone's ``bc.json``; None when the
    file records no hashes (written by an earlier version) or cannot be read."""
    try:
        files = json.loads(record_file.read_text(encoding="utf-8")).get(RECORD_KEY)
    except (OSError, ValueError, RecursionError, AttributeError):
        return None
    if not isinstance(files, dict) or not all(isinstance(v, dict) for v in files.values()):
        return None
    return files


def check_recorded(path: Path, record_file: Path) -> None:
    """:class:`CheckpointError` naming ``path`` when the record beside it (``record_file``)
    lists it with other bytes, or lists other files but not it; a record without hashes
    checks nothing."""
    files = read_record(record_file)
    if files is None:
        return
    want = files.get(path.name)
    if want is None:
        raise CheckpointError(
            f"{path}: not a file of the job ({record_file.name} does not list it)"
        )
    if file_record(path) != {"bytes": want.get("bytes"), "sha256": want.get("sha256")}:
        raise CheckpointError(
            f"{path}: altered: its size or sha256 differs from {record_file.name} (damaged or "
            "replaced); remove its directory to retrain it"
        )


def save_state(state: dict, tmp: Path, path: Path) -> None:
    """``torch.save`` of a state dict to ``tmp`` (the temp file of ``path``). torch reports a
    failed write, a full disk among them, as a RuntimeError of its zip writer: raised as an
    OSError naming ``path`` and the space left on its disk."""
    try:
        torch.save(state, tmp)
    except RuntimeError as err:
        free = shutil.disk_usage(tmp.parent).free
        why = " ".join(str(err).split())[:200] or type(err).__name__
        code = errno.ENOSPC if free < _LOW_SPACE else errno.EIO
        msg = f"cannot write the checkpoint ({why}); {free:,} bytes free on its disk"
        raise OSError(code, msg, str(path)) from None


_LOW_SPACE = 2**20  # bytes free under which a failed write is taken for a full disk


def save_policy(policy: Policy, path: Path) -> None:
    with atomic_output(path, durable=False) as tmp:
        save_state(policy.state_dict(), tmp, path)


def load_state(path: Path) -> dict:
    """A checkpoint's state dict, loaded safely (plain tensors only, ``weights_only``);
    :class:`CheckpointError` naming the file when it cannot be."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:  # what the safe loader refuses: objects beyond tensors
        raise CheckpointError(
            f"{path}: not a pemn-datagen checkpoint: it holds objects other than tensors, "
            "which were refused unread; do not load it with weights_only=False"
        ) from None
    except Exception as err:  # torch raises many kinds for a damaged or foreign file
        why = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"{path}: cannot load the checkpoint ({why[:300]})") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: not a state dict (a {type(state).__name__})")
    return state


def load_policy(job_path: str | Path) -> Policy:
    """A finished job's policy (safe load: plain tensors only); :class:`CheckpointError`
    naming the file when its ``job.json`` or ``policy.pt`` cannot be read."""
    d = Path(job_path)
    meta_file = d / "job.json"
    if not meta_file.is_file():
        raise FileNotFoundError(f"{d}: no job.json: not a finished population job")
    try:
        meta = json.loads(meta_file.read_text())["policy"]
        pol = Policy(meta["algo"], meta["obs_dim"], meta["n_agents"], meta["hidden"],
                     meta["conditioned"], 0.0)  # fmt: skip
    except (OSError, ValueError, RecursionError, KeyError, TypeError) as err:
        raise CheckpointError(f"{meta_file}: unreadable job description ({err!r})") from None
    check_recorded(d / "policy.pt", meta_file)
    state = load_state(d / "policy.pt")
    try:
        pol.load_state_dict(state)
    except (RuntimeError, ValueError, TypeError) as err:
        why = str(err).strip().splitlines()[0]
        raise CheckpointError(f"{d / 'policy.pt'}: does not fit the policy ({why[:300]})") from None
    pol.eval()
    return pol


def write_job(final: Path, policy: Policy, rows: list[dict], meta: dict) -> Path:
    """A finished job's directory, written atomically: ``policy.pt``, ``curve.parquet`` and
    ``job.json`` (last, with the others' sizes and sha256) in a temp directory, then renamed
    to ``final``."""
    with atomic_dir(final) as tmp:
        save_policy(policy, tmp / "policy.pt")
        if rows:
            pq.write_table(pa.Table.from_pylist(rows), tmp / "curve.parquet", compression="zstd")
        files = {p.name: file_record(p) for p in sorted(tmp.iterdir()) if p.is_file()}
        (tmp / "job.json").write_text(json.dumps(meta | {RECORD_KEY: files}, indent=2))
    return final
