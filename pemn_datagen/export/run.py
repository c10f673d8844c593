"""The export loop: the kept episodes of a dataset, shard by shard, to a format's scenario
files, resumable.

Memory holds one shard's episodes at a time. Every scenario is written whole under a temp
name and renamed into place, so a killed export leaves no file that looks finished (a rerun
removes the temp leftovers). A shard's record is written once its scenarios are all in
place: a rerun skips a recorded shard whose files are intact without reading it, and
rewrites only the scenarios that are missing (or of another size than recorded) in the
others. The sidecar table and the format's index files come last, from every record.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..data.dataset import Dataset
from ..data.loaders import Filter, select_episodes
from ..io import atomic_dir, atomic_output, content_key
from .av2 import Av2Format, Window
from .base import ExportError, Format, Item
from .outdir import (
    claim,
    files_of,
    intact,
    read_record,
    record_path,
    remove_temps,
    write_marker,
    write_record,
)
from .scenarionet import ScenarioNetFormat
from .scenes import shard_scenes
from .tracks import FILE as TRACKS_FILE
from .tracks import write_tracks

log = logging.getLogger(__name__)

FORMATS = ("av2", "scenarionet")
Progress = Callable[[int, int, str], None]


@dataclass(frozen=True)
class ExportSummary:
    """What one export run did."""

    format: str
    out: Path
    episodes: int  # kept by the filter
    scenarios: int  # in the export
    written: int  # by this run
    skipped: int  # finished by an earlier run
    bytes_written: int  # by this run (scenario files)
    bytes_total: int  # of every scenario file in the export
    seconds: float
    shards_read: int
    shards_skipped: int  # recorded and intact: not read


def make_format(name: str, window: Window | None = None) -> Format:
    """The format called ``name`` (``window`` only for av2)."""
    if name == "av2":
        return Av2Format(window)
    if name == "scenarionet":
        if window is not None:
            raise ExportError("--history, --future, --stride: only for --format av2 "
                              "(a ScenarioNet scenario is a whole episode)")  # fmt: skip
        return ScenarioNetFormat()
    raise ExportError(f"--format: unknown format {name!r}; use {' or '.join(FORMATS)}")


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value))


def _source(root: Path) -> dict:
    doc = Dataset(root, schema=False).manifest
    files = sorted((str(e.get("path")), str(e.get("sha256"))) for e in doc["files"]
                   if isinstance(e, dict))  # fmt: skip
    return {"spec_hash": doc.get("spec_hash"), "content": content_key(files)}


def _inside(path: Path, root: Path) -> bool:
    try:
        path.resolve().relative_to(root.resolve())
        return True
    except ValueError:
        return False


def export_dataset(
    root: str | os.PathLike[str],
    format: str,
    out: str | os.PathLike[str],
    where: Filter | Mapping[str, Any] | None = None,
    *,
    window: Window | None = None,
    verify: bool = True,
    progress: Progress | None = None,
) -> ExportSummary:
    """Export the episodes of the dataset at ``root`` that ``where`` keeps to ``out`` as
    ``format`` (``"av2"`` or ``"scenarionet"``; see :mod:`.av2` and :mod:`.scenarionet`).

    A rerun with the same arguments resumes (and, when all is done, writes nothing);
    another format, window, filter or source dataset into the same ``out`` is refused.
    ``progress(done, total, note)`` is called after each shard, in episodes. Raises
    :class:`ExportError` (bad arguments, an unusable ``out``) or
    :class:`~pemn_datagen.data.schema.DatasetError` (the dataset).
    """
    t0 = time.perf_counter()
    root, out = Path(root), Path(out)
    fmt = make_format(format, window)
    filt = Filter.of(where)
    if _inside(out, root):  # before the dataset is read and checked: minutes on a large one
        raise ExportError(f"{out}: inside the dataset {root}; export somewhere else")
    sel = select_episodes(root, filt, verify)
    marker = _jsonable({
        "format": fmt.name, "options": fmt.options(), "where": dataclasses.asdict(filt),
        "source": _source(root),
    })  # fmt: skip
    claim(out, marker)
    if n := remove_temps(out):
        log.info("%s: removed %d files left by an interrupted export", out, n)

    entries: list[dict] = []
    count = {"written": 0, "skipped": 0, "bytes": 0, "read": 0, "not_read": 0}
    for s, shard in enumerate(sel.shards):
        rpath = record_path(out, shard.level, shard.stem)
        old = read_record(rpath)
        if old is not None and all(intact(out, e) for e in old):
            mine = old  # done before, and intact: not read again
            count["skipped"] += len(old)
            count["not_read"] += 1
        else:
            mine = _export_shard(sel, s, fmt, out, old or [], count)
            write_record(rpath, _jsonable(mine))
            count["read"] += 1
        entries += mine
        if progress is not None:
            note = f"{count['written']} written, {count['skipped']} skipped"
            progress(int(sel.offsets[s + 1]), sel.num_episodes, note)

    index = [TRACKS_FILE, *fmt.index_files(entries)]
    if count["written"] or not all((out / p).is_file() for p in index):
        write_tracks([r for e in entries for r in e["tracks"]], out / TRACKS_FILE)
        fmt.finish(out, entries)
    total = sum(size for e in entries for size in e["files"].values())
    summary = ExportSummary(
        format=fmt.name, out=out, episodes=sel.num_episodes, scenarios=len(entries),
        written=count["written"], skipped=count["skipped"], bytes_written=count["bytes"],
        bytes_total=total, seconds=time.perf_counter() - t0, shards_read=count["read"],
        shards_skipped=count["not_read"],
    )  # fmt: skip
    write_marker(out, {**marker, "dataset": str(root.resolve()), "state": "finished",
                       "scenarios": len(entries), "episodes": sel.num_episodes,
                       "bytes": total})  # fmt: skip
    return summary


def _export_shard(sel, s: int, fmt: Format, out: Path, old: list[dict],
                  count: dict[str, int]) -> list[dict]:  # fmt: skip
    """Write the scenarios of shard ``s`` that are not in place (missing, or of another size
    than ``old``, the shard's record of an earlier run, says); returns their entries."""
    recorded = {e.get("scenario_id"): e for e in old if isinstance(e, dict)}
    entries = []
    for scene in shard_scenes(sel, s):
        for item in fmt.items(scene):
            dest = out / item.path
            prev = recorded.get(item.scenario_id)
            if dest.exists() and (prev is None or intact(out, prev)):
                count["skipped"] += 1  # whole: written under a temp name, then renamed
                files = files_of(dest, out)
            else:
                _write_item(item, dest)
                files = files_of(dest, out)
                count["written"] += 1
                count["bytes"] += sum(files.values())
            entries.append({"scenario_id": item.scenario_id, "path": item.path, "files": files,
                            "tracks": item.tracks, "summary": item.summary})  # fmt: skip
    return entries


def _write_item(item: Item, dest: Path) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    if item.is_dir:
        with atomic_dir(dest) as tmp:
            item.write(tmp)
    else:
        with atomic_output(dest, durable=False) as tmp:
            item.write(tmp)
