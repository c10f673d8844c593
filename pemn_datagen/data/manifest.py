"""The dataset manifest and its verification.

Every data file is written atomically (``pemn_datagen.io``); the manifest
(``manifest.json``) is written last: it lists every file with its size, sha256 and row
count, and :func:`verify` checks a dataset directory against it.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
from pathlib import Path

import pyarrow as pa

from ..config import spec_dict_hash
from ..io import atomic_write_text, is_temp, sha256_file
from ..layout import (
    CARD,
    DATA_DIRS,
    DERIVED_DIRS,
    DERIVED_FILES,
    MANIFEST,
    OWN_DIRS,
    POPULATION,
    ROOT_FILES,
    level_of_state_folder,
)
from .schema import SCHEMA_VERSION, DatasetError, check_parquet

__all__ = [
    "DATA_DIRS",
    "MANIFEST",
    "DatasetError",
    "entry_mismatch",
    "entry_problem",
    "file_entry",
    "read_manifest",
    "checked_table_files",
    "dataset_file_at",
    "safe_relpath",
    "stage_label",
    "table_counts",
    "verify",
    "write_manifest",
]


def package_version() -> str:
    try:
        from importlib.metadata import version

        return version("pemn-datagen")
    except Exception:  # not installed (a source checkout on sys.path)
        return "0+unknown"


def dataset_file_at(path: str | os.PathLike[str]) -> Path | None:
    """The dataset root whose own file (or folder of its own files) ``path`` is, if any:
    the nearest folder above it with a manifest (or a build marker), and ``path`` is one of
    that dataset's tables, records, population files, its manifest, card or bookkeeping."""
    p = Path(path).absolute()
    for root in p.parents:
        if (root / MANIFEST).is_file() or (root / ROOT_FILES[0]).is_file():
            rel = p.relative_to(root).parts
            if rel[0] in OWN_DIRS or (len(rel) == 1 and rel[0] in (MANIFEST, CARD, *ROOT_FILES)):
                return root
            return None
    return None


def safe_relpath(rel: object) -> str | None:
    """``rel`` if it is a relative posix path that stays inside the directory it is taken
    from (no ``..``, not absolute, no backslash, no empty part), else None."""
    if not isinstance(rel, str) or not rel or "\\" in rel or rel.startswith("/"):
        return None
    parts = rel.split("/")
    if any(p in ("", ".", "..") for p in parts) or ":" in parts[0]:
        return None
    return rel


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


# the build's stages as the manifest's ``timings`` name them: wall-clock stages, then the
# rollout workers' parts, whose seconds are summed over the workers (so above the wall time)
STAGE_LABELS = {
    "population": "population (wall)",
    "rollouts": "rollouts (wall)",
    "manifest": "manifest (wall)",
    "report": "report (wall)",
    "rollouts.setup": "rollouts: loading policies and maps (summed over workers)",
    "rollouts.rollout": "rollouts: simulation (summed over workers)",
    "rollouts.parquet": "rollouts: Parquet writing (summed over workers)",
    "rollouts.mcap": "rollouts: MCAP writing (summed over workers)",
}


def stage_label(key: str) -> str:
    """A build stage's name as the report and the build's summary write it."""
    return STAGE_LABELS.get(key, f"{key} (summed over workers)" if "." in key else key)


def table_files(root: Path, entries: list, table: str) -> list[Path]:
    """The Parquet files of ``table`` (``steps``, ``agents``, ...) among a manifest's file
    ``entries`` (its ``files``) of the dataset at ``root``, sorted."""
    rels = (str(e.get("path", "")) for e in entries if isinstance(e, dict))
    return sorted(root / r for r in rels if r.startswith(f"{table}/") and r.endswith(".parquet"))


_CHECKED: dict[tuple[str, int, int, str], None] = {}  # (path, size, mtime, sha256) found intact


