"""A build's output directory: whose it is, what in it is ours, and one build at a time.

A directory is a pemn-datagen output directory when its build marker (``build.json``,
written before anything else) or its manifest says so. ``build`` and ``train`` write only
into an absent or empty directory or into one of those; anything else is refused with the
path named. Replacing a dataset of another spec (``--overwrite``) removes only the files
that the previous dataset lists as its own: its manifest's entries, its shard records'
files, the report's own files, its card and its temp files; a user's file anywhere survives.
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from ..data.manifest import safe_relpath
from ..layout import (
    BUILD_FILE,
    CARD,
    DATA_DIRS,
    LOCK_FILE,
    MANIFEST,
    POPULATION,
    RECORDS,
    REPORT,
    Layout,
    level_of_state_folder,
)
from ..resumable import ResumableDir, read_json

TOOL = "pemn-datagen"
_RECORD_NAME = re.compile(r"^part-[A-Za-z0-9_.-]+\.json$")


class BuildError(Exception):
    """A build that cannot go on, with a message naming the path at fault."""


@dataclass(frozen=True)
class Owner:
    """What an output directory holds: ``spec_hash`` of the dataset it holds or is being
    built for (None: only a trained population), and which file said so."""

    spec_hash: str | None
    source: str


def build_dir(root: Path) -> ResumableDir:
    """The build's resumable directory: marker ``build.json``, records under ``shards/``."""
    return ResumableDir(root, BUILD_FILE)


def _marker_hash(doc: object) -> tuple[bool, str | None]:
    """(is ours, spec hash) of a build marker: ``{"tool": "pemn-datagen", "spec_hash":
    ...}``, or the bare ``{"spec_hash": "<hex>"}`` of earlier versions."""
    if not isinstance(doc, dict):
        return False, None
    h = doc.get("spec_hash")
    if doc.get("tool") == TOOL and (h is None or isinstance(h, str)):
        return True, h
    if set(doc) == {"spec_hash"} and isinstance(h, str) and re.fullmatch(r"[0-9a-f]{16}", h):
        return True, h
    return False, None


def _manifest_hash(doc: object) -> tuple[bool, str | None]:
    if (
        isinstance(doc, dict)
        and str(doc.get("created_by", "")).startswith(TOOL)
        and isinstance(doc.get("files"), list)
        and isinstance(doc.get("spec_hash"), str)
    ):
        return True, doc["spec_hash"]
    return False, None


def _only_population(root: Path, entries: list[str]) -> bool:
    """A directory ``train`` wrote before it left a marker: ``population/level=<L>/...``."""
    top = Layout(root).population()
    if entries != [POPULATION] or not top.is_dir():
        return False
    return all(p.is_dir() and level_of_state_folder(p.name) is not None for p in top.iterdir())


def owner(root: Path) -> Owner | None:
    """None for an absent or empty directory; the :class:`Owner` of one of ours; else
    :class:`BuildError` naming the directory and what is in it."""
    if not root.exists():
        return None
    if not root.is_dir():
        raise BuildError(f"{root}: exists and is not a directory")
    entries = sorted(p.name for p in root.iterdir() if p.name != LOCK_FILE)
    if not entries:
        return None
    ours, h = _marker_hash(build_dir(root).read_marker())
    if ours:
        return Owner(h, BUILD_FILE)
    ours, h = _manifest_hash(read_json(Layout(root).manifest))
    if ours:
        return Owner(h, MANIFEST)
    if _only_population(root, entries):
        return Owner(None, POPULATION)
    shown = ", ".join(entries[:5]) + (", ..." if len(entries) > 5 else "")
    why = (
        f"its {MANIFEST} is not a pemn-datagen manifest"
        if MANIFEST in entries
        else "it is not empty and holds no pemn-datagen dataset"
    )
    raise BuildError(
        f"{root}: {why} (it holds {shown}); nothing was written. Choose an empty or new "
        "--out directory"
    )


