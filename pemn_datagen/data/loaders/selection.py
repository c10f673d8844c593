"""Which episodes a view keeps (:class:`Filter`, pushed down to Parquet) and the checked
files it reads (:class:`Selection`: manifest sha256, schema version)."""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as pads

from ...io import sha256_file
from ...layout import level_of_data_folder
from ..dataset import Dataset
from ..manifest import MANIFEST, entry_problem
from ..schema import OUTCOMES, STEPS, DatasetError, check_parquet

#: the float32 columns of the ``steps`` table that a view can return as channels
STEP_FEATURES: tuple[str, ...] = tuple(
    f.name for f in STEPS if f.type == pa.float32() and f.name != "t"
)
#: default per-step channels: pose, speed, velocity and rates
STATE_FEATURES: tuple[str, ...] = ("x", "y", "yaw", "speed", "vx", "vy", "accel", "yaw_rate")
#: role codes in the tensors: ``ROLES[code]`` (-1: no agent); outcome codes index
#: :data:`.schema.OUTCOMES` (-1: none)
ROLES: tuple[str, ...] = ("left", "right")
#: window frames: the agent's at the current step, or the map's
FRAMES = ("agent", "world")
#: the tables of a shard
TABLES = ("steps", "agents", "episodes", "maps")
#: map polyline kinds a view can return (obstacles come as boxes)
MAP_KINDS = ("road_edge", "centerline")

_STEM = re.compile(r"^part-(?P<split>[A-Za-z0-9_]+)-(?P<tag>.+)-(?P<chunk>\d+)$")

# ============================================================================ filters
Range = tuple[float | None, float | None]


def _tuple_of(value: Any, kind: type, key: str) -> tuple | None:
    if value is None:
        return None
    items = [value] if isinstance(value, (str, int, float)) else list(value)
    out = []
    for v in items:
        if kind is int and (isinstance(v, bool) or not isinstance(v, (int, np.integer))):
            raise ValueError(f"where[{key!r}]: expected integers, got {v!r}")
        if kind is int and not -(2**31) <= v < 2**31:  # the int32 columns (level: 1 ... 1000)
            raise ValueError(f"where[{key!r}]: {v} is outside the column's int32 range")
        if kind is str and not isinstance(v, str):
            raise ValueError(f"where[{key!r}]: expected strings, got {v!r}")
        out.append(kind(v))
    if not out:
        raise ValueError(f"where[{key!r}]: empty selection (keeps nothing)")
    return tuple(out)


def _bool_of(value: Any, key: str) -> bool | None:
    if value is None or isinstance(value, bool):
        return value
    raise ValueError(f"where[{key!r}]: expected true or false, got {value!r}")


def _range_of(value: Any, key: str) -> Range | None:
    if value is None:
        return None
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = (value, value)
    try:
        lo, hi = value
    except (TypeError, ValueError):
        msg = f"where[{key!r}]: expected (low, high) or a number, got {value!r}"
        raise ValueError(msg) from None
    lo = None if lo is None else float(lo)
    hi = None if hi is None else float(hi)
    if any(v is not None and v != v for v in (lo, hi)):  # NaN compares false: keeps nothing
        raise ValueError(f"where[{key!r}]: NaN is not a bound; give numbers or null (open)")
    if lo is not None and hi is not None and lo > hi:
        raise ValueError(f"where[{key!r}]: low {lo} > high {hi}")
    return (lo, hi)


Expr = pc.Expression


def _in_range(col: Expr, r: Range) -> Expr:
    """``col`` within the closed range ``r``, compared in float32 (the stored type, so that
    0.2 stored matches 0.2 asked); null is outside."""
    e = ~col.is_null()
    if r[0] is not None:
        e = e & (col >= pa.scalar(r[0], pa.float32()))
    if r[1] is not None:
        e = e & (col <= pa.scalar(r[1], pa.float32()))
    return e


def _isin(name: str, values: Sequence) -> Expr:
    return pc.field(name).isin(list(values))


