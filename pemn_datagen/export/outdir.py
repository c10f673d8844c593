"""An export's directory: its marker (``export.json``: what it is an export of), the
per-shard records that let a rerun skip finished work, and temp leftovers.

The marker is written before any scenario; a rerun into the same directory must ask for
the same export (format, options, filter, source dataset) and resumes it. A shard's record
(``shards/level-<L>/<stem>.json``) lists the scenarios written from it, their files' sizes,
their sidecar rows and index summaries; it is written once all of them are in place.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from ..io import atomic_write_text, is_temp
from .base import ExportError

MARKER = "export.json"
RECORDS = "shards"
#: the marker's fields that a resumed export must match, and what they are
KEY_FIELDS = {"format": "format", "options": "window or options", "where": "--where filter",
              "source": "dataset (other contents)"}  # fmt: skip


def claim(out: Path, marker: dict) -> dict | None:
    """Make ``out`` an export directory for ``marker`` (created if missing); returns the
    marker found there from an earlier run (None for a new export). Raises
    :class:`ExportError` for a directory that is not an export, or an export of another
    kind."""
    if out.exists() and not out.is_dir():
        raise ExportError(f"{out}: exists and is not a directory")
    path = out / MARKER
    if out.is_dir() and not path.is_file():
        if any(out.iterdir()):
            raise ExportError(f"{out}: not empty and not an export (no {MARKER}); "
                              "give a new or empty directory")  # fmt: skip
    old = None
    if path.is_file():
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(old, dict):
                raise TypeError("not an object")
        except (OSError, ValueError, RecursionError, TypeError) as exc:
            raise ExportError(f"{path}: unreadable ({exc}); remove the directory") from None
        for k, label in KEY_FIELDS.items():
            if old.get(k) != marker[k]:
                raise ExportError(
                    f"{out}: holds an export of another {label} ({json.dumps(old.get(k))}, "
                    f"asked {json.dumps(marker[k])}); give another --out or remove it"
                )
    out.mkdir(parents=True, exist_ok=True)
    write_marker(out, {**(old or {}), **marker, "state": "running"})
    return old


def write_marker(out: Path, doc: dict) -> None:
    atomic_write_text(out / MARKER, json.dumps(doc, indent=2, sort_keys=True) + "\n")


def remove_temps(out: Path) -> int:
    """Remove what interrupted atomic writes left under ``out``; returns how many."""
    n = 0
    for dirpath, dirnames, filenames in os.walk(out):
        d = Path(dirpath)
        for name in [*filenames, *dirnames]:
            if is_temp(Path(name)):
                p = d / name
                shutil.rmtree(p) if p.is_dir() else p.unlink()
                n += 1
        dirnames[:] = [x for x in dirnames if not is_temp(Path(x))]
    return n


def record_path(out: Path, level: int, stem: str) -> Path:
    return out / RECORDS / f"level-{level}" / f"{stem}.json"


def read_record(path: Path) -> list[dict] | None:
    """The scenario entries of a shard record (None: no record, or an unreadable one,
    which the shard's rerun replaces)."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        entries = doc["scenarios"]
        return entries if isinstance(entries, list) else None
    except (OSError, ValueError, RecursionError, KeyError, TypeError):
        return None


def write_record(path: Path, entries: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps({"scenarios": entries}, separators=(",", ":")),
                      durable=False)  # fmt: skip


def files_of(dest: Path, out: Path) -> dict[str, int]:
    """Relative path -> bytes of a written scenario (a file, or the files of a folder)."""
    paths = sorted(dest.iterdir()) if dest.is_dir() else [dest]
    return {p.relative_to(out).as_posix(): p.stat().st_size for p in paths}


def intact(out: Path, entry: dict) -> bool:
    """Whether every file of a recorded scenario is there with its recorded size."""
    try:
        return all((out / rel).stat().st_size == size for rel, size in entry["files"].items())
    except (OSError, KeyError, AttributeError, TypeError):
        return False