def write_marker(root: Path, spec_hash: str | None) -> None:
    """Say in ``root`` that it is ours, being built for ``spec_hash`` (None: ``train``)."""
    from ..data.manifest import package_version

    build_dir(root).write_marker({"tool": TOOL, "version": package_version(),
                                  "spec_hash": spec_hash})  # fmt: skip


@contextlib.contextmanager
def locked(root: Path) -> Iterator[None]:
    """Hold an advisory lock on ``root`` (``build.lock``, ``flock``) for the block; a
    second build or train of the same directory is refused at once."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no advisory locks
        yield
        return
    path = Layout(root).lock
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            raise BuildError(
                f"{root}: another build is writing this directory (pid {pid}); wait for it "
                "to finish or choose another --out"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # closing releases the lock; the file stays (removing it would race)


def claim(root: Path, spec_hash: str | None, overwrite: bool) -> Owner | None:
    """Check ``root`` before a build for ``spec_hash`` (None: ``train``, which may share a
    directory with any spec): refuse a foreign directory, or a dataset of another spec
    unless ``overwrite``, in which case that dataset's own files are removed. Call it with
    the lock held. Returns the previous owner (None: the directory was new or empty)."""
    prev = owner(root)
    if prev is None or spec_hash is None or prev.spec_hash in (None, spec_hash):
        return prev
    if not overwrite:
        raise BuildError(
            f"{root}: holds a dataset of another spec (hash {prev.spec_hash}, this spec "
            f"{spec_hash}); choose another --out or pass --overwrite"
        )
    remove_dataset(root)
    return prev


def own_files(root: Path) -> list[Path]:
    """Every file that the dataset in ``root`` lists as its own, but the population's
    (jobs are keyed by what produced them and stay reusable): the manifest's entries, the
    files of every shard record (written before a shard's files), the records, the
    report's files, the dataset card (a ``README.md`` this package wrote) and the temp
    files of interrupted writes."""
    from .card import card_files
    from .report import report_files

    rels: set[str] = set()
    out = Layout(root)
    doc = read_json(out.manifest)
    if _manifest_hash(doc)[0]:
        rels |= {e.get("path") for e in doc["files"] if isinstance(e, dict)}  # type: ignore[index]
    for rec in build_dir(root).records():
        if not _RECORD_NAME.match(rec.name):
            continue
        rels.add(rec.relative_to(root).as_posix())
        doc = read_json(rec)
        if isinstance(doc, dict) and isinstance(doc.get("files"), list):
            rels |= {e.get("path") for e in doc["files"] if isinstance(e, dict)}
    files = []
    for rel in rels:
        rel = safe_relpath(rel)
        if rel is None or rel.split("/")[0] not in (*DATA_DIRS, RECORDS):
            continue  # never a path outside the data folders, whatever a file says
        files.append(root / rel)
    files += report_files(out.report) + card_files(root) + temp_files(root)
    return sorted(set(files))


def temp_files(root: Path) -> list[Path]:
    """The files that interrupted atomic writes left in the dataset's folders and beside the
    files it writes at its root (the exact names ``io.temp_path`` makes); the population's
    temp job directories are apart."""
    found = build_dir(root).temp_files((*DATA_DIRS, RECORDS, REPORT), (MANIFEST, BUILD_FILE, CARD))
    return [p for p in found if p.is_file()]


def remove_dataset(root: Path) -> None:
    """Remove the dataset's own files (:func:`own_files`), then the manifest and the marker,
    then the folders left empty; anything else in ``root`` stays."""
    for p in own_files(root):
        if p.is_file() and not p.is_symlink():
            p.unlink()
    Layout(root).manifest.unlink(missing_ok=True)
    Layout(root).marker.unlink(missing_ok=True)
    for d in (*DATA_DIRS, RECORDS, REPORT):
        top = root / d
        if not top.is_dir():
            continue
        for sub in sorted((p for p in top.rglob("*") if p.is_dir()), reverse=True):
            with contextlib.suppress(OSError):
                sub.rmdir()  # only when empty
        with contextlib.suppress(OSError):
            top.rmdir()
