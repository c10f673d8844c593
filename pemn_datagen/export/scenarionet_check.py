"""A check of ScenarioNet scenarios and dataset indexes against MetaDrive's documented
``ScenarioDescription`` schema, for where MetaDrive itself is not installed (its
``ScenarioDescription.sanity_check`` asks the same and more where it is).

:func:`scenario_problems` lists every problem of one scenario dict, :func:`index_problems`
those of a dataset folder's summary and mapping; an empty list means it conforms.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

FIRST_LEVEL = ("id", "version", "length", "tracks", "dynamic_map_states", "map_features",
               "metadata")  # fmt: skip
#: the native types a scenario may hold (so that unpickling needs nothing but NumPy)
NATIVE = (int, float, str, np.ndarray, dict, list, tuple, type(None), set)
#: object types MetaDrive knows (metadrive.type.MetaDriveType)
OBJECT_TYPES = ("VEHICLE", "PEDESTRIAN", "CYCLIST", "OTHER", "TRAFFIC_LIGHT",
                "TRAFFIC_BARRIER", "TRAFFIC_CONE", "TRAFFIC_OBJECT", "GROUND", "INVISIBLE_WALL",
                "BUILDING")  # fmt: skip
LANE_TYPES = ("LANE_SURFACE_STREET", "LANE_SURFACE_UNSTRUCTURE", "LANE_UNKNOWN",
              "LANE_FREEWAY", "LANE_BIKE_LANE")  # fmt: skip
#: state arrays and their trailing shapes (length first)
STATE_SHAPES = {"position": (3,), "heading": (), "velocity": (2,), "length": (), "width": (),
                "height": (), "valid": ()}  # fmt: skip
METADATA_REQUIRED = ("metadrive_processed", "coordinate", "ts")


def _types(obj: object, where: str, out: list[str]) -> None:
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, str):
                out.append(f"{where}: key {k!r} is not a string")
            _types(v, f"{where}.{k}", out)
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _types(v, f"{where}[{i}]", out)
    if isinstance(obj, bool):
        return
    if not isinstance(obj, NATIVE) or isinstance(obj, np.generic):
        out.append(f"{where}: {type(obj).__name__} is not a native type")


def _track_problems(tid: str, tr: object, T: int) -> list[str]:
    at = f"tracks.{tid}"
    if not isinstance(tr, dict) or not {"type", "state", "metadata"} <= set(tr):
        return [f"{at}: needs type, state and metadata"]
    out = []
    if tr["type"] not in OBJECT_TYPES:
        out.append(f"{at}.type: {tr['type']!r} is not a MetaDrive object type")
    st = tr["state"]
    if not isinstance(st, dict):
        return out + [f"{at}.state: not a dict"]
    for key, tail in STATE_SHAPES.items():
        a = st.get(key)
        if not isinstance(a, np.ndarray):
            out.append(f"{at}.state.{key}: missing or not an array")
        elif a.shape != (T, *tail):
            out.append(f"{at}.state.{key}: shape {a.shape}, expected {(T, *tail)}")
    for key, a in st.items():
        if isinstance(a, np.ndarray) and a.ndim not in (1, 2):
            out.append(f"{at}.state.{key}: {a.ndim} dimensions (1 or 2)")
    valid = st.get("valid")
    if isinstance(valid, np.ndarray) and valid.shape == (T,):
        if valid.dtype != bool:
            out.append(f"{at}.state.valid: dtype {valid.dtype}, expected bool")
        if not valid.any():
            out.append(f"{at}.state.valid: never valid")
        for key, a in st.items():
            if key == "valid" or not isinstance(a, np.ndarray) or len(a) != T:
                continue
            junk = a[~valid.astype(bool)]
            if key == "position":
                junk = junk[..., :2]
            if np.abs(junk).sum() >= 1e-2:
                out.append(f"{at}.state.{key}: non-zero where not valid")
    md = tr["metadata"]
    if not isinstance(md, dict):
        return out + [f"{at}.metadata: not a dict"]
    if md.get("object_id") != tid:
        out.append(f"{at}.metadata.object_id: {md.get('object_id')!r}, expected {tid!r}")
    if md.get("type") != tr["type"]:
        out.append(f"{at}.metadata.type: {md.get('type')!r}, expected {tr['type']!r}")
    return out


def _feature_problems(fid: str, f: object) -> list[str]:
    at = f"map_features.{fid}"
    if not isinstance(f, dict) or "type" not in f:
        return [f"{at}: needs a type"]
    out = []
    line = f.get("polyline")
    if f["type"] in LANE_TYPES and line is None:
        out.append(f"{at}: a lane needs its centre polyline")
    for key in ("polyline", "polygon"):
        a = f.get(key)
        if a is not None and (not isinstance(a, np.ndarray) or a.ndim != 2 or a.shape[1] not in
                              (2, 3) or len(a) < 2):  # fmt: skip
            out.append(f"{at}.{key}: expected an array of 2 or more points (N, 2 or 3)")
    poly = f.get("polygon")
    arrays = isinstance(line, np.ndarray) and isinstance(poly, np.ndarray)
    if arrays and line.ndim == poly.ndim == 2:
        gap = np.linalg.norm(line[:, :2].mean(0) - poly[:, :2].mean(0))
        if gap >= 100:
            out.append(f"{at}: polyline and polygon centroids {gap:.0f} m apart")
    return out


def scenario_problems(sd: object) -> list[str]:
    """Every way ``sd`` departs from the schema (empty: it conforms)."""
    if not isinstance(sd, dict):
        return [f"scenario: a {type(sd).__name__}, expected a dict"]
    missing = [k for k in FIRST_LEVEL if k not in sd]
    if missing:
        return [f"scenario: missing keys {missing}"]
    out: list[str] = []
    _types(sd, "scenario", out)
    T = sd["length"]
    if isinstance(T, bool) or not isinstance(T, int) or T < 1:
        return out + [f"length: {T!r} is not a positive int"]
    tracks = sd["tracks"]
    if not isinstance(tracks, dict):
        return out + ["tracks: not a dict"]
    for tid, tr in tracks.items():
        out += _track_problems(tid, tr, T)
    if not isinstance(sd["dynamic_map_states"], dict):
        out.append("dynamic_map_states: not a dict")
    feats = sd["map_features"]
    if not isinstance(feats, dict):
        out.append("map_features: not a dict")
    else:
        for fid, f in feats.items():
            out += _feature_problems(fid, f)
        for fid, f in feats.items():
            for side in ("left_boundaries", "right_boundaries"):
                for b in f.get(side, []) if isinstance(f, dict) else []:
                    if b.get("boundary_feature_id") not in feats:
                        out.append(f"map_features.{fid}.{side}: unknown feature "
                                   f"{b.get('boundary_feature_id')!r}")  # fmt: skip
    md = sd["metadata"]
    if not isinstance(md, dict):
        return out + ["metadata: not a dict"]
    for k in METADATA_REQUIRED:
        if k not in md:
            out.append(f"metadata: missing {k}")
    ts = md.get("ts")
    if isinstance(ts, np.ndarray) and ts.shape != (T,):
        out.append(f"metadata.ts: shape {ts.shape}, expected {(T,)}")
    if "sdc_id" in md and md["sdc_id"] not in tracks:
        out.append(f"metadata.sdc_id: {md['sdc_id']!r} is not a track")
    for tid in md.get("tracks_to_predict", {}) or {}:
        if tid not in tracks:
            out.append(f"metadata.tracks_to_predict: {tid!r} is not a track")
    for tid in md.get("objects_of_interest", []) or []:
        if tid not in tracks:
            out.append(f"metadata.objects_of_interest: {tid!r} is not a track")
    return out


def index_problems(folder: str | Path, summary: object, mapping: object) -> list[str]:
    """Problems of a dataset folder's ``dataset_summary.pkl`` and ``dataset_mapping.pkl``
    (already loaded): every summarised scenario mapped, named ``sd_*.pkl`` and present at
    ``folder / mapping[name] / name``."""
    folder = Path(folder)
    if not isinstance(summary, Mapping) or not isinstance(mapping, Mapping):
        return ["summary and mapping must be dicts"]
    out = []
    for name in summary:
        if not (isinstance(name, str) and name.startswith("sd_") and name.endswith(".pkl")):
            out.append(f"summary: {name!r} is not a scenario file name (sd_*.pkl)")
        elif name not in mapping:
            out.append(f"mapping: no entry for {name}")
        elif not (folder / str(mapping[name]) / name).is_file():
            out.append(f"{folder / str(mapping[name]) / name}: missing")
    extra = set(mapping) - set(summary)
    if extra:
        out.append(f"mapping: {len(extra)} files not in the summary")
    return out
