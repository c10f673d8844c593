"""The benchmark's window cache: the windows a run reads (its training draws, test sets and
counterfactual-scene windows), the window counts it takes and what each model scored on
them, kept in ``DIR/predict/windows`` so that a rerun reads arrays instead of indexing and
gathering the shards again, and loads a model's scores instead of forecasting again.

Every entry is named by a content key of what it holds (the task, the loader filter, the
draw) and of where it came from: the dataset's files (path and sha256 of every manifest
entry) and the code that makes and scores them (the sha256 of every module of the
benchmark, whose constants such as the Ks, the miss threshold and the probe's lead are
among them, of the loaders' package, and of the data schema, dataset and manifest
modules). Another dataset, or changed code, misses the cache instead of reading stale
windows or scores.
An entry is written whole or not at all (a temp file renamed into place); a damaged one is
read as a miss and written again.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..io import atomic_output, atomic_write_text, content_key

__all__ = ["WindowCache", "manifest_files", "windows_key"]


def manifest_files(root: str | os.PathLike[str]) -> list[tuple[str, str]]:
    """(path, sha256) of every file the dataset's manifest lists, sorted: what a cached
    result was computed from."""
    from ..data.dataset import Dataset

    return sorted((str(e.get("path")), str(e.get("sha256")))
                  for e in Dataset(root, schema=False).entries if isinstance(e, dict))  # fmt: skip


def windows_key(root: str | os.PathLike[str]) -> str:
    """The dataset's files and the code of the windows and their scores as a content key."""
    from ..data import loaders
    from ..io import sha256_file

    files = manifest_files(root)
    here = Path(__file__).parent  # the benchmark's own modules: task, models, metrics,
    data = Path(loaders.__file__).parent.parent  # probe, examples, bench; and the loaders'
    modules = [*sorted(here.glob("*.py")), *sorted((data / "loaders").glob("*.py")),
               *(data / m for m in ("schema.py", "dataset.py", "manifest.py"))]  # fmt: skip
    code = [(str(m.relative_to(data.parent)), sha256_file(m)) for m in modules]
    return content_key({"files": files, "code": code})


class WindowCache:
    """Arrays and counts by what made them, in ``folder`` (None: nothing is kept, every
    lookup computes). ``data``: :func:`windows_key` of the dataset."""

    def __init__(self, folder: str | os.PathLike[str] | None, data: str):
        self.folder = None if folder is None else Path(folder)
        self.data = data

    def _path(self, kind: str, what: dict[str, Any], suffix: str) -> Path | None:
        if self.folder is None:
            return None
        return self.folder / f"{kind}-{content_key({'what': what, 'data': self.data})}{suffix}"

    def count(self, what: dict[str, Any], make: Callable[[], int]) -> int:
        """The count ``what`` names: the kept one, else ``make()`` (then kept)."""
        return int(self.value("count", what, lambda: int(make())))

    def value(self, kind: str, what: dict[str, Any], make: Callable[[], Any]) -> Any:
        """The JSON value (a count, a list of rows) ``what`` names: the kept one, else
        ``make()`` (then kept). What ``make`` gives must survive JSON unchanged."""
        path = self._path(kind, what, ".json")
        if path is not None and path.is_file():
            try:
                got = json.loads(path.read_text())["value"]
                return got
            except (OSError, ValueError, KeyError, TypeError):
                pass  # damaged: made again and replaced
        got = make()
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            text = json.dumps({"value": got, "what": what}, allow_nan=True) + "\n"
            atomic_write_text(path, text, durable=False)
        return got

    def arrays(
        self, what: dict[str, Any], make: Callable[[], dict[str, np.ndarray]],
        kind: str = "windows",
    ) -> dict[str, np.ndarray]:  # fmt: skip
        """The named arrays ``what`` names: the kept ones, else ``make()`` (then kept, as
        one uncompressed ``.npz``; no pickled objects)."""
        path = self._path(kind, what, ".npz")
        if path is not None and path.is_file():
            try:
                with np.load(path, allow_pickle=False) as z:
                    got = {k: z[k] for k in z.files}
                return got
            except (OSError, ValueError, zipfile.BadZipFile, EOFError):
                pass  # damaged: made again and replaced
        got = make()
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_output(path, durable=False) as tmp, open(tmp, "wb") as f:
                np.savez(f, **got)
        return got
