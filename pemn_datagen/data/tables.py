"""An :class:`~.record.EpisodeBatch` as the four dataset tables, and their Parquet files.

:func:`batch_tables` builds ``steps``, ``agents``, ``episodes`` and ``maps`` with the
schemas of :mod:`.schema` (rows ordered by episode, then step, then agent);
:func:`write_parquet` writes one atomically and deterministically; :func:`read_table`
reads one back after checking its schema version.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..io import atomic_output
from ..sim import kernels as K
from .record import FLOAT_COLUMNS, EpisodeBatch
from .schema import (
    AGENTS,
    DICTIONARY_COLUMNS,
    EPISODES,
    LIDAR,
    MAPS,
    STEPS,
    TABLE_KEY,
    TABLES,
    DatasetError,
    check_parquet,
    expected_schema,
    schema_problems,
)

ROW_GROUP_ROWS = 128 * 1024
ZSTD_LEVEL = 3


@dataclass(frozen=True)
class ParquetLayout:
    """How :func:`write_parquet` lays a table out in its file (``benchmarks/parquet_layout.py``
    measures the choices)."""

    compression: str = "zstd"
    level: int = ZSTD_LEVEL
    """The codec's level (zstd: 1 fastest ... 22 smallest)."""
    row_group_rows: int = ROW_GROUP_ROWS
    """Rows of a row group: the unit that column statistics let a filtered read skip."""
    dictionary: bool = True
    """Dictionary-encode :data:`~.schema.DICTIONARY_COLUMNS` (the strings, level, step,
    agent_id); every other column is PLAIN unless one of the next two applies."""
    byte_stream_split: bool = False
    """BYTE_STREAM_SPLIT for the float32 columns: each value's four bytes in four streams,
    the exponent bytes of neighbouring rows then compress together."""
    delta_ints: bool = False
    """DELTA_BINARY_PACKED for the int32 columns (level, step, agent_id among them: then not
    dictionary-encoded)."""

    def options(self, schema: pa.Schema, name: str) -> dict:
        """The keyword arguments of ``pq.write_table`` for a table ``name`` of ``schema``."""
        dictionary = DICTIONARY_COLUMNS[name] if self.dictionary else []
        if self.delta_ints:
            ints = {f.name for f in schema if f.type in (pa.int32(), pa.int64())}
            dictionary = [c for c in dictionary if c not in ints]
        encoding = {}
        for f in schema:
            if f.name in dictionary:
                continue
            if self.byte_stream_split and f.type == pa.float32():
                encoding[f.name] = "BYTE_STREAM_SPLIT"
            elif self.delta_ints and f.type in (pa.int32(), pa.int64()):
                encoding[f.name] = "DELTA_BINARY_PACKED"
        return {
            "row_group_size": self.row_group_rows,
            "compression": self.compression,
            "compression_level": self.level,
            "use_dictionary": dictionary,
            "column_encoding": encoding or None,
            "write_statistics": True,
        }


LAYOUT = ParquetLayout(byte_stream_split=True, delta_ints=True)
"""The layout of every dataset file: zstd 3, BYTE_STREAM_SPLIT floats, DELTA_BINARY_PACKED
ints, dictionary-encoded strings, 128 Ki rows a row group. The quick spec's steps table is
10.7 % smaller than with plain floats and dictionary ints, read and written as fast
(``benchmarks/parquet_layout.py``; docs/results.md "Disk")."""

# engine status code -> outcome string (None: still in play, absent, pending)
_OUTCOME_OF_CODE = np.full(len(K.OUTCOME_NAMES), None, dtype=object)
for _c in K.ENDED:
    _OUTCOME_OF_CODE[_c] = K.OUTCOME_NAMES[_c]

# map parameter (RoadMap.params key) -> episodes column
MAP_PARAM_COLUMNS = {
    "geometry": "geometry",
    "length_m": "road_length_m",
    "width_m": "road_width_m",
    "width_variation_m": "width_variation_m",
    "bottleneck_depth_m": "bottleneck_depth_m",
    "turn_deg": "turn_deg",
    "num_obstacles": "num_obstacles",
    "first_side": "first_side",
}


def _nullable(values: np.ndarray, null: np.ndarray, type_: pa.DataType) -> pa.Array:
    return pa.array(np.asarray(values), type=type_, mask=np.asarray(null, bool))


def _outcome_strings(codes: np.ndarray, present: np.ndarray) -> np.ndarray:
    names = _OUTCOME_OF_CODE[np.clip(codes.astype(np.int64), 0, len(_OUTCOME_OF_CODE) - 1)]
    return np.where(present, names, None)


