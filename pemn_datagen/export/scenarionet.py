"""ScenarioNet scenarios (MetaDrive's ``ScenarioDescription``), one per episode.

Each episode is one pickle ``<split>/sd_pemn_v<schema>_<episode_id>.pkl`` holding a dict of
native Python types and NumPy arrays: ``id``, ``version``, ``length`` (T, the episode's
steps), ``tracks`` (each car a ``VEHICLE``, each obstacle a ``TRAFFIC_BARRIER``; states of
length T, zero where not valid), ``dynamic_map_states`` (none: the road has no traffic
lights), ``map_features`` (one lane per direction with its boundaries, both road edges and
the centre line) and ``metadata`` (with ``scene_id``, the episode's counterfactual scene, None
for an ordinary episode). Every split folder is a ScenarioNet dataset of its own
(``dataset_summary.pkl``, ``dataset_mapping.pkl``); the export root's summary and mapping
cover every split, the way ScenarioNet combines datasets.

Frame: the dataset's map frame, right-handed, heading CCW from +x (ScenarioNet's
``"waymo"`` coordinate). The self-driving car (``sdc_id``) is the first car from the left
end, else the first car; every car is a track to predict. Pickles are the format: they are
written here, and should be read only from a source one trusts.
"""

from __future__ import annotations

import json
import pickle
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..data.schema import SCHEMA_VERSION
from ..io import atomic_output
from .base import Item
from .scenes import Car, Scene
from .tracks import car_row, obstacle_row

DATASET = "pemn"
VERSION = f"v{SCHEMA_VERSION}"
SUMMARY_FILE = "dataset_summary.pkl"
MAPPING_FILE = "dataset_mapping.pkl"
CAR_HEIGHT_M = 1.5  # not recorded (a 2-D engine): a nominal height
OBSTACLE_HEIGHT_M = 1.0
# MetaDrive type strings (metadrive.type.MetaDriveType)
VEHICLE, BARRIER = "VEHICLE", "TRAFFIC_BARRIER"
LANE, EDGE, CENTRE_LINE = (
    "LANE_SURFACE_STREET",
    "ROAD_EDGE_BOUNDARY",
    ("ROAD_LINE_BROKEN_SINGLE_YELLOW"),
)
# map feature ids
LANE_FORWARD, LANE_BACKWARD, EDGE_LEFT, EDGE_RIGHT, CENTRE = "1", "2", "3", "4", "5"
#: metadata keys whose values are sets in a scenario and tuples in a summary
_SET_KEYS = ("object_types", "num_traffic_light_types")


def file_name(scenario_id: str) -> str:
    """ScenarioNet's scenario file name, ``sd_<dataset>_<version>_<id>.pkl``."""
    return f"sd_{DATASET}_{VERSION}_{scenario_id}.pkl"


def _xyz(xy: np.ndarray) -> np.ndarray:
    return np.column_stack([xy, np.zeros(len(xy))]).astype(np.float32)


def sdc_index(scene: Scene) -> int:
    """The car index of the self-driving car: the first left car, else the first car."""
    for k, car in enumerate(scene.cars):
        if car.role == "left":
            return k
    return 0


def _car_track(scene: Scene, k: int, car: Car) -> dict:
    T = scene.num_steps
    valid = scene.valid[:, k].copy()
    m = valid.astype(np.float32)
    st = scene.state
    position = np.zeros((T, 3), np.float32)
    position[:, 0] = st["x"][:, k] * m
    position[:, 1] = st["y"][:, k] * m
    tid = str(car.agent_id)
    return {
        "type": VEHICLE,
        "state": {
            "position": position,
            "heading": st["yaw"][:, k] * m,
            "velocity": np.stack([st["vx"][:, k], st["vy"][:, k]], -1) * m[:, None],
            "length": np.float32(car.length) * m,
            "width": np.float32(car.width) * m,
            "height": np.float32(CAR_HEIGHT_M) * m,
            "valid": valid,
        },
        "metadata": {
            "type": VEHICLE,
            "object_id": tid,
            "track_length": T,
            "dataset": DATASET,
            **scene.labels(car),
        },
    }


def _obstacle_track(T: int, j: int, box: np.ndarray) -> dict:
    ones = np.ones(T, np.float32)
    tid = f"obstacle-{j}"
    return {
        "type": BARRIER,
        "state": {
            "position": np.tile(np.array([box[0], box[1], 0.0], np.float32), (T, 1)),
            "heading": np.float32(box[2]) * ones,
            "velocity": np.zeros((T, 2), np.float32),
            "length": np.float32(box[3]) * ones,
            "width": np.float32(box[4]) * ones,
            "height": np.float32(OBSTACLE_HEIGHT_M) * ones,
            "valid": np.ones(T, bool),
        },
        "metadata": {
            "type": BARRIER,
            "object_id": tid,
            "track_length": T,
            "dataset": DATASET,
            "obstacle_id": j,
        },  # fmt: skip
    }