@dataclass(frozen=True)
class Filter:
    """Which episodes a view keeps; every field that is not None must hold.

    - ``level``: levels (the ``level-<L>`` folders).
    - ``split``: ``"train"``, ``"val"``, ``"test"`` (disjoint map seed streams).
    - ``alpha_left`` / ``alpha_right``: closed range (low, high; None for open) of the first
      left / right agent's personality (episodes ``alpha_left`` / ``alpha_right``); an
      episode without one (baseline policies, solo episodes) is dropped.
    - ``alpha``: the range for every role that took part: a role that is absent is ignored,
      a role present without a personality drops the episode.
    - ``outcome``: at least one present agent ended with one of these outcomes
      (``goal``, ``collision``, ``offroad``, ``deadlock``, ``timeout``).
    - ``policy``: at least one present agent drove one of these policy kinds
      (``pemn``, ``ippo``, ``mappo``, ``mfpo``, ``rule``, ...).
    - ``episode_id``: these episodes only.
    - ``scene_id``: the episodes of these counterfactual scenes (every pair's run of each).
    - ``counterfactual``: True keeps only the episodes of counterfactual scenes, False only
      the ordinary episodes (each on a map of its own).

    Build one from a mapping with :meth:`of`: ``{"level": [1, 3], "alpha": (0.0, 0.4)}``;
    a scalar stands for a one-element list (or, for ranges, the range [v, v]).
    """

    level: tuple[int, ...] | None = None
    split: tuple[str, ...] | None = None
    alpha: Range | None = None
    alpha_left: Range | None = None
    alpha_right: Range | None = None
    outcome: tuple[str, ...] | None = None
    policy: tuple[str, ...] | None = None
    episode_id: tuple[str, ...] | None = None
    scene_id: tuple[str, ...] | None = None
    counterfactual: bool | None = None

    @classmethod
    def of(cls, where: Filter | Mapping[str, Any] | None) -> Filter:
        if where is None:
            return cls()
        if isinstance(where, Filter):
            return where
        if not isinstance(where, Mapping):
            raise TypeError(f"where: expected a mapping or a Filter, got {type(where).__name__}")
        known = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(where) - set(known))
        if unknown:
            raise ValueError(f"where: unknown keys {unknown}; known: {known}")
        out = cls(
            level=_tuple_of(where.get("level"), int, "level"),
            split=_tuple_of(where.get("split"), str, "split"),
            alpha=_range_of(where.get("alpha"), "alpha"),
            alpha_left=_range_of(where.get("alpha_left"), "alpha_left"),
            alpha_right=_range_of(where.get("alpha_right"), "alpha_right"),
            outcome=_tuple_of(where.get("outcome"), str, "outcome"),
            policy=_tuple_of(where.get("policy"), str, "policy"),
            episode_id=_tuple_of(where.get("episode_id"), str, "episode_id"),
            scene_id=_tuple_of(where.get("scene_id"), str, "scene_id"),
            counterfactual=_bool_of(where.get("counterfactual"), "counterfactual"),
        )
        bad = sorted(set(out.outcome or ()) - set(OUTCOMES))
        if bad:
            raise ValueError(f"where['outcome']: unknown outcomes {bad}; use {list(OUTCOMES)}")
        return out

    def keeps_file(self, level: int, split: str | None) -> bool:
        """Whether a shard of ``level`` and (file-name) ``split`` can hold kept episodes."""
        if self.level is not None and level not in self.level:
            return False
        return not (self.split is not None and split is not None and split not in self.split)

    def episodes_predicate(self) -> Expr | None:
        """The predicate on the ``episodes`` table (None: keeps every row)."""
        terms: list[Expr] = []
        if self.level is not None:
            terms.append(_isin("level", self.level))
        if self.split is not None:
            terms.append(_isin("split", self.split))
        if self.episode_id is not None:
            terms.append(_isin("episode_id", self.episode_id))
        if self.scene_id is not None:
            terms.append(_isin("scene_id", self.scene_id))
        if self.counterfactual is not None:
            null = pc.field("scene_id").is_null()
            terms.append(~null if self.counterfactual else null)
        for role in ROLES:
            r = getattr(self, f"alpha_{role}")
            if r is not None:
                terms.append(_in_range(pc.field(f"alpha_{role}"), r))
        if self.alpha is not None:
            for role in ROLES:
                absent = pc.field(f"policy_{role}").is_null()
                terms.append(absent | _in_range(pc.field(f"alpha_{role}"), self.alpha))
            has = ~pc.field("alpha_left").is_null() | ~pc.field("alpha_right").is_null()
            terms.append(has)
        if not terms:
            return None
        expr = terms[0]
        for t in terms[1:]:
            expr = expr & t
        return expr

    def needs_agents(self) -> bool:
        return self.outcome is not None or self.policy is not None

    def agent_keeps(self, agents: pa.Table) -> set[str]:
        """The episodes of an ``agents`` table (episode_id, present, outcome, policy) that
        the outcome and policy filters keep: some present agent matches each."""
        present = agents["present"].to_numpy(zero_copy_only=False)
        ids = agents["episode_id"].to_numpy(zero_copy_only=False)
        keep: set[str] | None = None
        for col, values in (("outcome", self.outcome), ("policy", self.policy)):
            if values is None:
                continue
            hit = pc.fill_null(pc.is_in(agents[col], pa.array(list(values))), False)
            got = set(ids[present & hit.to_numpy(zero_copy_only=False)].tolist())
            keep = got if keep is None else keep & got
        return set(ids.tolist()) if keep is None else keep


