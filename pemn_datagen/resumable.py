"""A directory that a command fills over several runs, resuming where a killed run stopped:
``build`` (a dataset) and ``export`` (a dataset in another format) both write one.

It has three parts, all here:

- a **marker**, a JSON file written before anything else, that says whose the directory
  is and what it is being filled with (a rerun asking for something else is refused by
  the command that owns it);
- **records**, ``shards/level=<L>/<stem>.json``, one per unit of work (a shard), saying
  which of its files are in place, so that a rerun skips a finished unit;
- the **temp files** of interrupted atomic writes (:mod:`.io`), found by their exact names
  and removed before a run goes on.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

from .io import TEMP_MARK, atomic_write_text, is_temp
from .layout import RECORDS, level_of_state_folder, state_level

__all__ = ["ResumableDir", "read_json"]


def read_json(path: Path) -> object:
    """The JSON document of ``path``; None when it is missing or unreadable."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return None


class ResumableDir:
    """The resumable directory ``root`` whose marker is the file ``marker`` in it."""

    def __init__(self, root: str | os.PathLike[str], marker: str):
        self.root = Path(root)
        self.marker = self.root / marker

    # --------------------------------------------------------------------- marker
    def read_marker(self) -> object:
        """The marker's document (None: no marker, or an unreadable one)."""
        return read_json(self.marker)

    def write_marker(self, doc: dict, indent: int | None = None) -> None:
        text = json.dumps(doc, indent=indent, sort_keys=indent is not None)
        atomic_write_text(self.marker, text + "\n")

    # -------------------------------------------------------------------- records
    def record(self, level: int, stem: str) -> Path:
        """Where the record of the unit ``stem`` of ``level`` lives."""
        return self.root / RECORDS / state_level(level) / f"{stem}.json"

    def records(self) -> list[Path]:
        """Every record in the directory (``shards/level=<L>/*.json``), sorted."""
        top = self.root / RECORDS
        if not top.is_dir():
            return []
        return sorted(
            p
            for d in top.iterdir()
            if d.is_dir() and level_of_state_folder(d.name) is not None
            for p in d.glob("*.json")
            if p.is_file() and not is_temp(p)
        )

    @staticmethod
    def write_record(path: Path, text: str, durable: bool = False) -> None:
        """Write a record's JSON ``text`` whole or not at all (``durable``: fsynced, for a
        record that other files' trust rests on; else a record lost to a crash only redoes
        its unit)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, text, durable=durable)

    # ----------------------------------------------------------------- temp files
    def temp_files(
        self, dirs: Sequence[str] | None = None, root_files: Sequence[str] | None = None
    ) -> list[Path]:
        """Files and folders left by interrupted atomic writes: anywhere under the folders
        ``dirs`` of the root (None: the whole directory) and, at the root, those of the
        files ``root_files`` (None: any). A temp folder is listed, not what is inside it."""
        found: list[Path] = []
        tops = None if dirs is None else set(dirs)
        for dirpath, dirnames, filenames in os.walk(self.root):
            d = Path(dirpath)
            at_root = d == self.root
            names = filenames + dirnames if (tops is None or not at_root) else filenames
            if at_root and root_files is not None:
                names = [n for n in names if n.split(TEMP_MARK)[0] in root_files]
            found += [d / n for n in names if is_temp(Path(n))]
            dirnames[:] = [
                n for n in dirnames if not is_temp(Path(n)) and (not at_root or tops is None
                                                                 or n in tops)
            ]  # fmt: skip
        return sorted(found)

    def remove_temps(self, dirs: Sequence[str] | None = None) -> int:
        """Remove :meth:`temp_files`; returns how many."""
        found = self.temp_files(dirs)
        for p in found:
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
        return len(found)
