"""An export's directory: its marker (``export.json``: what it is an export of), the
per-shard records that let a rerun skip finished work, and temp leftovers.

The marker is written before any scenario; a rerun into the same directory must ask for
the same export (format, options, filter, source dataset) and resumes it. A shard's record
(``shards/level=<L>/<stem>.json``) lists the scenarios written from it, their files' sizes,
their sidecar rows and index summaries; it is written once all of them are in place. The
directory is a :class:`..resumable.ResumableDir`, as a build's is.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..resumable import ResumableDir, read_json
from .base import ExportError

MARKER = "export.json"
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
        old = read_json(path)
        if not isinstance(old, dict):
            raise ExportError(f"{path}: unreadable, or not a JSON object; remove the directory")
        for k, label in KEY_FIELDS.items():
            if old.get(k) != marker[k]:
                raise ExportError(
                    f"{out}: holds an export of another {label} ({json.dumps(old.get(k))}, "
                    f"asked {json.dumps(marker[k])}); give another --out or remove it"
                )
    out.mkdir(parents=True, exist_ok=True)
    write_marker(out, {**(old or {}), **marker, "state": "running"})
    return old


def export_dir(out: Path) -> ResumableDir:
    """The export's resumable directory: marker ``export.json``, records under ``shards/``."""
    return ResumableDir(out, MARKER)


def write_marker(out: Path, doc: dict) -> None:
    export_dir(out).write_marker(doc, indent=2)


def remove_temps(out: Path) -> int:
    """Remove what interrupted atomic writes left under ``out``; returns how many."""
    return export_dir(out).remove_temps()


def record_path(out: Path, level: int, stem: str) -> Path:
    return export_dir(out).record(level, stem)


def read_record(path: Path) -> list[dict] | None:
    """The scenario entries of a shard record (None: no record, or an unreadable one,
    which the shard's rerun replaces)."""
    doc = read_json(path)
    entries = doc.get("scenarios") if isinstance(doc, dict) else None
    return entries if isinstance(entries, list) else None


def write_record(path: Path, entries: list[dict]) -> None:
    ResumableDir.write_record(path, json.dumps({"scenarios": entries}, separators=(",", ":")))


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
