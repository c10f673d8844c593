"""Log-replay traffic: drive cars of the engine from recorded trajectories.

A :class:`ReplayLog` is one recorded episode: its map and, per agent slot, the poses,
commands, flags and outcome of the dataset's ``steps`` and ``agents`` tables. Read one from
a dataset with :func:`load_episode` (or :func:`load_episodes`), or take them from an
in-memory :class:`~pemn_datagen.data.record.EpisodeBatch` with :func:`logs_from_batch`.

>>> logs = load_episodes(root, ["L1-test-pemn-0.0-1.0-000003"])
>>> eng.reset(maps=[log.map for log in logs])
>>> for e, log in enumerate(logs):
...     apply(eng, e, log, agents=[1])   # car 1 follows its log; car 0 is the ego
>>> out = eng.step(policy(eng))          # the actions of car 1 are ignored

The ego takes the start and goal of the recorded car of its slot and is driven by a policy;
the replayed cars follow their logs exactly, end as their logs ended, and are bodies the
ego can collide with (such a collision counts for the ego only). :class:`ReplayDriver` does
the installing from inside any rollout loop that takes an actor (``record``,
``run_episodes``); :func:`record_replay` records a replayed batch with the recorder.

The dataset stores poses in float32 with yaw wrapped to [-pi, pi); :meth:`ReplayLog.kin`
turns them into engine poses that the recorder writes back bit for bit, so replaying every
car of an episode reproduces its ``steps`` rows and outcomes exactly: x, y, yaw, speed,
accel, the commands and the flags bit for bit; the columns the recorder derives from the
engine's float64 state (vx, vy, yaw_rate, s, d) to float32 rounding (the log holds no more).
"""

from __future__ import annotations

import dataclasses
import math
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..scenario import RoadMap, sample_map
from ..spec import Spec
from . import kernels as K
from .engine import NarrowRoadEngine

if TYPE_CHECKING:
    from ..data.record import EpisodeBatch

Policy = Callable[[NarrowRoadEngine], np.ndarray]

#: outcome string of the agents table -> engine status code
OUTCOME_CODES = {
    K.OUTCOME_NAMES[c]: c for c in (K.GOAL, K.COLLISION, K.OFFROAD, K.DEADLOCK, K.TIMEOUT)
}
_STEP_COLUMNS = ("x", "y", "yaw", "speed", "accel_cmd", "steer_cmd", "valid", "collided", "offroad")


class ReplayError(ValueError):
    """A log that cannot be replayed as asked (unknown episode, map not reproducible, ...)."""


@dataclass
class ReplayLog:
    """One recorded episode, per agent slot (T = recorded steps, A = agent slots).

    Row t is the state after t engine steps, as in the ``steps`` table; rows of an absent
    car are zeros.
    """

    episode_id: str
    level: int
    split: str
    map: RoadMap  # the episode's map (present and start steps as recorded)
    pose: np.ndarray  # (T, A, 4) float32 x, y, yaw (wrapped to [-pi, pi)), speed
    command: np.ndarray  # (T, A, 2) float32 accel_cmd [m/s^2], steer_cmd [rad] from row t
    valid: np.ndarray  # (T, A) bool
    collided: np.ndarray  # (T, A) bool
    offroad: np.ndarray  # (T, A) bool
    present: np.ndarray  # (A,) bool
    outcome: np.ndarray  # (A,) int8 status code (GOAL ... TIMEOUT; ABSENT if absent)
    outcome_step: np.ndarray  # (A,) int32 (-1 if none)
    policy: list[str] = field(default_factory=list)  # (A,) the policy that drove each slot

    @property
    def num_steps(self) -> int:
        return self.pose.shape[0]

    @property
    def num_agents(self) -> int:
        return self.pose.shape[1]

    def kin(self, agent: int) -> np.ndarray:
        """Agent ``agent``'s poses as engine state (T, 4) float64.

        A recorded yaw is float32 of the engine's yaw wrapped to [-pi, pi); float32(pi) lies
        just outside that interval, so a yaw recorded as +-float32(pi) is moved inside it
        (by < 1e-6 rad) to one that the recorder wraps and rounds back to the same float32.
        """
        out = self.pose[:, agent].astype(np.float64)
        yaw = out[:, 2]
        yaw[(yaw < -math.pi) & (yaw >= -math.pi - 1e-6)] = -math.pi
        yaw[(yaw > math.pi) & (yaw <= math.pi + 1e-6)] = math.pi - 1e-9
        return out


# ---------------------------------------------------------------------------- sources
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
                outcome=np.where(present, batch.outcome[e], K.ABSENT).astype(np.int8),
                outcome_step=np.where(present, batch.outcome_step[e], -1).astype(np.int32),
                policy=list(batch.policy),
            )
        )
    return logs