def _lane(centre: np.ndarray, left: np.ndarray, right: np.ndarray, left_id: str,
          left_type: str, right_id: str, right_type: str) -> dict:  # fmt: skip
    """A lane in its direction of travel: the centre polyline between ``left`` and
    ``right`` boundaries (all (P, 2), in travel order)."""
    last = str(len(centre) - 1)

    def bound(fid: str, kind: str) -> list[dict]:
        return [{"lane_start_index": "0", "lane_end_index": last, "boundary_type": kind,
                 "boundary_feature_id": fid}]  # fmt: skip

    width = np.stack([np.hypot(*(left - centre).T), np.hypot(*(right - centre).T)], -1)
    return {
        "type": LANE,
        "polyline": _xyz(centre),
        "polygon": _xyz(np.concatenate([left, right[::-1]])),
        "width": width.astype(np.float32),
        "interpolating": False,
        "entry_lanes": [],
        "exit_lanes": [],
        "left_boundaries": bound(left_id, left_type),
        "right_boundaries": bound(right_id, right_type),
        "left_neighbor": [],
        "right_neighbor": [],
    }


def map_features(scene: Scene) -> dict:
    """Both lanes (the +s lane at d < 0, the -s lane at d > 0, each between the centre line
    and a road edge), the two road edges and the centre line."""
    r = scene.road
    c = r.centerline.astype(np.float64)
    fwd_centre = (c + r.right_edge) / 2
    back_centre = ((c + r.left_edge) / 2)[::-1]
    return {
        LANE_FORWARD: _lane(fwd_centre, c, r.right_edge, CENTRE, CENTRE_LINE, EDGE_RIGHT, EDGE),
        LANE_BACKWARD: _lane(
            back_centre, c[::-1], r.left_edge[::-1], CENTRE, CENTRE_LINE, EDGE_LEFT, EDGE
        ),  # fmt: skip
        EDGE_LEFT: {"type": EDGE, "polyline": _xyz(r.left_edge)},
        EDGE_RIGHT: {"type": EDGE, "polyline": _xyz(r.right_edge)},
        CENTRE: {"type": CENTRE_LINE, "polyline": _xyz(r.centerline)},
    }


def _object_summary(tid: str, track: dict) -> dict:
    st = track["state"]
    pos = st["position"][st["valid"]][:, :2].astype(np.float64)
    run = 0
    for v in st["valid"]:
        if v:
            run += 1
        elif run:
            break
    return {
        "type": track["type"],
        "object_id": tid,
        "track_length": len(st["valid"]),
        "moving_distance": float(np.hypot(*np.diff(pos, axis=0).T).sum()) if len(pos) else 0.0,
        "valid_length": int(st["valid"].sum()),
        "continuous_valid_length": run,
    }


def _number_summary(tracks: dict, features: dict, objects: dict) -> dict:
    each: dict[str, int] = {}
    moving: dict[str, int] = {}
    for tid, tr in tracks.items():
        each[tr["type"]] = each.get(tr["type"], 0) + 1
        if objects[tid]["moving_distance"] > 1:
            moving[tr["type"]] = moving.get(tr["type"], 0) + 1
    return {
        "num_objects": len(tracks),
        "object_types": set(each),
        "num_objects_each_type": each,
        "num_moving_objects": sum(moving.values()),
        "num_moving_objects_each_type": moving,
        "num_traffic_lights": 0,
        "num_traffic_light_types": set(),
        "num_traffic_light_each_step": {},
        "num_map_features": len(features),
        "map_height_diff": 0.0,
    }