def checked_table_files(root: Path, entries: list, table: str) -> list[Path]:
    """:func:`table_files`, each checked against its entry: present, of its size and sha256
    (hashed once per file state in a process). A reader that takes its files from here
    never reads a file the manifest does not list, nor one that changed since. Raises
    :class:`DatasetError` naming the first file that is not as listed."""
    root = Path(root)
    out = []
    for e in entries:
        rel = e.get("path") if isinstance(e, dict) else None
        if not (isinstance(rel, str) and rel.startswith(f"{table}/") and rel.endswith(".parquet")):
            continue
        if safe_relpath(rel) is None:
            raise DatasetError(root / MANIFEST, f"file entry {rel!r} is not a path inside it")
        p = root / rel
        st = p.stat() if p.is_file() and not p.is_symlink() else None
        key = (str(p), st.st_size, st.st_mtime_ns, str(e.get("sha256"))) if st else None
        if key not in _CHECKED:
            if (why := entry_mismatch(root, e)) is not None:
                raise DatasetError(p, why.split(": ", 1)[1] + "; pemn-datagen verify names all")
            _CHECKED[key] = None
        out.append(p)
    return sorted(out)


def table_counts(agents: list[Path], steps: list[Path]) -> dict:
    """Episode, agent-step and outcome totals read from agents and steps tables: the
    manifest's ``counts``, recomputed the same way by :func:`verify`."""
    import polars as pl

    if not agents:
        return {"episodes": 0, "agent_steps": 0, "outcomes": {}}
    a = pl.scan_parquet([str(p) for p in agents], hive_partitioning=False)
    a = a.select("episode_id", "outcome").collect()
    n_steps = 0
    if steps:
        lf = pl.scan_parquet([str(p) for p in steps], hive_partitioning=False)
        n_steps = lf.select(pl.col("valid").sum()).collect().item()
    oc = a.drop_nulls("outcome").group_by("outcome").len().sort("outcome")
    return {
        "episodes": a["episode_id"].n_unique(),
        "agent_steps": int(n_steps or 0),
        "outcomes": dict(zip(oc["outcome"].to_list(), oc["len"].to_list(), strict=True)),
    }


def _totals(entries: list[dict]) -> dict:
    by_kind: dict[str, dict[str, int]] = {}
    for e in entries:
        k = by_kind.setdefault(e["path"].split("/")[0], {"files": 0, "bytes": 0, "rows": 0})
        k["files"] += 1
        k["bytes"] += e["bytes"]
        k["rows"] += e["rows"] or 0
    return {
        "files": len(entries),
        "bytes": sum(e["bytes"] for e in entries),
        "by_kind": by_kind,
    }


def write_manifest(
    root: str | os.PathLike[str],
    spec_dict: dict,
    spec_hash: str,
    files: list[Path | dict],
    counts: dict,
    timings: dict,
    extra: dict,
) -> Path:
    """Write ``root/manifest.json`` (atomically; call it after every data file is in
    place). ``files`` are paths under ``root`` (hashed here) or ready entries of
    :func:`file_entry` (hashed when their file was written); returns the manifest path."""
    root = Path(root)
    entries = []
    for p in files:
        if isinstance(p, dict):
            if safe_relpath(p.get("path")) is None:
                raise DatasetError(root, f"write_manifest: not a path inside the root: {p!r}")
            entries.append(p)
            continue
        p = Path(p)
        p = p if p.is_absolute() else root / p
        try:
            entries.append(file_entry(root, p))
        except ValueError as exc:
            raise DatasetError(p, f"not under the dataset root {root}") from exc
    entries.sort(key=lambda e: e["path"])
    paths = [e["path"] for e in entries]
    if len(set(paths)) != len(paths):
        dup = next(x for x in paths if paths.count(x) > 1)
        raise DatasetError(root, f"write_manifest: a file is listed twice ({dup})")
    version = package_version()
    doc = {
        "schema_version": SCHEMA_VERSION,
        "package_version": version,
        "created_by": f"pemn-datagen {version}",
        "spec": spec_dict,
        "spec_hash": spec_hash,
        "files": entries,
        "counts": counts,
        "totals": _totals(entries),
        "timings": timings,
        "extra": extra,
    }
    out = root / MANIFEST
    atomic_write_text(out, json.dumps(doc, sort_keys=True, indent=2, allow_nan=False) + "\n")
    return out