def steps_table(b: EpisodeBatch) -> pa.Table:
    """One row per (episode, step < num_steps, present agent), ordered e, t, a."""
    E, T1, A = b.steps["x"].shape
    keep = (np.arange(T1)[None, :, None] < b.num_steps[:, None, None]) & b.present[:, None, :]
    e, t, a = np.nonzero(keep)
    ids = pa.array(b.episode_id, pa.string())
    step = t.astype(np.int32)
    t_s = (np.arange(T1, dtype=np.float64) * b.dt).astype(np.float32)
    n = len(e)
    cols: dict[str, pa.Array] = {
        "episode_id": pc.take(ids, pa.array(e.astype(np.int32))),
        "level": pa.array(np.full(n, b.level, np.int32)),
        "split": pa.array([b.split] * n, pa.string()),
        "step": pa.array(step),
        "agent_id": pa.array(a.astype(np.int32)),
        "policy": pa.array(np.asarray(b.policy, object)[a], pa.string()),
        "t": pa.array(t_s[t]),
        "length": pa.array(b.length[e, a].astype(np.float32, copy=False)),
        "width": pa.array(b.width[e, a].astype(np.float32, copy=False)),
    }
    for c in FLOAT_COLUMNS:
        cols[c] = pa.array(b.steps[c][keep].astype(np.float32, copy=False))
    for c in ("collided", "offroad", "valid"):
        cols[c] = pa.array(b.steps[c][keep])
    schema = STEPS
    if "lidar" in b.steps:  # (E, T1, A, R) ranges [m]
        rays = b.steps["lidar"].shape[-1]
        flat = pa.array(b.steps["lidar"][keep].reshape(-1).astype(np.float32, copy=False))
        offsets = pa.array(np.arange(0, (len(e) + 1) * rays, rays, dtype=np.int32))
        mask = pa.array(~b.steps["valid"][keep])
        cols["lidar"] = pa.ListArray.from_arrays(offsets, flat, mask=mask)
        schema = STEPS.append(LIDAR)
    return pa.Table.from_arrays([cols[f.name] for f in schema], schema=schema)


def _scene_ids(b: EpisodeBatch) -> pa.Array:
    """(E,) the counterfactual scene of each episode, null for an ordinary one."""
    ids = b.scene_id if b.scene_id is not None else [None] * b.num_episodes
    if len(ids) != b.num_episodes:
        raise ValueError(f"scene_id: {len(ids)} ids for {b.num_episodes} episodes")
    return pa.array(list(ids), pa.string())


def agents_table(b: EpisodeBatch) -> pa.Table:
    """One row per (episode, agent slot), absent slots included."""
    E, A = b.present.shape
    e = np.repeat(np.arange(E), A)
    a = np.tile(np.arange(A), E)
    alpha = b.alpha.reshape(-1).astype(np.float32)
    no_alpha = np.isnan(alpha)
    present = b.present.reshape(-1)
    outcome = _outcome_strings(b.outcome.reshape(-1), present)
    ostep = b.outcome_step.reshape(-1).astype(np.int32)
    has_outcome = np.not_equal(outcome, None)
    cw = b.labels.get("collision_with")
    cw = np.full(E * A, None, object) if cw is None else np.asarray(cw, object).reshape(-1)
    cw = np.where((cw == "") | ~present, None, cw)
    ckpt = np.array([c or None for c in b.checkpoint], dtype=object)
    start = np.stack([np.asarray(m.start_step, np.int32) for m in b.maps])
    cols = {
        "episode_id": pc.take(pa.array(b.episode_id, pa.string()), pa.array(e.astype(np.int32))),
        "level": pa.array(np.full(E * A, b.level, np.int32)),
        "split": pa.array([b.split] * (E * A), pa.string()),
        "scene_id": pc.take(_scene_ids(b), pa.array(e.astype(np.int32))),
        "agent_id": pa.array(a.astype(np.int32)),
        "role": pa.array(np.asarray(b.role, object)[a], pa.string()),
        "alpha": _nullable(alpha, no_alpha, pa.float32()),
        "beta": _nullable((1.0 - alpha).astype(np.float32), no_alpha, pa.float32()),
        "policy": pa.array(np.asarray(b.policy, object)[a], pa.string()),
        "checkpoint": pa.array(ckpt[a], pa.string()),
        "outcome": pa.array(outcome, pa.string()),
        "outcome_step": _nullable(ostep, (ostep < 0) | ~has_outcome, pa.int32()),
        "present": pa.array(present),
        "collision_with": pa.array(cw, pa.string()),
        "start_step": pa.array(start.reshape(-1)),
        "length": pa.array(b.length.reshape(-1).astype(np.float32)),
        "width": pa.array(b.width.reshape(-1).astype(np.float32)),
    }
    return pa.Table.from_arrays([cols[f.name] for f in AGENTS], schema=AGENTS)


