"""Where everything of a dataset directory lives: the one owner of its layout.

::

    manifest.json  build.json  build.lock  README.md (the card)
    steps|agents|episodes|maps/level-<L>/part-<split>-[scene-]<policy>-<chunk>.parquet
    mcap/level-<L>/part-<split>-[scene-]<policy>-<chunk>.mcap
    shards/level=<L>/<stem>.json          a shard's record (its files, written before them)
    population/level=<L>/<job>-<key>/     the trained policies and warm-start clones
    report/  ego/level=<L>/...  predict/  written after the manifest, not vouched for by it

Two spellings of a level folder, each with its reason. The data folders, which users glob
with tools that parse ``key=value`` folders, are ``level-<L>`` (:func:`data_level`): a
hive folder would give those readers a second ``level`` of their own type beside the one
every file stores (see :mod:`.data.schema`). The package's own state (shard records, the
population, egos) is keyed ``level=<L>`` (:func:`state_level`), as the datasets already
built name it. The paths of a dataset's folders and files are made here
(``tests/test_layout.py`` keeps other modules from joining level folders and table folders
by hand); a manifest entry's path is the same ``<table>/<level folder>/<file>``.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "BUILD_FILE",
    "CARD",
    "DATA_DIRS",
    "DATA_LEVEL_GLOB",
    "DERIVED_DIRS",
    "DERIVED_FILES",
    "EGO",
    "EGO_TABLE",
    "LOCK_FILE",
    "MANIFEST",
    "MCAP",
    "OWN_DIRS",
    "POPULATION",
    "PREDICT",
    "PREDICT_TABLE",
    "RECORDS",
    "REPORT",
    "ROOT_FILES",
    "TABLES",
    "Layout",
    "data_level",
    "level_of_data_folder",
    "level_of_state_folder",
    "state_level",
]

MANIFEST = "manifest.json"
BUILD_FILE = "build.json"  # the build marker: which spec the directory is being built for
LOCK_FILE = "build.lock"  # one build of a directory at a time
ROOT_FILES = (BUILD_FILE, LOCK_FILE)  # bookkeeping beside the manifest
CARD = "README.md"  # the dataset card, made from the manifest
TABLES = ("steps", "agents", "episodes", "maps")
MCAP = "mcap"
DATA_DIRS = (*TABLES, MCAP)
RECORDS = "shards"
POPULATION = "population"
REPORT = "report"
EGO = "ego"
PREDICT = "predict"
# written after the manifest by other commands, and not vouched for by it
DERIVED_DIRS = (REPORT, EGO, PREDICT)
DERIVED_FILES = (CARD,)
EGO_TABLE = f"{EGO}/table.csv"
PREDICT_TABLE = f"{PREDICT}/table.csv"
# a dataset's own files that no command writes over at a user's request
OWN_DIRS = (*DATA_DIRS, RECORDS, POPULATION)

DATA_LEVEL_GLOB = "level-*"
_DATA_LEVEL = re.compile(r"^level-(?P<level>\d+)$")
_STATE_LEVEL = re.compile(r"^level=(?P<level>\d+)$")


def data_level(level: int) -> str:
    """The folder of a level's files in each table and in ``mcap``: ``level-<L>``."""
    return f"level-{int(level)}"


def level_of_data_folder(name: str) -> int | None:
    """The level of a folder named :func:`data_level` (None for any other name)."""
    m = _DATA_LEVEL.match(name)
    return None if m is None else int(m["level"])


def state_level(level: int) -> str:
    """The folder of a level's records, population jobs and egos: ``level=<L>``."""
    return f"level={int(level)}"


def level_of_state_folder(name: str) -> int | None:
    """The level of a folder named :func:`state_level` (None for any other name)."""
    m = _STATE_LEVEL.match(name)
    return None if m is None else int(m["level"])


@dataclass(frozen=True)
class Layout:
    """The paths of the dataset directory ``root`` (which need not exist yet)."""

    root: Path

    def __init__(self, root: str | os.PathLike[str]):
        object.__setattr__(self, "root", Path(root))

    @property
    def manifest(self) -> Path:
        return self.root / MANIFEST

    @property
    def marker(self) -> Path:
        return self.root / BUILD_FILE

    @property
    def lock(self) -> Path:
        return self.root / LOCK_FILE

    @property
    def card(self) -> Path:
        return self.root / CARD

    def table(self, table: str, level: int | None = None) -> Path:
        """The folder of ``table``'s (or ``mcap``'s) files (of ``level``, if given)."""
        top = self.root / table
        return top if level is None else top / data_level(level)

    def shard_file(self, table: str, level: int, stem: str) -> Path:
        """One shard's file of ``table`` (``.parquet``; ``.mcap`` in ``mcap``)."""
        suffix = ".mcap" if table == MCAP else ".parquet"
        return self.table(table, level) / f"{stem}{suffix}"

    def records(self, level: int | None = None) -> Path:
        """The shard records' folder (of ``level``, if given)."""
        top = self.root / RECORDS
        return top if level is None else top / state_level(level)

    def record(self, level: int, stem: str) -> Path:
        return self.records(level) / f"{stem}.json"

    def population(self, level: int | None = None) -> Path:
        """The population's folder (of ``level``, if given): one folder per job."""
        top = self.root / POPULATION
        return top if level is None else top / state_level(level)

    def job(self, level: int, name: str) -> Path:
        """A population job's folder (``<name>`` is the job's name and key)."""
        return self.population(level) / name

    def jobs(self) -> list[Path]:
        """Every folder in the population's level folders (jobs, clones, and the temp
        folders of jobs being written), sorted."""
        top = self.population()
        levels = sorted(d for d in top.iterdir() if level_of_state_folder(d.name) is not None
                        and d.is_dir()) if top.is_dir() else []  # fmt: skip
        return [job for lv in levels for job in sorted(lv.iterdir()) if job.is_dir()]

    @property
    def report(self) -> Path:
        return self.root / REPORT

    def ego(self, level: int | None = None) -> Path:
        """The egos' folder (of ``level``, if given): one folder per ego job."""
        top = self.root / EGO
        return top if level is None else top / state_level(level)

    @property
    def ego_table(self) -> Path:
        """Table 1 as ``ego eval`` writes it by default (``.md`` and ``.json`` beside it)."""
        return self.root / EGO_TABLE

    @property
    def predict(self) -> Path:
        return self.root / PREDICT

    @property
    def predict_models(self) -> Path:
        """The forecasting benchmark's trained networks, one folder per model and key."""
        return self.root / PREDICT / "models"

    @property
    def predict_windows(self) -> Path:
        """The forecasting benchmark's windows and counts, kept by what they are."""
        return self.root / PREDICT / "windows"

    @property
    def predict_table(self) -> Path:
        """The forecasting benchmark as ``predict`` writes it by default (``.md``, ``.json``
        beside it)."""
        return self.root / PREDICT_TABLE
