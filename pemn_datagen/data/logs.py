"""Recorded episodes as replay logs (``sim.replay.ReplayLog``): read from a dataset's tables
(the map redrawn from its seed and checked against the recorded ``maps`` table), taken from
an in-memory :class:`~pemn_datagen.data.record.EpisodeBatch`, or replayed through the engine
and recorded again (:func:`record_replay`).

>>> logs = load_episodes(root, ["L1-test-pemn-0.0-1.0-000003"])
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from os import PathLike
from pathlib import Path

import numpy as np

from ..config import Spec, spec_dict_hash
from ..scenario import RoadMap, sample_map
from ..sim import codes
from ..sim.replay import Policy, ReplayDriver, ReplayError, ReplayLog
from .dataset import Dataset
from .manifest import DatasetError
from .record import EpisodeBatch

#: outcome string of the agents table -> engine status code
OUTCOME_CODES = {codes.OUTCOME_NAMES[c]: c for c in codes.ENDED}
_STEP_COLUMNS = ("x", "y", "yaw", "speed", "accel_cmd", "steer_cmd", "valid", "collided", "offroad")


def logs_from_batch(batch: EpisodeBatch) -> list[ReplayLog]:
    """The episodes of a recorded :class:`~pemn_datagen.data.record.EpisodeBatch` as logs
    (the rows each episode recorded, on its exact map)."""
    st = batch.steps
    logs = []
    for e in range(batch.num_episodes):
        T = int(batch.num_steps[e])
        pose = np.stack([st[c][e, :T] for c in ("x", "y", "yaw", "speed")], axis=-1)
        cmd = np.stack([st[c][e, :T] for c in ("accel_cmd", "steer_cmd")], axis=-1)
        present = batch.present[e].copy()
        logs.append(
            ReplayLog(
                episode_id=batch.episode_id[e],
                level=batch.level,
                split=batch.split,
                map=batch.maps[e],
                pose=pose.astype(np.float32),
                command=cmd.astype(np.float32),
                valid=st["valid"][e, :T].copy(),
                collided=st["collided"][e, :T].copy(),
                offroad=st["offroad"][e, :T].copy(),
                present=present,
                outcome=np.where(present, batch.outcome[e], codes.ABSENT).astype(np.int8),
                outcome_step=np.where(present, batch.outcome_step[e], -1).astype(np.int32),
                policy=list(batch.policy),
            )
        )
    return logs


def _open(root: str | PathLike[str], what: str = "episodes") -> Dataset:
    try:
        return Dataset(root, schema=False)
    except DatasetError as exc:
        raise ReplayError(f"{exc}: cannot read the dataset's {what}") from None


def dataset_spec(root: str | PathLike[str] | Dataset) -> Spec:
    """The spec a finished dataset was built from (its ``manifest.json``), checked against
    the manifest's spec hash (an edited spec is refused)."""
    from pydantic import ValidationError

    ds = root if isinstance(root, Dataset) else _open(root, "spec; pass spec=")
    path, doc = ds.paths.manifest, ds.manifest
    if spec_dict_hash(doc.get("spec")) != doc.get("spec_hash"):
        raise ReplayError(
            f"{path}: edited: its spec does not match its spec_hash (pemn-datagen verify)"
        )
    try:
        return Spec.model_validate(doc["spec"])
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        raise ReplayError(f"{path}: its spec is not valid here ({where}: {first['msg']})") from None


def load_episode(root: str | PathLike[str], episode_id: str, spec: Spec | None = None) -> ReplayLog:
    """One episode of the dataset at ``root`` (see :func:`load_episodes`)."""
    return load_episodes(root, [episode_id], spec)[0]


