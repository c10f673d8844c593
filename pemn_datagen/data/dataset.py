"""A finished dataset: its manifest read once, and its tables' files taken from it.

Every reader of a built dataset (the loaders' selection, the card, the report, diversity,
the logs, the ego, the predictors, the exports) opens it as a :class:`Dataset`: the
manifest is parsed in one place (:func:`.manifest.read_manifest`), a table's files are the
ones the manifest lists (never a glob, so a running build's files and a user's stray ones
are not read), and :meth:`Dataset.checked_files` checks each against its entry before a
reader opens it.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

from ..layout import Layout, level_of_data_folder
from .manifest import (
    DatasetError,
    checked_table_files,
    read_manifest,
    table_counts,
    table_files,
    verify,
)
from .schema import SCHEMA_VERSION

if TYPE_CHECKING:
    import polars as pl

__all__ = ["Dataset"]


class Dataset:
    """The dataset directory ``root``, its manifest read (:class:`DatasetError` naming the
    directory or ``manifest.json`` when it is missing, unfinished or unreadable, and, with
    ``schema``, when its schema version is not the one this package reads)."""

    def __init__(self, root: str | os.PathLike[str], schema: bool = True):
        self.paths = Layout(root)
        self.root = self.paths.root
        self.manifest = read_manifest(self.root)
        version = self.manifest.get("schema_version")
        if schema and version != SCHEMA_VERSION:
            why = (f"schema version {version!r} is not supported (this pemn-datagen reads "
                   f"version {SCHEMA_VERSION}); rebuild the dataset")  # fmt: skip
            raise DatasetError(self.paths.manifest, why)

    @property
    def entries(self) -> list:
        """The manifest's file entries (``files``)."""
        return self.manifest["files"]

    @property
    def spec_dict(self) -> dict:
        """The spec the dataset was built from, as the manifest stores it."""
        spec = self.manifest.get("spec")
        if not isinstance(spec, dict):
            raise DatasetError(self.paths.manifest, "unreadable ('spec' is not an object)")
        return spec

    @property
    def spec_hash(self) -> str | None:
        return self.manifest.get("spec_hash")

    def files(self, table: str, levels: Iterable[int] | None = None) -> list[Path]:
        """The files of ``table`` that the manifest lists (of ``levels`` only, if given),
        sorted; not checked (see :meth:`checked_files`)."""
        return _of_levels(table_files(self.root, self.entries, table), levels)

    def checked_files(self, table: str, levels: Iterable[int] | None = None) -> list[Path]:
        """:meth:`files`, each checked against its entry (present, of its size and sha256;
        :class:`DatasetError` naming the first that is not)."""
        return _of_levels(checked_table_files(self.root, self.entries, table), levels)

    def scan(self, table: str, levels: Iterable[int] | None = None) -> pl.LazyFrame | None:
        """A polars lazy scan of :meth:`checked_files` (None when there are none)."""
        import polars as pl

        files = self.checked_files(table, levels)
        if not files:
            return None
        return pl.scan_parquet([str(p) for p in files], hive_partitioning=False)

    def counts(self) -> dict:
        """Episodes, agent-steps and outcomes as the tables hold them (the manifest's
        ``counts``, recomputed)."""
        return table_counts(self.checked_files("agents"), self.checked_files("steps"))

    def verify(self, notes: list[str] | None = None) -> list[str]:
        """Every problem of the directory against its manifest (:func:`.manifest.verify`)."""
        return verify(self.root, notes)


def _of_levels(files: list[Path], levels: Iterable[int] | None) -> list[Path]:
    if levels is None:
        return files
    keep = {int(lv) for lv in levels}
    return [p for p in files if level_of_data_folder(p.parent.name) in keep]
