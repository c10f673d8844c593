"""The sidecar table of an export (``tracks.parquet`` at its root): one row per (scenario,
track) with what the target format cannot hold: personality, policy, outcome, who gave way,
box sizes, the counterfactual scene, and where the scenario lies in its episode.

Join it to a scenario on ``scenario_id`` and ``track_id`` (the ids the format uses).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from ..io import atomic_output
from .scenes import Car, Scene

FILE = "tracks.parquet"


def _f(name: str, type_: pa.DataType, unit: str, description: str, null: bool = False):
    meta = {b"unit": unit.encode(), b"description": description.encode()}
    return pa.field(name, type_, nullable=null, metadata=meta)


S, I32, F32, B = pa.string(), pa.int32(), pa.float32(), pa.bool_()
SCHEMA = pa.schema(
    [
        _f("scenario_id", S, "", "the scenario's id in the exported format"),
        _f("track_id", S, "", "the track's id in the scenario"),
        _f("kind", S, "", '"car" or "obstacle"'),
        _f("episode_id", S, "", "the source episode"),
        _f("agent_id", I32, "", "the car's agent id in the source episode", True),
        _f("level", I32, "", "curriculum level"),
        _f("split", S, "", "train / val / test"),
        _f("scene_id", S, "", "the counterfactual scene; null for an ordinary episode", True),
        _f("focal", B, "", "the scenario's focal track (AV2) or self-driving car (ScenarioNet)"),
        _f("role", S, "", '"left" (drives +s) or "right"', True),
        _f("alpha", F32, "", "personality weight on the own reward", True),
        _f("beta", F32, "", "1 - alpha, weight on the others' reward", True),
        _f("policy", S, "", 'policy kind: "pemn", "ippo", "mappo", "mfpo", "rule", ...', True),
        _f("checkpoint", S, "", "checkpoint id of the policy", True),
        _f("outcome", S, "", "goal / collision / offroad / deadlock / timeout", True),
        _f("outcome_step", I32, "step", "episode step of the outcome", True),
        _f("yielded", B, "", "this car gave way (null: no yield found, or an obstacle)", True),
        _f("length", F32, "m", "box length"),
        _f("width", F32, "m", "box width"),
        _f("start_step", I32, "step", "episode step of the scenario's first timestep"),
        _f("num_timestamps", I32, "1", "timesteps in the scenario"),
    ],
    metadata={b"pemn_datagen.table": b"export_tracks"},
)


def car_row(scene: Scene, car: Car, scenario_id: str, track_id: str, focal: bool,
            start_step: int, num_timestamps: int) -> dict:  # fmt: skip
    return {
        "scenario_id": scenario_id,
        "track_id": track_id,
        "kind": "car",
        "episode_id": scene.episode_id,
        "level": scene.level,
        "split": scene.split,
        "scene_id": scene.scene_id,
        "focal": focal,
        **scene.labels(car),
        "length": car.length,
        "width": car.width,
        "start_step": start_step,
        "num_timestamps": num_timestamps,
    }


def obstacle_row(scene: Scene, box: Sequence[float], scenario_id: str, track_id: str,
                 start_step: int, num_timestamps: int) -> dict:  # fmt: skip
    none = dict.fromkeys(("agent_id", "role", "alpha", "beta", "policy", "checkpoint",
                          "outcome", "outcome_step", "yielded"))  # fmt: skip
    return {
        **none,
        "scenario_id": scenario_id,
        "track_id": track_id,
        "kind": "obstacle",
        "episode_id": scene.episode_id,
        "level": scene.level,
        "split": scene.split,
        "scene_id": scene.scene_id,
        "focal": False,
        "length": float(box[3]),
        "width": float(box[4]),
        "start_step": start_step,
        "num_timestamps": num_timestamps,
    }


def write_tracks(rows: list[dict], path: str | os.PathLike[str]) -> Path:
    """Write the sidecar rows (sorted by scenario, then track) atomically to ``path``."""
    rows = sorted(rows, key=lambda r: (r["scenario_id"], r["kind"] != "car", r["track_id"]))
    table = pa.Table.from_pylist(rows, schema=SCHEMA)
    path = Path(path)
    with atomic_output(path, durable=False) as tmp:
        pq.write_table(table, tmp, compression="zstd", use_dictionary=True)
    return path