# ============================================================================ selection
@dataclass(frozen=True)
class ShardInfo:
    """One shard: the four tables of one file stem in one level partition."""

    level: int
    stem: str
    split: str | None  # from the file name (``part-<split>-<policy tag>-<chunk>``)
    paths: Mapping[str, Path]  # table name -> absolute path


_SHA_CACHE: dict[tuple[str, int, int], str] = {}
_SCHEMA_CACHE: dict[tuple[str, int, int], str] = {}


def _stamp(path: Path) -> tuple[int, int]:
    st = path.stat()
    return st.st_size, st.st_mtime_ns


def _check_file(path: Path, entry: Mapping[str, Any], table: str, verify: bool) -> tuple[int, int]:
    """Check one data file against its manifest entry and the schema; returns its
    (size, mtime_ns) stamp. Raises :class:`DatasetError` naming the file."""
    if not path.is_file():
        raise DatasetError(path, f"missing (listed in {MANIFEST})")
    size, mtime = _stamp(path)
    key = (str(path), size, mtime)
    if verify:
        if (bad := entry_problem(entry)) is not None:
            raise DatasetError(path, f"malformed entry in {MANIFEST} ({bad})")
        if size != entry.get("bytes"):
            how = "truncated" if size < (entry.get("bytes") or 0) else "grown"
            raise DatasetError(path, f"{how}: {size} bytes, {MANIFEST} says {entry.get('bytes')}")
        sha = _SHA_CACHE.get(key)
        if sha is None:
            sha = _SHA_CACHE[key] = sha256_file(path)
        if sha != entry.get("sha256"):
            raise DatasetError(
                path, f"fails its {MANIFEST} checksum (sha256 {sha[:12]}..., manifest says "
                f"{str(entry.get('sha256'))[:12]}...): altered or corrupt"
            )  # fmt: skip
    name = _SCHEMA_CACHE.get(key)
    if name is None:
        name = _SCHEMA_CACHE[key] = check_parquet(path)
    if name != table:
        raise DatasetError(path, f"holds the {name} table, expected {table}")
    return size, mtime


def _read(path: Path, columns: Sequence[str], predicate: Expr | None = None) -> pa.Table:
    """``columns`` of the rows of a Parquet file that ``predicate`` keeps (pushed down: row
    groups whose statistics rule it out are not decoded)."""
    try:
        frag = pads.dataset(path, format="parquet", partitioning=None)
        return frag.to_table(columns=list(columns), filter=predicate, use_threads=False)
    except (OSError, pa.ArrowException) as exc:
        raise DatasetError(path, f"unreadable Parquet file ({exc})") from exc


def _np(table: pa.Table, name: str) -> np.ndarray:
    return table[name].to_numpy(zero_copy_only=False)


def _shards_of(root: Path, doc: dict) -> tuple[list[ShardInfo], dict[Path, dict]]:
    """The shards listed in the manifest (sorted by level, stem) and each file's entry."""
    groups: dict[tuple[int, str], dict[str, Path]] = {}
    entries: dict[Path, dict] = {}
    for e in doc["files"]:
        rel = e.get("path") if isinstance(e, dict) else None
        if not isinstance(rel, str):
            raise DatasetError(root / MANIFEST, f"malformed file entry {e!r}")
        parts = rel.split("/")
        if len(parts) != 3 or parts[0] not in TABLES or not parts[2].endswith(".parquet"):
            continue
        level = level_of_data_folder(parts[1])
        if level is None:
            continue
        path = root / rel
        entries[path] = e
        groups.setdefault((level, parts[2][: -len(".parquet")]), {})[parts[0]] = path
    shards = []
    for (level, stem), paths in sorted(groups.items()):
        missing = [t for t in TABLES if t not in paths]
        if missing:
            first = next(iter(paths.values()))
            raise DatasetError(
                first, f"shard {stem!r} of level {level} has no {missing} file in {MANIFEST}"
            )
        m = _STEM.match(stem)
        shards.append(ShardInfo(level, stem, m["split"] if m else None, paths))
    return shards, entries


def _cat(parts: list[np.ndarray], dtype: type) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros(0, dtype)