def dataset_spec(root: str | PathLike[str]) -> Spec:
    """The spec a finished dataset was built from (its ``manifest.json``), checked against
    the manifest's spec hash (an edited spec is refused)."""
    from pydantic import ValidationError

    from ..data.manifest import DatasetError, read_manifest
    from ..spec import spec_dict_hash

    path = Path(root) / "manifest.json"
    try:
        doc = read_manifest(root)
    except DatasetError as exc:
        raise ReplayError(f"{exc}: cannot read the dataset's spec; pass spec=") from None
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

    Reads only their rows (polars filter pushdown: row groups whose episode_id statistics
    exclude them are skipped; only the episodes' level partitions are opened). The map is
    re-drawn from the episode's map seed and level with ``spec`` (default: the dataset's own,
    from its manifest) and checked against the recorded ``maps`` table, feature by feature,
    in float32; a map that does not match raises :class:`ReplayError`.
    """
    import polars as pl

    root = Path(root)
    ids = [str(i) for i in episode_ids]
    if not ids:
        return []
    spec = spec if spec is not None else dataset_spec(root)
    want = pl.col("episode_id").is_in(ids)

    def scan(table: str, levels: Sequence[int] | None = None) -> pl.LazyFrame:
        # finished files only (a temp file of a running build is "<name>.parquet.tmp-..."),
        # of the given level partitions (every table but episodes has no level column)
        parts = ["level=*"] if levels is None else [f"level={lv}" for lv in levels]
        files = [str(root / table / p / "*.parquet") for p in parts]
        return pl.scan_parquet(files, hive_partitioning=False).filter(want)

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
            OUTCOME_CODES.get(n, K.IN_PLAY) if p else K.ABSENT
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
def apply(
    eng: NarrowRoadEngine, env: int, log: ReplayLog, agents: Sequence[int] | None = None
) -> list[int]:
    """Replay ``agents`` (default: every present car) of ``log`` in env ``env``, which must
    have just been reset on the log's map. Returns the replayed agent slots."""
    if eng.level != log.level or eng.num_agents != log.num_agents:
        raise ReplayError(
            f"apply: log {log.episode_id!r} is of level {log.level} with "
            f"{log.num_agents} agents; the engine runs level {eng.level} with "
            f"{eng.num_agents}"
        )
    slots = [int(a) for a in (np.flatnonzero(log.present) if agents is None else agents)]
    for a in slots:
        if not 0 <= a < log.num_agents or not log.present[a]:
            raise ReplayError(f"apply: car {a} is not present in log {log.episode_id!r}")
        start = eng.spawn[env, a, :2].astype(np.float32)
        if not np.allclose(start, log.pose[0, a, :2], rtol=0.0, atol=1e-3):
            raise ReplayError(
                f"apply: env {env} is not on the map of log "
                f"{log.episode_id!r}: car {a} starts at {start.tolist()}, its "
                f"log at {log.pose[0, a, :2].tolist()}"
            )
        eng.set_replay(
            env, a, log.kin(a), int(log.outcome[a]), int(log.outcome_step[a]), log.command[:, a]
        )
    return slots


class ReplayDriver:
    """An actor (engine -> actions) for rollout loops: on its first call on an engine it
    replays ``logs[e]`` in env e (``agents`` of each, default every present car); then it
    returns ``policy``'s actions (zeros without one) for the cars that are not replayed.

    The engine must have been reset on ``[log.map for log in logs]`` and not stepped yet;
    replay ends with each env's episode (an auto-reset does not re-install it).
    """

    def __init__(
        self,
        logs: Sequence[ReplayLog],
        policy: Policy | None = None,
        agents: Sequence[int] | None = None,
    ):
        self.logs = list(logs)
        self.policy = policy
        self.agents = None if agents is None else [int(a) for a in agents]
        self._engine: weakref.ref | None = None
        self._zeros: np.ndarray | None = None

    def install(self, eng: NarrowRoadEngine) -> None:
        if len(self.logs) != eng.num_envs:
            raise ReplayError(f"ReplayDriver: {len(self.logs)} logs for {eng.num_envs} envs")
        for e, log in enumerate(self.logs):
            apply(eng, e, log, self.agents)
        self._engine = weakref.ref(eng)

    def __call__(self, eng: NarrowRoadEngine) -> np.ndarray:
        if self._engine is None or self._engine() is not eng:
            self.install(eng)
        if self.policy is not None:
            return self.policy(eng)
        shape = (eng.num_envs, eng.num_agents, 2)
        if self._zeros is None or self._zeros.shape != shape:
            self._zeros = np.zeros(shape, np.float32)
        return self._zeros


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
    from ..data.record import record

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