def load_episodes(
    root: str | PathLike[str], episode_ids: Sequence[str], spec: Spec | None = None
) -> list[ReplayLog]:
    """Episodes of the dataset at ``root`` as logs, in the order of ``episode_ids``.

    Reads only their rows from the files the manifest lists (polars filter pushdown: row
    groups whose episode_id statistics exclude them are skipped; only the files of the
    episodes' levels are opened). The map is
    re-drawn from the episode's map seed and level with ``spec`` (default: the dataset's own,
    from its manifest) and checked against the recorded ``maps`` table, feature by feature,
    in float32; a map that does not match raises :class:`ReplayError`.
    """
    import polars as pl

    root = Path(root)
    ids = [str(i) for i in episode_ids]
    if not ids:
        return []
    ds = _open(root)
    spec = spec if spec is not None else dataset_spec(ds)
    want = pl.col("episode_id").is_in(ids)

    def scan(table: str, levels: Sequence[int] | None = None) -> pl.LazyFrame:
        files = ds.files(table, levels)
        if not files:
            raise ReplayError(f"{root}: the manifest lists no {table} files")
        return pl.scan_parquet([str(p) for p in files], hive_partitioning=False).filter(want)

    try:
        eps = (
            scan("episodes")
            .select("episode_id", "level", "split", "map_seed", "num_steps", "dt")
            .collect()
        )
        found = {r["episode_id"]: r for r in eps.iter_rows(named=True)}
        missing = [i for i in ids if i not in found]
        if missing:
            raise ReplayError(f"{root}: no episode {missing[0]!r} in the dataset")
        levels = sorted({int(r["level"]) for r in found.values()})
        agents = (
            scan("agents", levels)
            .select(
                "episode_id",
                "agent_id",
                "present",
                "outcome",
                "outcome_step",
                "start_step",
                "policy",
            )
            .sort("episode_id", "agent_id")
            .collect()
        )
        steps = scan("steps", levels).select("episode_id", "step", "agent_id", *_STEP_COLUMNS)
        steps = steps.collect()
        maps = scan("maps", levels).select("episode_id", "kind", "feature_id", "xs", "ys")
        maps = maps.collect()
    except (OSError, pl.exceptions.PolarsError) as exc:
        raise ReplayError(f"{root}: cannot read the episodes' tables ({exc})") from exc
    by_agents = agents.partition_by("episode_id", as_dict=True)
    by_steps = steps.partition_by("episode_id", as_dict=True)
    by_maps = maps.partition_by("episode_id", as_dict=True)
    out = []
    for i in ids:
        ep = found[i]
        out.append(
            _episode_log(spec, ep, by_agents.get((i,)), by_steps.get((i,)), by_maps.get((i,)))
        )
    return out


def _episode_log(spec: Spec, ep: dict, agents, steps, maps) -> ReplayLog:
    """One episode's log from its rows of the four tables (polars frames)."""
    eid, level = ep["episode_id"], int(ep["level"])
    if agents is None or steps is None or maps is None:
        raise ReplayError(f"episode {eid!r}: rows missing from the agents, steps or maps table")
    try:
        lv = spec.level(level)
    except (KeyError, ValueError) as exc:
        raise ReplayError(f"episode {eid!r}: level {level} is not in the spec") from exc
    if not math.isclose(float(ep["dt"]), spec.engine.dt_s, rel_tol=1e-6):
        raise ReplayError(
            f"episode {eid!r}: dt {ep['dt']} s, the spec's engine steps {spec.engine.dt_s} s"
        )
    A = agents.height
    present = agents["present"].to_numpy().astype(np.bool_)
    start = agents["start_step"].to_numpy().astype(np.int32)
    m = sample_map(lv, spec.engine, int(ep["map_seed"]))
    if m.num_agents != A or not np.array_equal(m.start_step, start):
        raise ReplayError(
            f"episode {eid!r}: its agents (start steps {start.tolist()}) differ "
            f"from map seed {ep['map_seed']} of level {level}"
        )
    m = _replace_present(m, present)
    _check_map(eid, m, maps)
    T = int(ep["num_steps"])
    t = steps["step"].to_numpy().astype(np.int64)
    a = steps["agent_id"].to_numpy().astype(np.int64)
    if len(t) != T * int(present.sum()) or t.max(initial=0) >= T or a.max(initial=0) >= A:
        raise ReplayError(
            f"episode {eid!r}: {len(t)} step rows, expected {T} steps x "
            f"{int(present.sum())} present agents"
        )

    def grid(col: str, dtype) -> np.ndarray:
        g = np.zeros((T, A), dtype)
        g[t, a] = steps[col].to_numpy()
        return g

    pose = np.stack([grid(c, np.float32) for c in ("x", "y", "yaw", "speed")], axis=-1)
    cmd = np.stack([grid(c, np.float32) for c in ("accel_cmd", "steer_cmd")], axis=-1)
    names = agents["outcome"].to_list()
    outcome = np.array(
        [
            OUTCOME_CODES.get(n, codes.IN_PLAY) if p else codes.ABSENT
            for n, p in zip(names, present, strict=True)
        ],
        np.int8,
    )
    ostep = agents["outcome_step"].fill_null(-1).to_numpy().astype(np.int32)
    return ReplayLog(
        episode_id=eid,
        level=level,
        split=str(ep["split"]),
        map=m,
        pose=pose,
        command=cmd,
        valid=grid("valid", np.bool_),
        collided=grid("collided", np.bool_),
        offroad=grid("offroad", np.bool_),
        present=present,
        outcome=outcome,
        outcome_step=np.where(present, ostep, -1).astype(np.int32),
        policy=agents["policy"].to_list(),
    )