def collision_pairs(b: EpisodeBatch) -> list[list[dict]]:
    """Per episode, the car-car contacts ``{"a", "b", "step"}`` (a < b): each agent whose
    ``collision_with`` is "car" paired with the nearest other valid car on its collision
    step (so a car that hits a wreck pairs with the wreck)."""
    E, A = b.present.shape
    cw = b.labels.get("collision_with")
    out: list[list[dict]] = [[] for _ in range(E)]
    if cw is None:
        return out
    x, y, valid = b.steps["x"], b.steps["y"], b.steps["valid"]
    for e, a in zip(*np.nonzero(np.asarray(cw, object) == "car"), strict=True):
        t = int(b.outcome_step[e, a])
        others = [o for o in range(A) if o != a and valid[e, t, o]]
        if t < 0 or not others:
            continue
        d = [np.hypot(x[e, t, o] - x[e, t, a], y[e, t, o] - y[e, t, a]) for o in others]
        o = others[int(np.argmin(d))]
        pair = {"a": int(min(a, o)), "b": int(max(a, o)), "step": t}
        if pair not in out[e]:
            out[e].append(pair)
    for pairs in out:
        pairs.sort(key=lambda p: (p["step"], p["a"], p["b"]))
    return out


def _first_of_role(b: EpisodeBatch, role: str) -> np.ndarray:
    """(E,) the first present agent of ``role`` in each episode (-1 if none)."""
    is_role = (np.asarray(b.role) == role)[None, :] & b.present
    return np.where(is_role.any(axis=1), np.argmax(is_role, axis=1), -1)


def _label(b: EpisodeBatch, name: str, E: int, fill: float | int) -> np.ndarray:
    v = b.labels.get(name)
    return np.full(E, fill) if v is None else np.asarray(v)


def episodes_table(b: EpisodeBatch) -> pa.Table:
    """One row per episode: provenance, map parameters, per-role summary and labels."""
    E = b.num_episodes
    f32, i32 = pa.float32(), pa.int32()
    cols: dict[str, pa.Array] = {
        "episode_id": pa.array(b.episode_id, pa.string()),
        "level": pa.array(np.full(E, b.level, np.int32)),
        "split": pa.array([b.split] * E, pa.string()),
        "scene_id": _scene_ids(b),
        "map_seed": pa.array(np.asarray(b.map_seed, np.int64)),
        "num_agents": pa.array(b.present.sum(axis=1).astype(np.int32)),
        "num_steps": pa.array(np.asarray(b.num_steps, np.int32)),
        "dt": pa.array(np.full(E, b.dt, np.float32)),
    }
    if "first_collision_step" in b.labels:
        first = np.asarray(b.labels["first_collision_step"], np.int32)
    else:
        crashed = (b.outcome == K.COLLISION) & b.present
        big = np.iinfo(np.int32).max
        first = np.where(crashed, b.outcome_step, big).min(axis=1, initial=big)
        first = np.where(first == big, -1, first).astype(np.int32)
    cols["collision"] = pa.array(first >= 0)
    cols["first_collision_step"] = _nullable(first, first < 0, i32)
    cols["collision_pairs"] = pa.array(collision_pairs(b), EPISODES.field("collision_pairs").type)
    params = [m.params for m in b.maps]
    for key, col in MAP_PARAM_COLUMNS.items():
        typ = EPISODES.field(col).type
        cols[col] = pa.array([p.get(key) for p in params], typ)
    cols["geometry"] = pa.array([m.geometry for m in b.maps], pa.string())
    cols["road_length_m"] = pa.array([m.length for m in b.maps], f32)
    free = [float(np.min(m.free_width)) if len(m.free_width) else None for m in b.maps]
    cols["min_free_width_m"] = pa.array(free, f32)
    # a solo episode: the map says so, or the caller left one end out (rollout.solo)
    sides = [(_first_of_role(b, r) >= 0) for r in ("left", "right")]
    drawn_solo = np.array([bool(p.get("solo", False)) for p in params])
    cols["solo"] = pa.array(drawn_solo | ~(sides[0] & sides[1]))
    for role in ("left", "right"):
        first_a = _first_of_role(b, role)
        has = first_a >= 0
        ai = np.maximum(first_a, 0)
        rows = np.arange(E)
        alpha = b.alpha[rows, ai].astype(np.float32)
        pol = np.asarray(b.policy, object)[ai]
        out = _outcome_strings(b.outcome[rows, ai], has)
        cols[f"policy_{role}"] = pa.array(np.where(has, pol, None), pa.string())
        cols[f"alpha_{role}"] = _nullable(alpha, ~has | np.isnan(alpha), f32)
        cols[f"outcome_{role}"] = pa.array(out, pa.string())
    for name in ("min_distance_m", "min_ttc_s", "yield_s", "yield_x", "yield_y"):
        v = _label(b, name, E, np.nan).astype(np.float32)
        cols[name] = _nullable(v, ~np.isfinite(v), f32)
    for name in ("pass_step", "yielder", "yield_step"):
        v = _label(b, name, E, -1).astype(np.int32)
        cols[name] = _nullable(v, v < 0, i32)
    ps = _label(b, "pass_step", E, -1)
    cols["time_to_pass_s"] = _nullable((ps * b.dt).astype(np.float32), ps < 0, f32)
    return pa.Table.from_arrays([cols[f.name] for f in EPISODES], schema=EPISODES)