def scenario(scene: Scene) -> dict:
    """The ScenarioNet scenario of one episode (see the module docstring)."""
    T = scene.num_steps
    tracks = {str(c.agent_id): _car_track(scene, k, c) for k, c in enumerate(scene.cars)}
    for j, box in enumerate(scene.road.obstacle_boxes()):
        tracks[f"obstacle-{j}"] = _obstacle_track(T, j, box)
    features = map_features(scene)
    car_ids = [str(c.agent_id) for c in scene.cars]
    sdc = car_ids[sdc_index(scene)] if car_ids else None
    order = list(tracks)
    objects = {tid: _object_summary(tid, tr) for tid, tr in tracks.items()}
    metadata = {
        "id": scene.episode_id,
        "scenario_id": scene.episode_id,
        "dataset": DATASET,
        "version": VERSION,
        "source_file": scene.episode_id,
        "ts": scene.t.astype(np.float32),
        "metadrive_processed": False,
        "coordinate": "waymo",
        "sdc_id": sdc,
        "sdc_track_index": order.index(sdc) if sdc is not None else None,
        "track_length": T,
        "tracks_to_predict": {
            tid: {
                "track_index": order.index(tid),
                "track_id": tid,
                "difficulty": 0,
                "object_type": VEHICLE,
            }
            for tid in car_ids
        },  # fmt: skip
        "objects_of_interest": car_ids,
        "level": scene.level,
        "split": scene.split,
        "map_seed": scene.map_seed,
        "dt": scene.dt,
        "yielder": None if scene.yielder is None else str(scene.yielder),
        "scene_id": scene.scene_id,
        "object_summary": objects,
        "number_summary": _number_summary(tracks, features, objects),
    }
    return {
        "id": scene.episode_id,
        "version": VERSION,
        "length": T,
        "tracks": tracks,
        "dynamic_map_states": {},
        "map_features": features,
        "metadata": metadata,
    }


def to_summary(value: object) -> object:
    """A scenario's metadata as ScenarioNet's summary holds it: arrays as lists, sets as
    tuples (recursively; a new object)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (set, frozenset)):
        return tuple(sorted(value))
    if isinstance(value, Mapping):
        return {k: to_summary(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_summary(v) for v in value]
    return value


def _from_record(summary: dict) -> dict:
    """A summary read back from JSON (lists everywhere) with ScenarioNet's tuples."""
    out = dict(summary)
    ns = dict(out.get("number_summary") or {})
    for k in _SET_KEYS:
        if k in ns:
            ns[k] = tuple(ns[k])
    out["number_summary"] = ns
    return out


def _dump(obj: object, dest: Path) -> None:
    with open(dest, "wb") as f:
        pickle.dump(obj, f, protocol=4)


class ScenarioNetFormat:
    """ScenarioNet scenarios, one per episode (see the module docstring)."""

    name = "scenarionet"

    def options(self) -> dict:
        return {"version": VERSION}

    def items(self, scene: Scene) -> list[Item]:
        sd = scenario(scene)
        sid = scene.episode_id
        sdc = sdc_index(scene)
        T = scene.num_steps
        rows = [car_row(scene, c, sid, str(c.agent_id), k == sdc, 0, T)
                for k, c in enumerate(scene.cars)]  # fmt: skip
        for j, box in enumerate(scene.road.obstacle_boxes()):
            rows.append(obstacle_row(scene, box, sid, f"obstacle-{j}", 0, T))
        return [Item(
            scenario_id=sid, path=f"{scene.split}/{file_name(sid)}", is_dir=False, tracks=rows,
            write=lambda dest: _dump(sd, dest), summary=to_summary(sd["metadata"]),
        )]  # fmt: skip

    def index_files(self, entries: list[dict]) -> list[str]:
        splits = sorted({e["path"].split("/")[0] for e in entries})
        names = (SUMMARY_FILE, MAPPING_FILE)
        return [*names, *(f"{s}/{n}" for s in splits for n in names)]

    def finish(self, out: Path, entries: list[dict]) -> None:
        """The summary and mapping of every split folder and of the root (whose mapping
        points each scenario file at its split folder)."""
        by_split: dict[str, dict[str, dict]] = {}
        for e in sorted(entries, key=lambda e: e["path"]):
            split, name = e["path"].split("/", 1)
            # every summary as its shard record holds it (JSON), whether this run made it
            # or read it back: the pickles are then the same bytes for a resumed export
            record = json.loads(json.dumps(e["summary"]))
            by_split.setdefault(split, {})[name] = _from_record(record)
        root_summary: dict[str, dict] = {}
        root_mapping: dict[str, str] = {}
        for split, summary in by_split.items():
            _write(out / split / SUMMARY_FILE, summary)
            _write(out / split / MAPPING_FILE, dict.fromkeys(summary, ""))
            root_summary.update(summary)
            root_mapping.update(dict.fromkeys(summary, split))
        _write(out / SUMMARY_FILE, root_summary)
        _write(out / MAPPING_FILE, root_mapping)


def _write(path: Path, obj: object) -> None:
    with atomic_output(path, durable=False) as tmp:
        _dump(obj, tmp)
