"""The one definition of the dataset tables: column names, Arrow types, units and meanings.

The Parquet writer (:mod:`.tables`), the manifest checks (:mod:`.manifest`) and every
reader use these schemas. Each field carries ``unit`` and ``description`` metadata; each
schema carries ``pemn_datagen.schema_version`` and ``pemn_datagen.table``. Bump
:data:`SCHEMA_VERSION` for any change that is not a pure addition a reader could ignore.

Strings keep the plain Arrow ``string`` type of the public contract; the low-cardinality
ones (and the episode ids that repeat on every row) are dictionary-encoded in the Parquet
pages (:data:`DICTIONARY_COLUMNS`).

The partition keys live in the files: every table stores ``level`` (int32) and ``split``
(string) on every row, ``steps`` and ``agents`` the ``policy`` of the row's car, and
``episodes`` the policy of each role (``policy_left``, ``policy_right``). The files of a
level sit in a folder ``level-<L>`` (:func:`..layout.data_level`), deliberately not a hive
``level=<L>`` folder: readers that parse ``key=value`` folders (pandas, pyarrow with
``partitioning="hive"``, DuckDB with ``hive_partitioning``) would add a second ``level``
from the path, of their own type, that clashes with the stored one (pandas refuses to
merge an int32 column with its dictionary-typed path key). Every reader, whether it parses
folders or not (Hugging Face ``datasets`` reads each file on its own), sees the same
columns of the same types.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Iterator
from os import PathLike
from pathlib import Path

import pyarrow as pa

from ..sim.codes import OUTCOMES as OUTCOMES  # the tables' outcome values, by code order

SCHEMA_VERSION = 3  # 2: partition keys in every table, level-<L> folders; 3: scene_id
VERSION_KEY = b"pemn_datagen.schema_version"
TABLE_KEY = b"pemn_datagen.table"


def _list(item: pa.DataType) -> pa.ListType:
    """``list<item>``, its item field named as Parquet's compliant nested types name it (so
    a schema read back from a file equals this one, field names included)."""
    return pa.list_(pa.field("element", item))


COLLISION_PAIR = pa.struct(
    [
        pa.field("a", pa.int32(), nullable=False),
        pa.field("b", pa.int32(), nullable=False),
        pa.field("step", pa.int32(), nullable=False),
    ]
)


class DatasetError(Exception):
    """A dataset file that cannot be used as it is; the message names the file."""

    def __init__(self, path: str | PathLike[str], message: str):
        self.path = str(path)
        self.message = message
        super().__init__(f"{self.path}: {message}")

    def __reduce__(self):  # as it was made (a worker process's error reaches its pool's owner)
        return type(self), (self.path, self.message)


def _f(name: str, type_: pa.DataType, unit: str, description: str, null: bool = False):
    meta = {b"unit": unit.encode(), b"description": description.encode()}
    return pa.field(name, type_, nullable=null, metadata=meta)


def _schema(table: str, description: str, fields: list[pa.Field]) -> pa.Schema:
    meta = {
        VERSION_KEY: str(SCHEMA_VERSION).encode(),
        TABLE_KEY: table.encode(),
        b"pemn_datagen.description": description.encode(),
    }
    return pa.schema(fields, metadata=meta)


S, I32, I64, I8, F32, B = pa.string(), pa.int32(), pa.int64(), pa.int8(), pa.float32(), pa.bool_()
_EP = "episode id, unique across the dataset"
_POLICY = 'policy kind: "pemn", "ippo", "mappo", "mfpo", "rule", ...'


def _level() -> pa.Field:
    return _f("level", I32, "", "difficulty level (the spec's levels[].level; folder level-<L>)")


def _split() -> pa.Field:
    return _f("split", S, "", 'map stream: "train", "val" or "test" (disjoint map seeds)')


def _scene() -> pa.Field:
    return _f(
        "scene_id",
        S,
        "",
        "counterfactual scene: every policy pair's episode of the same map and start state "
        "carries the same id (generation.counterfactual); null for an ordinary episode",
        True,
    )


STEPS = _schema(
    "steps",
    "one row per (episode, step, agent) for step < num_steps, every present agent",
    [
        _f("episode_id", S, "", _EP),
        _level(),
        _split(),
        _f("step", I32, "step", "step index from 0 (0 is the state after reset)"),
        _f("agent_id", I32, "", "agent slot, unique within the episode"),
        _f("policy", S, "", f"{_POLICY} (of this row's car)"),
        _f("t", F32, "s", "time since episode start (step x dt)"),
        _f("x", F32, "m", "vehicle centre x, map frame"),
        _f("y", F32, "m", "vehicle centre y, map frame"),
        _f("yaw", F32, "rad", "heading, CCW from +x, wrapped to [-pi, pi)"),
        _f("speed", F32, "m/s", "speed along the heading (0 when not valid)"),
        _f("vx", F32, "m/s", "velocity of the centre, x (bicycle model, with slip)"),
        _f("vy", F32, "m/s", "velocity of the centre, y (bicycle model, with slip)"),
        _f("accel", F32, "m/s^2", "acceleration applied over the step that led here"),
        _f("yaw_rate", F32, "rad/s", "yaw rate over the step that led here"),
        _f("length", F32, "m", "vehicle length"),
        _f("width", F32, "m", "vehicle width"),
        _f("accel_cmd", F32, "m/s^2", "acceleration applied from this step to the next"),
        _f("steer_cmd", F32, "rad", "front-wheel angle applied from this step to the next"),
        _f("s", F32, "m", "distance along the agent's own route (0 at its own end)"),
        _f("d", F32, "m", "signed lateral offset from the centreline (+ left of +s)"),
        _f("collided", B, "", "the agent collided on this step"),
        _f("offroad", B, "", "the agent left the road on this step"),
        _f("valid", B, "", "on the road on this step (false before entry, after goal)"),
    ],
)

AGENTS = _schema(
    "agents",
    "one row per (episode, agent slot), absent agents included (present = false)",
    [
        _f("episode_id", S, "", _EP),
        _level(),
        _split(),
        _scene(),
        _f("agent_id", I32, "", "agent slot, unique within the episode"),
        _f("role", S, "", '"left" or "right": the end the agent entered from'),
        _f(
            "alpha",
            F32,
            "",
            "personality: weight on the own dense reward (1 selfish, 0 "
            "cooperative); null for a policy without one",
            True,
        ),
        _f("beta", F32, "", "1 - alpha: weight on the nearby others' dense reward", True),
        _f("policy", S, "", _POLICY),
        _f("checkpoint", S, "", "checkpoint id of the policy (null for none)", True),
        _f("outcome", S, "", "goal / collision / offroad / deadlock / timeout", True),
        _f("outcome_step", I32, "step", "step of the outcome", True),
        _f("present", B, "", "the agent took part (false: left out of a solo episode)"),
        _f("collision_with", S, "", '"car" or "obstacle" for a crashed agent', True),
        _f("start_step", I32, "step", "the agent stands still until this step"),
        _f("length", F32, "m", "vehicle length"),
        _f("width", F32, "m", "vehicle width"),
    ],
)

EPISODES = _schema(
    "episodes",
    "one row per episode: provenance, map parameters and outcome/interaction labels",
    [
        _f("episode_id", S, "", _EP),
        _level(),
        _split(),
        _scene(),
        _f("map_seed", I64, "", "seed the map was drawn from"),
        _f("num_agents", I32, "1", "agents present (ids may skip absent slots)"),
        _f("num_steps", I32, "1", "recorded steps (rows per agent in steps)"),
        _f("dt", F32, "s", "step length"),
        _f("collision", B, "", "any agent collided"),
        _f("first_collision_step", I32, "step", "first collision (null if none)", True),
        _f(
            "collision_pairs",
            _list(COLLISION_PAIR),
            "",
            "car-car collisions: agent ids a < b and the step of contact",
        ),  # fmt: skip
        _f("geometry", S, "", "road geometry: straight, arc, s_bend, ..."),
        _f("road_length_m", F32, "m", "road length along the centreline"),
        _f("road_width_m", F32, "m", "nominal road width"),
        _f("width_variation_m", F32, "m", "amplitude of the road width variation"),
        _f("bottleneck_depth_m", F32, "m", "depth of the bottleneck narrowing"),
        _f("turn_deg", F32, "deg", "total turn of the road"),
        _f("num_obstacles", I32, "1", "parked obstacles on the road"),
        _f("first_side", I8, "", "side of the first obstacle (-1: d < 0, +1: d > 0)"),
        _f("solo", B, "", "only the cars of one end took part"),
        _f("min_free_width_m", F32, "m", "narrowest width left beside an obstacle", True),
        _f("policy_left", S, "", "policy of the first left agent", True),
        _f("policy_right", S, "", "policy of the first right agent", True),
        _f("alpha_left", F32, "", "alpha of the first left agent", True),
        _f("alpha_right", F32, "", "alpha of the first right agent", True),
        _f("outcome_left", S, "", "outcome of the first left agent", True),
        _f("outcome_right", S, "", "outcome of the first right agent", True),
        _f("min_distance_m", F32, "m", "least centre distance of two valid cars", True),
        _f("min_ttc_s", F32, "s", "least time to collision at constant velocity", True),
        _f("pass_step", I32, "step", "first step the first left and right cars passed", True),
        _f("time_to_pass_s", F32, "s", "pass_step x dt", True),
        _f("yielder", I32, "", "agent id of the car that gave way", True),
        _f("yield_step", I32, "step", "step at which the yielder was slowest", True),
        _f(
            "yield_s", F32, "m", "yielder position along the centreline from the left end", True
        ),  # fmt: skip
        _f("yield_x", F32, "m", "yielder position x, map frame", True),
        _f("yield_y", F32, "m", "yielder position y, map frame", True),
    ],
)

MAPS = _schema(
    "maps",
    "one row per map feature of each episode: road edges, centreline, obstacle boxes",
    [
        _f("episode_id", S, "", _EP),
        _level(),
        _split(),
        _f("map_seed", I64, "", "seed the map was drawn from"),
        _f("kind", S, "", '"road_edge", "centerline" or "obstacle"'),
        _f("feature_id", I32, "", "index within kind (road_edge 0: d > 0, 1: d < 0)"),
        _f("side", I8, "", "side of the centreline (+1: d > 0, -1: d < 0)", True),
        _f("xs", _list(F32), "m", "polyline points or the 4 corners (CCW), x"),
        _f("ys", _list(F32), "m", "polyline points or the 4 corners (CCW), y"),
    ],
)

TABLES: dict[str, pa.Schema] = {
    "steps": STEPS,
    "agents": AGENTS,
    "episodes": EPISODES,
    "maps": MAPS,
}

LIDAR = _f(
    "lidar",
    pa.list_(F32),
    "m",
    "optional (generation.lidar): the car's lidar ranges on this step, engine.lidar_rays "
    "rays evenly spaced counter-clockwise from straight ahead, clipped at "
    "engine.lidar_range_m; null where the car is not valid",
    null=True,
)
OPTIONAL_COLUMNS: dict[str, tuple[pa.Field, ...]] = {"steps": (LIDAR,)}
"""Columns a table may carry after its contract columns, in this order."""


def expected_schema(name: str, found: pa.Schema) -> pa.Schema:
    """The contract schema of table ``name``, with the optional columns ``found`` has."""
    sch = TABLES[name]
    for f in OPTIONAL_COLUMNS.get(name, ()):
        if f.name in found.names:
            sch = sch.append(f)
    return sch


PARTITION_COLUMNS: dict[str, tuple[str, ...]] = {
    "steps": ("level", "split", "policy"),
    "agents": ("level", "split", "policy"),
    "episodes": ("level", "split", "policy_left", "policy_right"),
    "maps": ("level", "split"),
}
"""The columns of each table that hold the partition keys (level, split, the cars' policy),
constant within a file or nearly so."""

#: string columns (and small-range ints) whose Parquet pages are dictionary-encoded (the
#: ints only where the layout does not delta-pack them: ``tables.ParquetLayout``)
DICTIONARY_COLUMNS: dict[str, list[str]] = {
    name: [f.name for f in sch if f.type == S or f.name in ("level", "step", "agent_id")]
    for name, sch in TABLES.items()
}


def schema_problems(found: pa.Schema, expected: pa.Schema) -> list[str]:
    """How ``found`` differs from ``expected`` in names, types and nullability."""
    out = []
    want = {f.name: f for f in expected}
    have = {f.name: f for f in found}
    missing = [n for n in want if n not in have]
    extra = [n for n in have if n not in want]
    if missing:
        out.append(f"missing columns {missing}")
    if extra:
        out.append(f"unexpected columns {extra}")
    for n, f in want.items():
        g = have.get(n)
        if g is not None and (g.type != f.type or g.nullable != f.nullable):
            out.append(f"column {n!r} is {g.type}{'' if g.nullable else ' not null'}, "
                       f"expected {f.type}{'' if f.nullable else ' not null'}")  # fmt: skip
    if not out and found.names != expected.names:
        out.append(f"columns in order {found.names}, expected {expected.names}")
    return out


def check_schema(path: str | PathLike[str], found: pa.Schema) -> str:
    """The table name of a file with schema ``found``; raises :class:`DatasetError` naming
    ``path`` for a missing or unknown schema version, an unknown table or other columns."""
    meta = found.metadata or {}
    version = meta.get(VERSION_KEY)
    if version is None:
        raise DatasetError(path, f"no {VERSION_KEY.decode()} metadata: not a pemn-datagen table")
    if version != str(SCHEMA_VERSION).encode():
        raise DatasetError(
            path,
            f"schema version {version.decode(errors='replace')} is not supported "
            f"(this pemn-datagen reads version {SCHEMA_VERSION})",
        )
    name = meta.get(TABLE_KEY, b"").decode(errors="replace")
    if name not in TABLES:
        raise DatasetError(path, f"unknown table {name!r} (expected one of {sorted(TABLES)})")
    problems = schema_problems(found, expected_schema(name, found))
    if problems:
        raise DatasetError(path, f"{name} table does not match schema v{SCHEMA_VERSION}: "
                           + "; ".join(problems))  # fmt: skip
    return name


def check_parquet(path: str | PathLike[str]) -> str:
    """Read a Parquet file's footer and :func:`check_schema` it; returns the table name."""
    import pyarrow.parquet as pq

    try:
        found = pq.read_schema(path)
    except (OSError, pa.ArrowException) as exc:
        raise DatasetError(path, f"unreadable Parquet file ({exc})") from exc
    return check_schema(path, found)


def first_unreadable(files: Iterable[str | PathLike[str]]) -> tuple[Path, str] | None:
    """The first of ``files`` whose Parquet data cannot be read through, with why; None when
    every one reads."""
    import pyarrow.parquet as pq

    for f in files:
        try:
            pq.read_table(f)
        except (OSError, pa.ArrowException) as exc:
            return Path(f), _one_line(exc)
    return None


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return (text or type(exc).__name__)[:300]


@contextlib.contextmanager
def naming_unreadable(files: Callable[[], Iterable[str | PathLike[str]]]) -> Iterator[None]:
    """Within the block, a polars or pyarrow error from reading Parquet becomes a
    :class:`DatasetError` naming the file at fault: the first of ``files()`` (called only on
    an error) that cannot be read through. An error that no file explains is raised as it is."""
    import polars as pl

    try:
        yield
    except (pl.exceptions.PolarsError, pa.ArrowException, OSError) as exc:
        if isinstance(exc, OSError) and exc.filename is not None:
            raise  # it names its file already (a write, or a file that cannot be opened)
        bad = first_unreadable(files())
        if bad is None:
            raise
        raise DatasetError(bad[0], f"unreadable Parquet file ({bad[1]})") from exc