class Selection:
    """The episodes of a dataset directory that a :class:`Filter` keeps, shard by shard,
    with every file that a view reads checked (see :func:`select_episodes`).

    Attributes:
        root: the dataset directory.
        where: the filter.
        shards: (S,) the shards holding at least one kept episode, by (level, stem).
        episode_ids: (E,) the kept episodes, shard by shard, in file order.
        offsets: (S + 1,) int64; the episodes of shard s are ``offsets[s]:offsets[s + 1]``.
        num_steps, level: (E,) int64 per kept episode.
        split: (E,) str per kept episode.
        scene_id: (E,) the counterfactual scene of each kept episode (None: ordinary).
        complete: (S,) bool; the shard's every episode is kept (its reads need no filter).
    """

    def __init__(self, root: str | os.PathLike[str], where: Filter | Mapping | None = None,
                 verify: bool = True):  # fmt: skip
        self.root = Path(root)
        self.where = Filter.of(where)
        self.verify = verify
        doc = Dataset(self.root).manifest
        all_shards, entries = _shards_of(self.root, doc)
        self._stamps: dict[Path, tuple[int, int]] = {}
        pred = self.where.episodes_predicate()
        shards, ids, steps, levels, splits, scenes, complete = [], [], [], [], [], [], []
        for sh in all_shards:
            if not self.where.keeps_file(sh.level, sh.split):
                continue
            ep_path = sh.paths["episodes"]
            self._stamps[ep_path] = _check_file(ep_path, entries[ep_path], "episodes", verify)
            cols = ["episode_id", "level", "split", "scene_id", "num_steps"]
            total = entries[ep_path].get("rows")
            df = _read(ep_path, cols, pred)
            if self.where.needs_agents() and len(df):
                ag_path = sh.paths["agents"]
                self._stamps[ag_path] = _check_file(ag_path, entries[ag_path], "agents", verify)
                ag = _read(ag_path, ["episode_id", "present", "outcome", "policy"],
                           _isin("episode_id", _np(df, "episode_id").tolist()))  # fmt: skip
                keep = self.where.agent_keeps(ag)
                df = df.filter(pc.is_in(df["episode_id"], pa.array(sorted(keep), pa.string())))
            if not len(df):
                continue
            for table in ("steps", "agents", "maps"):
                p = sh.paths[table]
                self._stamps[p] = _check_file(p, entries[p], table, verify)
            shards.append(sh)
            ids.append(_np(df, "episode_id").astype(object))
            steps.append(_np(df, "num_steps").astype(np.int64))
            levels.append(_np(df, "level").astype(np.int64))
            splits.append(_np(df, "split").astype(object))
            scenes.append(_np(df, "scene_id").astype(object))
            complete.append(total is not None and len(df) == total)
        self.shards: list[ShardInfo] = shards
        counts = np.array([len(x) for x in ids], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.episode_ids: list[str] = [str(x) for part in ids for x in part]
        self.num_steps = _cat(steps, np.int64)
        self.level = _cat(levels, np.int64)
        self.split = _cat(splits, object)
        self.scene_id = _cat(scenes, object)
        self.complete = np.array(complete, bool)

    @property
    def num_episodes(self) -> int:
        return len(self.episode_ids)

    def scenes(self) -> dict[str, list[int]]:
        """The kept episodes of each counterfactual scene: scene id -> indices into
        ``episode_ids`` (by scene id; each scene's episodes in selection order)."""
        out: dict[str, list[int]] = {}
        for i, sid in enumerate(self.scene_id):
            if sid is not None:
                out.setdefault(str(sid), []).append(i)
        return dict(sorted(out.items()))

    def shard_episodes(self, s: int) -> slice:
        return slice(int(self.offsets[s]), int(self.offsets[s + 1]))

    def check_unchanged(self, path: Path) -> None:
        """Raise if a checked file changed on disk since this selection checked it."""
        if not self.verify:
            return
        try:
            now = _stamp(path)
        except OSError as exc:
            raise DatasetError(path, f"gone since the dataset was opened ({exc})") from exc
        if now != self._stamps.get(path):
            raise DatasetError(path, "changed on disk since the dataset was opened; reopen it")

    def __repr__(self) -> str:
        return (f"Selection({str(self.root)!r}, {len(self.shards)} shards, "
                f"{self.num_episodes} episodes)")  # fmt: skip


def select_episodes(
    root: str | os.PathLike[str], where: Filter | Mapping | None = None, verify: bool = True
) -> Selection:
    """The episodes of the dataset at ``root`` that ``where`` keeps.

    Reads ``manifest.json``, prunes shards by path (level partition, split in the file
    name), checks each remaining shard's ``episodes`` file (and ``agents`` file for outcome
    and policy filters) and reads its predicate-filtered rows; then checks the ``steps``,
    ``agents`` and ``maps`` files of every shard that keeps an episode. Checking means size
    and sha256 against the manifest (``verify``) and the schema version and columns
    (always). Raises :class:`DatasetError` naming the directory or file at fault.
    """
    return Selection(root, where, verify)