def maps_table(b: EpisodeBatch) -> pa.Table:
    """One row per map feature of each episode: two road edges, the centreline, and the
    corners of each obstacle."""
    ids, seeds, kinds, fids, sides, xs, ys = [], [], [], [], [], [], []
    for e, m in enumerate(b.maps):
        feats = m.features()
        obs_side = np.asarray(m.obstacle_side, np.int64)
        for f in feats:
            ids.append(b.episode_id[e])
            seeds.append(int(b.map_seed[e]))
            kinds.append(f["kind"])
            fids.append(f["feature_id"])
            if f["kind"] == "road_edge":
                sides.append(1 if f["feature_id"] == 0 else -1)
            elif f["kind"] == "obstacle":
                sides.append(int(obs_side[f["feature_id"]]))
            else:
                sides.append(None)
            xs.append(np.asarray(f["xs"], np.float32))
            ys.append(np.asarray(f["ys"], np.float32))
    lens = np.array([len(v) for v in xs], np.int32)
    offsets = pa.array(np.concatenate([[0], np.cumsum(lens)]).astype(np.int32))
    empty = np.zeros(0, np.float32)
    list_type = MAPS.field("xs").type

    def lists(parts: list[np.ndarray]) -> pa.Array:
        flat = np.concatenate(parts) if parts else empty
        return pa.ListArray.from_arrays(offsets, pa.array(flat, pa.float32()), type=list_type)

    cols = {
        "episode_id": pa.array(ids, pa.string()),
        "level": pa.array(np.full(len(ids), b.level, np.int32)),
        "split": pa.array([b.split] * len(ids), pa.string()),
        "map_seed": pa.array(seeds, pa.int64()),
        "kind": pa.array(kinds, pa.string()),
        "feature_id": pa.array(fids, pa.int32()),
        "side": pa.array(sides, pa.int8()),
        "xs": lists(xs),
        "ys": lists(ys),
    }
    return pa.Table.from_arrays([cols[f.name] for f in MAPS], schema=MAPS)


def batch_tables(batch: EpisodeBatch) -> dict[str, pa.Table]:
    """The four tables of one batch, keyed by table name (schemas exactly as in
    :data:`.schema.TABLES`)."""
    return {
        "steps": steps_table(batch),
        "agents": agents_table(batch),
        "episodes": episodes_table(batch),
        "maps": maps_table(batch),
    }


def _table_name(table: pa.Table) -> str:
    meta = table.schema.metadata or {}
    name = meta.get(TABLE_KEY, b"").decode(errors="replace")
    if name not in TABLES:
        raise ValueError(f"write_parquet: not a dataset table (schema metadata names {name!r})")
    problems = schema_problems(table.schema, expected_schema(name, table.schema))
    if problems:
        raise ValueError(f"write_parquet: {name} table does not match its schema: "
                         + "; ".join(problems))  # fmt: skip
    return name


def write_parquet(
    table: pa.Table,
    path: str | os.PathLike[str],
    row_group_rows: int | None = None,
    durable: bool = True,
    layout: ParquetLayout = LAYOUT,
) -> Path:
    """Write a dataset table to ``path`` in ``layout`` (:data:`LAYOUT`), with column
    statistics and row groups of ``row_group_rows``
    when given. Atomic (temp file, then rename) and deterministic (the same table gives the
    same bytes). Returns the path."""
    name = _table_name(table)
    table = table.replace_schema_metadata(TABLES[name].metadata)
    if row_group_rows is not None:
        layout = replace(layout, row_group_rows=row_group_rows)
    path = Path(path)
    with atomic_output(path, durable=durable) as tmp:
        pq.write_table(table, tmp, **layout.options(table.schema, name))
    return path


def read_table(
    path: str | os.PathLike[str], columns: list[str] | None = None, table: str | None = None
) -> pa.Table:
    """Read a dataset Parquet file after checking its schema version and columns (and,
    if given, that it holds ``table``); raises :class:`DatasetError` naming the file."""
    name = check_parquet(path)
    if table is not None and name != table:
        raise DatasetError(path, f"holds the {name} table, expected {table}")
    try:
        return pq.ParquetFile(path).read(columns=columns)
    except (OSError, pa.ArrowException) as exc:
        raise DatasetError(path, f"unreadable Parquet file ({exc})") from exc