def read_manifest(root: str | os.PathLike[str]) -> dict:
    """The manifest of a dataset directory as a dict with a ``files`` list; raises
    :class:`DatasetError` naming the directory when there is none, or ``manifest.json``
    when it is missing (an unfinished build) or malformed. The one parser of a manifest:
    open a dataset as :class:`.dataset.Dataset`, which also checks its schema version."""
    root = Path(root)
    if not root.is_dir():
        what = "not a directory" if root.exists() else "no such dataset directory"
        raise DatasetError(root, what)
    mpath = root / MANIFEST
    if not mpath.is_file():
        why = "missing: not a finished dataset (build it, or let the build finish)"
        raise DatasetError(mpath, why)
    try:
        doc = json.loads(mpath.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError) as exc:  # UnicodeDecodeError is a ValueError
        raise DatasetError(mpath, f"unreadable ({exc})") from exc
    if not isinstance(doc, dict):
        raise DatasetError(mpath, f"unreadable (a JSON {type(doc).__name__}, not an object)")
    if not isinstance(doc.get("files"), list):
        raise DatasetError(mpath, "unreadable ('files' is missing or not a list)")
    return doc


def entry_problem(e: dict) -> str | None:
    """What is malformed in a file entry's listed facts (``bytes`` a whole number >= 0,
    ``sha256`` 64 hex digits, ``rows`` and ``episodes`` whole numbers >= 0 or null); None
    when they are well formed. The path is checked apart (:func:`safe_relpath`)."""
    size = e.get("bytes")
    if isinstance(size, bool) or not isinstance(size, int) or size < 0:
        return f"'bytes' is {size!r}, not a whole number of bytes"
    sha = e.get("sha256")
    if not isinstance(sha, str) or not _SHA256.fullmatch(sha):
        return f"'sha256' is {str(sha)[:80]!r}, not 64 hex digits"
    for k in ("rows", "episodes"):
        v = e.get(k)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
            return f"{k!r} is {str(v)[:80]!r}, not a whole number or null"
    return None


_SHA256 = re.compile(r"[0-9a-f]{64}")


def entry_mismatch(root: Path, e: dict, record: str = "manifest") -> str | None:
    """Why the file of entry ``e`` (a :func:`file_entry`, listed in the ``record``: the
    manifest or a shard record) no longer holds the bytes it was listed with: missing, a
    link, truncated or grown, altered; None when its size and sha256 still match."""
    rel = e["path"]
    if (bad := entry_problem(e)) is not None:
        return f"{rel}: malformed entry in the {record} ({bad})"
    p = root / rel
    if p.is_symlink() or not p.is_file():
        what = "a symbolic link" if p.is_symlink() else "missing"
        return f"{rel}: {what} (listed in {MANIFEST if record == 'manifest' else record})"
    size = p.stat().st_size
    if size != e.get("bytes"):
        how = "truncated" if size < (e.get("bytes") or 0) else "grown"
        return f"{rel}: {how}: {size} bytes, {record} says {e.get('bytes')}"
    if sha256_file(p) != e.get("sha256"):
        return f"{rel}: altered: sha256 differs from the {record}"
    return None


def _check_entry(root: Path, e: dict) -> list[str]:
    rel = e.get("path")
    if not isinstance(rel, str):
        return [f"{MANIFEST}: file entry without a path: {e!r}"]
    if safe_relpath(rel) is None:
        return [f"{MANIFEST}: file entry {rel!r} is not a path inside the dataset"]
    if (bad := entry_problem(e)) is not None:
        return [f"{MANIFEST}: file entry {rel}: {bad}"]
    if (why := entry_mismatch(root, e)) is not None:
        return [why]
    p = root / rel
    if p.suffix == ".parquet" and rel.split("/", 1)[0] in DATA_DIRS:
        try:
            check_parquet(p)
            rows, episodes = _parquet_counts(p)
        except DatasetError as exc:
            return [f"{rel}: {exc.message}"]
        except Exception as exc:  # a corrupt file that still hashes as listed
            return [f"{rel}: unreadable Parquet ({exc})"]
        if e.get("rows") is not None and rows != e["rows"]:
            return [f"{rel}: {rows} rows, manifest says {e['rows']}"]
        if e.get("episodes") is not None and episodes != e["episodes"]:
            return [f"{rel}: {episodes} episodes, manifest says {e['episodes']}"]
    return []