def _replace_present(m: RoadMap, present: np.ndarray) -> RoadMap:
    if np.array_equal(m.present, present):
        return m
    return dataclasses.replace(m, present=present.copy())


def _check_map(eid: str, m: RoadMap, rows) -> None:
    """Raise unless the re-drawn map's features equal the recorded maps rows in float32."""
    recorded = {
        (kind, int(fid)): (np.asarray(xs, np.float32), np.asarray(ys, np.float32))
        for kind, fid, xs, ys in rows.select("kind", "feature_id", "xs", "ys").iter_rows()
    }
    feats = m.features()
    same = len(feats) == len(recorded)
    for f in feats if same else ():
        got = recorded.get((f["kind"], int(f["feature_id"])))
        same = (
            got is not None
            and np.array_equal(np.asarray(f["xs"], np.float32), got[0])
            and np.array_equal(np.asarray(f["ys"], np.float32), got[1])
        )
        if not same:
            break
    if not same:
        raise ReplayError(
            f"episode {eid!r}: map seed {m.seed} of level {m.level} does not "
            "reproduce the recorded map (other spec, or an edited map)"
        )


# ---------------------------------------------------------------------------- engine
def record_replay(
    spec: Spec,
    logs: Sequence[ReplayLog],
    policy: Policy | None = None,
    agents: Sequence[int] | None = None,
    policy_name: str = "rule",
    alphas: object = np.nan,
    episode_ids: Sequence[str] | None = None,
    threads: int | None = None,
    lidar: bool = False,
) -> EpisodeBatch:
    """Record one episode per log with the recorder (:func:`~pemn_datagen.data.record.
    record`): ``agents`` of each log (default every present car) replayed, the other cars
    driven by ``policy``. The batch names the replayed slots' policy "replay" (those of
    ``agents``; with ``agents`` None, every slot) and keeps the logs' episode ids unless
    ``episode_ids`` are given."""
    from .record import record

    if not logs:
        raise ReplayError("record_replay: no logs")
    level, split = logs[0].level, logs[0].split
    if any(log.level != level or log.split != split for log in logs):
        raise ReplayError("record_replay: logs of several levels or splits; record each apart")
    A = logs[0].num_agents
    replayed = set(range(A)) if agents is None else {int(a) for a in agents}
    names = ["replay" if a in replayed else policy_name for a in range(A)]
    ids = [log.episode_id for log in logs] if episode_ids is None else list(episode_ids)
    return record(
        spec,
        level,
        split,
        [log.map for log in logs],
        ReplayDriver(logs, policy, agents),
        alphas,
        names,
        [""] * A,
        ids,
        threads=threads,
        lidar=lidar,
    )
