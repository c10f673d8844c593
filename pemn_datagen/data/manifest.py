"""Atomic writes, the dataset manifest and its verification.

Every data file is written to a temp name in its own directory (``<name>.tmp-<pid>-<hex>``)
and renamed into place, so a killed build never leaves a file that looks finished. The
manifest (``manifest.json``) is written last: it lists every file with its size, sha256
and row count, and :func:`verify` checks a dataset directory against it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import secrets
from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa

from .schema import SCHEMA_VERSION, DatasetError, check_parquet

__all__ = [
    "DATA_DIRS",
    "MANIFEST",
    "DatasetError",
    "atomic_output",
    "atomic_write_text",
    "file_entry",
    "is_temp",
    "sha256_file",
    "verify",
    "write_manifest",
]

MANIFEST = "manifest.json"
DATA_DIRS = ("steps", "agents", "episodes", "maps", "mcap")
DATA_SUFFIXES = (".parquet", ".mcap")
TEMP_MARK = ".tmp"  # temp files (ours: ``.tmp-<pid>-<hex>``; population: ``.tmp``)
_CHUNK = 1 << 20


def package_version() -> str:
    try:
        from importlib.metadata import version

        return version("pemn-datagen")
    except Exception:  # not installed (a source checkout on sys.path)
        return "0+unknown"


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def is_temp(path: Path) -> bool:
    """A file or directory left behind by an interrupted atomic write."""
    return TEMP_MARK in path.name


def _fsync_dir(d: Path) -> None:
    if os.name != "posix":
        return
    fd = os.open(d, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str], durable: bool = True) -> Iterator[Path]:
    """Yield a temp path beside ``path``; when the block succeeds, the temp file replaces
    ``path`` (fsynced first if ``durable``); when it raises, the temp file is removed."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}{TEMP_MARK}-{os.getpid()}-{secrets.token_hex(4)}")
    try:
        yield tmp
        if durable:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
        if durable:
            _fsync_dir(path.parent)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_output(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def _parquet_counts(path: Path) -> tuple[int, int | None]:
    """(rows, distinct episodes) of a Parquet file, from its footer and episode ids."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    pf = pq.ParquetFile(path)
    rows = pf.metadata.num_rows
    if "episode_id" not in pf.schema_arrow.names:
        return rows, None
    ids = pf.read(columns=["episode_id"]).column("episode_id")
    return rows, int(pc.count_distinct(ids).as_py())


def _mcap_messages(path: Path) -> int | None:
    """Message count from an MCAP file's summary section (None without one)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None or summary.statistics is None:
        return None
    return int(summary.statistics.message_count)


def file_entry(root: Path, path: Path) -> dict:
    """Manifest entry of one file: relative posix path, bytes, sha256, rows, episodes."""
    rel = path.resolve().relative_to(root.resolve()).as_posix()
    rows: int | None = None
    episodes: int | None = None
    if path.suffix == ".parquet":
        try:
            rows, episodes = _parquet_counts(path)
        except (OSError, ValueError, pa.ArrowException) as exc:
            raise DatasetError(path, f"unreadable Parquet file ({exc})") from exc
    elif path.suffix == ".mcap":
        with contextlib.suppress(Exception):
            rows = _mcap_messages(path)
    return {
        "path": rel,
        "bytes": path.stat().st_size,
        "sha256": sha256_file(path),
        "rows": rows,
        "episodes": episodes,
    }


def write_manifest(
    root: str | os.PathLike[str],
    spec_dict: dict,
    spec_hash: str,
    files: list[Path],
    counts: dict,
    timings: dict,
    extra: dict,
) -> Path:
    """Write ``root/manifest.json`` (atomically; call it after every data file is in
    place). ``files`` are paths under ``root``; returns the manifest path."""
    root = Path(root)
    entries = []
    for p in files:
        p = Path(p)
        p = p if p.is_absolute() else root / p
        try:
            entries.append(file_entry(root, p))
        except ValueError as exc:
            raise DatasetError(p, f"not under the dataset root {root}") from exc
    entries.sort(key=lambda e: e["path"])
    paths = [e["path"] for e in entries]
    if len(set(paths)) != len(paths):
        raise DatasetError(root, "write_manifest: a file is listed twice")
    by_kind: dict[str, dict[str, int]] = {}
    for e in entries:
        k = by_kind.setdefault(e["path"].split("/")[0], {"files": 0, "bytes": 0, "rows": 0})
        k["files"] += 1
        k["bytes"] += e["bytes"]
        k["rows"] += e["rows"] or 0
    version = package_version()
    doc = {
        "schema_version": SCHEMA_VERSION,
        "package_version": version,
        "created_by": f"pemn-datagen {version}",
        "spec": spec_dict,
        "spec_hash": spec_hash,
        "files": entries,
        "counts": counts,
        "totals": {
            "files": len(entries),
            "bytes": sum(e["bytes"] for e in entries),
            "by_kind": by_kind,
        },
        "timings": timings,
        "extra": extra,
    }
    out = root / MANIFEST
    atomic_write_text(out, json.dumps(doc, sort_keys=True, indent=2, allow_nan=False) + "\n")
    return out


def _check_entry(root: Path, e: dict) -> list[str]:
    rel = e.get("path")
    if not isinstance(rel, str):
        return [f"{MANIFEST}: file entry without a path: {e!r}"]
    p = root / rel
    if not p.is_file():
        return [f"{rel}: missing (listed in {MANIFEST})"]
    size = p.stat().st_size
    if size != e.get("bytes"):
        how = "truncated" if size < (e.get("bytes") or 0) else "grown"
        return [f"{rel}: {how}: {size} bytes, manifest says {e.get('bytes')}"]
    if sha256_file(p) != e.get("sha256"):
        return [f"{rel}: altered: sha256 differs from the manifest"]
    if p.suffix == ".parquet" and rel.split("/", 1)[0] in DATA_DIRS:
        try:
            check_parquet(p)
            rows, _ = _parquet_counts(p)
        except DatasetError as exc:
            return [f"{rel}: {exc.message}"]
        except Exception as exc:  # a corrupt file that still hashes as listed
            return [f"{rel}: unreadable Parquet ({exc})"]
        if e.get("rows") is not None and rows != e["rows"]:
            return [f"{rel}: {rows} rows, manifest says {e['rows']}"]
    return []


def verify(root: str | os.PathLike[str]) -> list[str]:
    """Check a dataset directory against its manifest: one line per problem, each naming
    the file (missing, truncated, altered, unreadable, unlisted, leftover temp file).
    An empty list means the dataset is intact."""
    root = Path(root)
    mpath = root / MANIFEST
    if not mpath.is_file():
        return [f"{MANIFEST}: missing in {root}"]
    try:
        doc = json.loads(mpath.read_text(encoding="utf-8"))
        entries = doc["files"]
        if not isinstance(entries, list):
            raise TypeError("'files' is not a list")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return [f"{MANIFEST}: unreadable ({exc})"]
    problems = []
    if doc.get("schema_version") != SCHEMA_VERSION:
        problems.append(
            f"{MANIFEST}: schema version {doc.get('schema_version')!r} is not supported "
            f"(this pemn-datagen reads version {SCHEMA_VERSION})"
        )
    listed = set()
    for e in entries:
        if isinstance(e, dict):
            listed.add(e.get("path"))
            problems += _check_entry(root, e)
        else:
            problems.append(f"{MANIFEST}: malformed file entry {e!r}")
    for d in DATA_DIRS:
        if not (root / d).is_dir():
            continue
        for p in sorted((root / d).rglob("*")):
            rel = p.relative_to(root).as_posix()
            if is_temp(p):
                continue
            if p.is_file() and p.suffix in DATA_SUFFIXES and rel not in listed:
                problems.append(f"{rel}: data file not listed in {MANIFEST}")
    for p in sorted(root.rglob(f"*{TEMP_MARK}*")):
        rel = p.relative_to(root)
        if is_temp(p) and not any(TEMP_MARK in part for part in rel.parts[:-1]):
            problems.append(f"{rel.as_posix()}: leftover temp file (interrupted write)")
    return problems
