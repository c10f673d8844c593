"""Argoverse 2 motion forecasting scenarios.

Each scenario is a folder ``<split>/<scenario_id>/`` with

- ``scenario_<scenario_id>.parquet``: one row per (track, timestep) with AV2's columns and
  types, read by ``av2.datasets.motion_forecasting.scenario_serialization.
  load_argoverse_scenario_parquet``; a scenario of a counterfactual scene's episode has
  AV2's optional ``slice_id`` column too, the scene id (the reader's
  ``ArgoverseScenario.slice_id``; None for an ordinary episode, which has no such column,
  as AV2's own writer leaves it out when there is none);
- ``log_map_archive_<scenario_id>.json``: the road as AV2's vector map, read by
  ``av2.map.map_api.ArgoverseStaticMap.from_json``: one lane per direction (cut into lane
  segments of at most :data:`LANE_SEGMENT_M`, chained by predecessors and successors), each
  with its left and right boundary (the centre line, marked ``DASHED_YELLOW`` since cars
  cross it to pass an obstacle, and the road edge, unmarked ``NONE``), and the road as one
  drivable area.

A scenario is a :class:`Window` of one car's drive: ``history`` observed steps then
``future`` steps (AV2: 50 + 60 at 10 Hz), that car as the focal track. Every car of an
episode is focal in turn, in windows along the stretch where it is on the road. The other
cars are vehicles (scored when on the road for the whole window; one of them, preferably
the oncoming car, is named ``AV`` as AV2 has an ``AV`` track in every scenario); the
obstacles are ``static`` tracks observed at every timestep.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .base import ExportError, Item
from .scenes import Scene
from .tracks import car_row, obstacle_row

#: longest lane segment [m] (AV2's lane segments are short pieces of a lane)
LANE_SEGMENT_M = 30.0
NS_PER_S = 1_000_000_000
# AV2 track categories (av2.datasets.motion_forecasting.data_schema.TrackCategory)
UNSCORED, SCORED, FOCAL = 1, 2, 3
AV = "AV"

SCHEMA = pa.schema(
    [
        ("observed", pa.bool_()),
        ("track_id", pa.string()),
        ("object_type", pa.string()),
        ("object_category", pa.int64()),
        ("timestep", pa.int64()),
        ("position_x", pa.float64()),
        ("position_y", pa.float64()),
        ("heading", pa.float64()),
        ("velocity_x", pa.float64()),
        ("velocity_y", pa.float64()),
        ("scenario_id", pa.string()),
        ("start_timestamp", pa.int64()),
        ("end_timestamp", pa.int64()),
        ("num_timestamps", pa.int64()),
        ("focal_track_id", pa.string()),
        ("city", pa.string()),
    ]
)
#: AV2's optional "ID of the slice used to generate the scenario", appended to
#: :data:`SCHEMA` for a counterfactual scene's episode: the scene id, which every scenario
#: of every pair's episode of the scene shares
SLICE_ID = pa.field("slice_id", pa.string())


@dataclass(frozen=True)
class Window:
    """The scenarios cut from each car's drive: ``history`` observed steps, then ``future``
    steps to predict, every ``stride`` steps (default: back to back, no overlap). A window
    lies inside the episode and inside the stretch where its focal car is on the road
    (AV2's focal track is observed at every timestep)."""

    history: int = 50
    future: int = 60
    stride: int | None = None

    def __post_init__(self) -> None:
        for name in ("history", "future", "stride"):
            v = getattr(self, name)
            if v is None and name == "stride":
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ExportError(f"--{name}: must be a whole number >= 1, got {v!r}")

    @property
    def length(self) -> int:
        return self.history + self.future

    @property
    def step(self) -> int:
        return self.stride or self.length

    def starts(self, valid: np.ndarray) -> list[int]:
        """The first steps of the windows over ``valid`` (T,): every run of valid steps
        gives windows from its first step on, ``step`` apart, each wholly inside the run."""
        v = np.concatenate([[False], np.asarray(valid, bool), [False]])
        edges = np.flatnonzero(np.diff(v.astype(np.int8)))
        out: list[int] = []
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            out.extend(range(int(a), int(b) - self.length + 1, self.step))
        return out


def scenario_id(scene: Scene, agent_id: int, start: int) -> str:
    """``<episode_id>-a<agent>-t<first step>``: no underscore (tools split AV2 file names
    on it)."""
    return f"{scene.episode_id}-a{agent_id}-t{start}"


def _short(values: np.ndarray) -> list[float]:
    """float32 values as the shortest decimals that read back to the same float32."""
    return np.asarray(values, np.float32).astype(str).astype(np.float64).tolist()


def _points(xy: np.ndarray) -> list[dict]:
    return [{"x": x, "y": y, "z": 0.0} for x, y in zip(_short(xy[:, 0]), _short(xy[:, 1]),
                                                      strict=True)]  # fmt: skip


def _cuts(line: np.ndarray, most: float) -> list[int]:
    """Indices that cut ``line`` (P, 2) into pieces of at most ``most`` m (pieces share
    their end points; a single segment longer than that stays whole)."""
    seg = np.hypot(*np.diff(line.astype(np.float64), axis=0).T)
    cuts, run = [0], 0.0
    for i, d in enumerate(seg):
        if run + d > most and i > cuts[-1]:
            cuts.append(i)
            run = 0.0
        run += d
    cuts.append(len(line) - 1)
    return cuts


def map_document(scene: Scene) -> dict:
    """The road of ``scene`` as an AV2 vector map (the JSON document)."""
    road = scene.road
    cuts = _cuts(road.centerline, LANE_SEGMENT_M)
    n = len(cuts) - 1
    # +s lane (the left car's, d < 0): left boundary the centre line, right the d < 0 edge;
    # -s lane: the same pieces reversed, left boundary the centre line, right the d > 0 edge
    pieces = list(zip(cuts[:-1], cuts[1:], strict=True))
    c, left_edge, right_edge = road.centerline, road.left_edge, road.right_edge
    forward = [(c[a : b + 1], right_edge[a : b + 1]) for a, b in pieces]
    backward = [(c[a : b + 1][::-1], left_edge[a : b + 1][::-1]) for a, b in pieces[::-1]]
    lanes = {}
    for first, pieces in ((1, forward), (n + 1, backward)):
        for k, (left, right) in enumerate(pieces):
            lid = first + k
            lanes[str(lid)] = {
                "id": lid,
                "is_intersection": False,
                "lane_type": "VEHICLE",
                "left_lane_boundary": _points(left),
                "right_lane_boundary": _points(right),
                "left_lane_mark_type": "DASHED_YELLOW",
                "right_lane_mark_type": "NONE",
                "left_neighbor_id": None,
                "right_neighbor_id": None,
                "predecessors": [lid - 1] if k > 0 else [],
                "successors": [lid + 1] if k < n - 1 else [],
            }
    area_id = 2 * n + 1
    boundary = np.concatenate([road.left_edge, road.right_edge[::-1]])
    return {
        "pedestrian_crossings": {},
        "lane_segments": lanes,
        "drivable_areas": {str(area_id): {"id": area_id, "area_boundary": _points(boundary)}},
    }


def _av_car(scene: Scene, focal: int, start: int, window: Window) -> int | None:
    """The car named ``AV``: another car on the road during the history, preferring one on
    the road at the current step, then one from the other end, then the lowest agent id."""
    hist = scene.valid[start : start + window.history]
    now = start + window.history - 1
    role = scene.cars[focal].role
    best = None
    for k, car in enumerate(scene.cars):
        if k == focal or not hist[:, k].any():
            continue
        key = (not scene.valid[now, k], car.role == role, car.agent_id)
        if best is None or key < best[0]:
            best = (key, k)
    return None if best is None else best[1]


class Av2Format:
    """Argoverse 2 scenarios of a :class:`Window` (see the module docstring)."""

    name = "av2"

    def __init__(self, window: Window | None = None):
        self.window = window or Window()

    def options(self) -> dict:
        w = self.window
        return {"history": w.history, "future": w.future, "stride": w.step,
                "lane_segment_m": LANE_SEGMENT_M}  # fmt: skip

    def items(self, scene: Scene) -> list[Item]:
        w = self.window
        out = []
        doc: list[str] = []  # the map's JSON text, made once per episode when first needed
        for k, car in enumerate(scene.cars):
            for start in w.starts(scene.valid[:, k]):
                sid = scenario_id(scene, car.agent_id, start)
                ids, rows = self._tracks(scene, k, start, sid)
                out.append(Item(
                    scenario_id=sid, path=f"{scene.split}/{sid}", is_dir=True, tracks=rows,
                    write=self._writer(scene, k, start, sid, ids, doc),
                ))  # fmt: skip
        return out

    def _tracks(self, scene: Scene, focal: int, start: int,
                sid: str) -> tuple[dict[int, str], list[dict]]:  # fmt: skip
        """Track id per car index (cars on the road at some step of the window) and the
        sidecar rows."""
        L = self.window.length
        av = _av_car(scene, focal, start, self.window)
        seen = scene.valid[start : start + L].any(axis=0)
        ids = {focal: str(scene.cars[focal].agent_id)}
        for k, car in enumerate(scene.cars):
            if k != focal and seen[k]:
                ids[k] = AV if k == av else str(car.agent_id)
        rows = [car_row(scene, scene.cars[k], sid, tid, k == focal, start, L)
                for k, tid in ids.items()]  # fmt: skip
        for j, box in enumerate(scene.road.obstacle_boxes()):
            rows.append(obstacle_row(scene, box, sid, f"obstacle-{j}", start, L))
        return ids, rows

    def _writer(self, scene: Scene, focal: int, start: int, sid: str, ids: dict[int, str],
                doc: list[str]):  # fmt: skip
        def write(dest: Path) -> None:
            if not doc:
                doc.append(json.dumps(map_document(scene), separators=(",", ":")))
            dest.mkdir(parents=True, exist_ok=True)
            table = self.table(scene, focal, start, sid, ids)
            pq.write_table(table, dest / f"scenario_{sid}.parquet")
            (dest / f"log_map_archive_{sid}.json").write_text(doc[0], encoding="utf-8")

        return write

    def table(self, scene: Scene, focal: int, start: int, sid: str,
              ids: dict[int, str]) -> pa.Table:  # fmt: skip
        """The scenario's rows: each car's timesteps on the road, then every obstacle at
        every timestep; ``observed`` for the first ``history`` timesteps; ``slice_id`` (the
        scene id) only for a counterfactual scene's episode."""
        w = self.window
        L = w.length
        steps = np.arange(L)
        parts: dict[str, list[np.ndarray]] = {c: [] for c in
                                              ("tid", "type", "cat", "step", "x", "y", "yaw",
                                               "vx", "vy")}  # fmt: skip

        def add(tid, kind, cat, ts, x, y, yaw, vx, vy):
            n = len(ts)
            parts["tid"].append(np.full(n, tid, object))
            parts["type"].append(np.full(n, kind, object))
            parts["cat"].append(np.full(n, cat, np.int64))
            parts["step"].append(ts)
            for c, v in (("x", x), ("y", y), ("yaw", yaw), ("vx", vx), ("vy", vy)):
                parts[c].append(np.asarray(v, np.float64))

        window_valid = scene.valid[start : start + L]
        for k, tid in ids.items():
            ts = steps[window_valid[:, k]]
            cat = FOCAL if k == focal else SCORED if window_valid[:, k].all() else UNSCORED
            st = {c: scene.state[c][start + ts, k] for c in ("x", "y", "yaw", "vx", "vy")}
            add(tid, "vehicle", cat, ts, st["x"], st["y"], st["yaw"], st["vx"], st["vy"])
        zero = np.zeros(L)
        for j, box in enumerate(scene.road.obstacle_boxes()):
            add(f"obstacle-{j}", "static", UNSCORED, steps, zero + box[0], zero + box[1],
                zero + box[2], zero, zero)  # fmt: skip
        n = sum(len(p) for p in parts["step"])
        dt_ns = round(scene.dt * NS_PER_S)
        t0, t1 = start * dt_ns, (start + L - 1) * dt_ns
        step = np.concatenate(parts["step"]).astype(np.int64)
        cols = {
            "observed": pa.array(step < w.history),
            "track_id": pa.array(np.concatenate(parts["tid"]), pa.string()),
            "object_type": pa.array(np.concatenate(parts["type"]), pa.string()),
            "object_category": pa.array(np.concatenate(parts["cat"])),
            "timestep": pa.array(step),
            "position_x": pa.array(np.concatenate(parts["x"])),
            "position_y": pa.array(np.concatenate(parts["y"])),
            "heading": pa.array(np.concatenate(parts["yaw"])),
            "velocity_x": pa.array(np.concatenate(parts["vx"])),
            "velocity_y": pa.array(np.concatenate(parts["vy"])),
            "scenario_id": pa.array([sid] * n, pa.string()),
            "start_timestamp": pa.array(np.full(n, t0, np.int64)),
            "end_timestamp": pa.array(np.full(n, t1, np.int64)),
            "num_timestamps": pa.array(np.full(n, L, np.int64)),
            "focal_track_id": pa.array([ids[focal]] * n, pa.string()),
            "city": pa.array([city(scene.level)] * n, pa.string()),
        }
        schema = SCHEMA
        if scene.scene_id is not None:
            schema = SCHEMA.append(SLICE_ID)
            cols["slice_id"] = pa.array([scene.scene_id] * n, pa.string())
        return pa.Table.from_arrays([cols[f.name] for f in schema], schema=schema)

    def index_files(self, entries: list[dict]) -> list[str]:
        return []

    def finish(self, out: Path, entries: list[dict]) -> None:
        return None


def city(level: int) -> str:
    """The ``city`` of a scenario: the level its map was drawn for."""
    return f"pemn-level{level}"