def _check_summary(root: Path, doc: dict, entries: list[dict]) -> list[str]:
    """The manifest's own fields against what they summarise: the stored spec against the
    stored spec hash, the totals against the file entries, the counts against the tables."""
    problems = []
    try:
        ok = spec_dict_hash(doc.get("spec")) == doc.get("spec_hash")
    except (TypeError, ValueError):
        ok = False
    if not ok:
        problems.append(f"{MANIFEST}: edited: its spec does not match its spec_hash")
    if doc.get("totals") != _totals(entries):
        problems.append(f"{MANIFEST}: edited: its totals do not match its file entries")
    counts = doc.get("counts")
    if not isinstance(counts, dict):
        return problems + [f"{MANIFEST}: edited: 'counts' is not an object"]
    try:
        real = table_counts(
            table_files(root, entries, "agents"), table_files(root, entries, "steps")
        )
    except Exception as exc:  # the tables' own problems are reported per file
        return problems + [f"{MANIFEST}: counts not checked: the tables are unreadable ({exc})"]
    for k in ("episodes", "agent_steps", "outcomes"):
        if k in counts and counts[k] != real[k]:
            problems.append(
                f"{MANIFEST}: edited: counts.{k} is {counts[k]!r}, the tables hold {real[k]!r}"
            )
    return problems


def _unused_job(rel: str, listed_dirs: set[str]) -> str | None:
    """The population job directory (``population/level=L/<job>``) of an unlisted file
    when no file of that directory is listed: a job of another spec or recipe, which may
    share the directory (jobs are keyed by what produced them). None otherwise."""
    parts = rel.split("/")
    if len(parts) >= 4 and parts[0] == POPULATION and level_of_state_folder(parts[1]) is not None:
        job = "/".join(parts[:3])
        if job not in listed_dirs:
            return job
    return None


def verify(root: str | os.PathLike[str], notes: list[str] | None = None) -> list[str]:
    """Check a dataset directory against its manifest: one line per problem, each naming
    the file (missing, truncated, altered, unreadable, unlisted, leftover temp file) or the
    manifest field that was edited. An empty list means the dataset is intact.

    Everything under the root is checked but the bookkeeping files beside the manifest
    (``build.json``, ``build.lock``) and the outputs written after it (``report/``,
    ``ego/``, the dataset card ``README.md``). Population jobs that no listed file belongs
    to (jobs of another spec, kept because they stay reusable) are not problems: they are
    appended to ``notes`` if given.
    """
    root = Path(root)
    try:
        doc = read_manifest(root)
    except DatasetError as exc:
        if not (root / MANIFEST).is_file():
            return [f"{MANIFEST}: missing in {root}"]
        return [f"{MANIFEST}: {exc.message}"]
    entries = doc["files"]
    problems = []
    if doc.get("schema_version") != SCHEMA_VERSION:
        problems.append(
            f"{MANIFEST}: schema version {doc.get('schema_version')!r} is not supported "
            f"(this pemn-datagen reads version {SCHEMA_VERSION})"
        )
    listed: set[str] = set()
    good: list[dict] = []
    for e in entries:
        if isinstance(e, dict):
            listed.add(e.get("path"))  # type: ignore[arg-type]
            found = _check_entry(root, e)
            problems += found
            if not found:
                good.append(e)
        else:
            problems.append(f"{MANIFEST}: malformed file entry {e!r}")
    if len(good) == len(entries):
        problems += _check_summary(root, doc, good)
    listed_dirs = {"/".join(r.split("/")[:3]) for r in listed if isinstance(r, str)}
    unused: dict[str, int] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        d = Path(dirpath)
        rel_dir = d.relative_to(root).as_posix()
        if rel_dir == ".":
            dirnames[:] = [x for x in dirnames if x not in DERIVED_DIRS]
        for name in sorted(filenames) + sorted(x for x in dirnames if is_temp(Path(x))):
            rel = name if rel_dir == "." else f"{rel_dir}/{name}"
            if rel in listed or (
                rel_dir == "." and name in (MANIFEST, *ROOT_FILES, *DERIVED_FILES)
            ):
                continue
            if is_temp(Path(name)):
                problems.append(f"{rel}: leftover temp file (interrupted write)")
            elif (job := _unused_job(rel, listed_dirs)) is not None:
                unused[job] = unused.get(job, 0) + 1
            else:
                problems.append(f"{rel}: not listed in {MANIFEST}")
        dirnames[:] = sorted(x for x in dirnames if not is_temp(Path(x)))
    if notes is not None:
        notes += [f"{j}: a population job not part of this dataset ({n} files)"
                  for j, n in sorted(unused.items())]  # fmt: skip
    return sorted(problems, key=lambda x: (x.startswith(MANIFEST), x))
