"""A finished job's directory and its policy: ``policy.pt`` (a state dict, loaded with
``weights_only=True``), ``curve.parquet`` (one row per PPO iteration) and ``job.json``
(written last: a job with it is finished and is skipped on a rerun), written atomically."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import torch

from ..io import atomic_dir, atomic_output
from .ppo import Policy


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded; the message names the file and why."""


def save_policy(policy: Policy, path: Path) -> None:
    with atomic_output(path, durable=False) as tmp:
        torch.save(policy.state_dict(), tmp)


def load_state(path: Path) -> dict:
    """A checkpoint's state dict, loaded safely (plain tensors only, ``weights_only``);
    :class:`CheckpointError` naming the file when it cannot be."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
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
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"{meta_file}: unreadable job description ({err!r})") from None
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
    ``job.json`` (last) in a temp directory, then renamed to ``final``."""
    with atomic_dir(final) as tmp:
        save_policy(policy, tmp / "policy.pt")
        if rows:
            pq.write_table(pa.Table.from_pylist(rows), tmp / "curve.parquet", compression="zstd")
        (tmp / "job.json").write_text(json.dumps(meta, indent=2))
    return final
