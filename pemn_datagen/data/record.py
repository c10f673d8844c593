"""Record episodes from the batched engine into dense arrays: the one thing the Parquet
and MCAP writers, the labels and the report read.

An :class:`EpisodeBatch` holds E episodes of one level and split, each with A agents and
T + 1 recorded steps (step 0 is the state after reset; the last row of an episode is the
step on which its last car finished). Arrays are padded to the longest episode; ``valid``
tells which rows are real.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..config import Spec
from ..jit import njit
from ..scenario import RoadMap
from ..sim import kernels as K
from ..sim.engine import NarrowRoadEngine

# per-(episode, step, agent) float32 columns, in the order of the ``steps`` table
FLOAT_COLUMNS = (
    "x",
    "y",
    "yaw",
    "speed",
    "vx",
    "vy",
    "accel",
    "yaw_rate",
    "accel_cmd",
    "steer_cmd",
    "s",
    "d",
)
BOOL_COLUMNS = ("collided", "offroad", "valid")
# where _snapshot writes each column (compile-time constants of the kernel)
_X, _Y, _YAW, _SPEED, _VX, _VY, _ACCEL, _YAW_RATE, _S, _D = (
    FLOAT_COLUMNS.index(c)
    for c in ("x", "y", "yaw", "speed", "vx", "vy", "accel", "yaw_rate", "s", "d")
)
_ACCEL_CMD, _STEER_CMD = FLOAT_COLUMNS.index("accel_cmd"), FLOAT_COLUMNS.index("steer_cmd")
_COLLIDED, _OFFROAD, _VALID = (BOOL_COLUMNS.index(c) for c in BOOL_COLUMNS)


@dataclass
class EpisodeBatch:
    """E recorded episodes of one level and split (shapes in the comments).

    Step columns (``steps[name]``, (E, T1, A), T1 = longest episode + 1):
        x, y, yaw [m, m, rad CCW from +x, wrapped to [-pi, pi)] vehicle centre, map frame;
        speed [m/s]; vx, vy [m/s] velocity of the centre (bicycle model: speed along
        yaw + slip angle of the applied steering); accel [m/s^2] and yaw_rate [rad/s]
        the rates the model applied over the step that led here; accel_cmd, steer_cmd
        [m/s^2, rad] the command applied from this step to the next (0 on an agent's last
        row); s [m] along the agent's own route (0 at its own end), d [m] signed lateral
        offset from the centreline (+ to the left of the +s direction);
        collided, offroad: the event happened on this step; valid: the car is on the road
        on this step (false before its start delay ends, after it reached its goal, for an
        absent car and for padding). A crashed car stays valid: it stays a body.
    """

    level: int
    split: str
    episode_id: list[str]  # (E,) unique across a dataset
    map_seed: np.ndarray  # (E,) int64
    maps: list[RoadMap]  # (E,)
    num_steps: np.ndarray  # (E,) int32: recorded steps (rows) of each episode
    steps: dict[str, np.ndarray]  # see the class docstring
    length: np.ndarray  # (E, A) float32 [m]
    width: np.ndarray  # (E, A) float32 [m]
    role: np.ndarray  # (A,) "left" / "right"
    present: np.ndarray  # (E, A) bool
    alpha: np.ndarray  # (E, A) float32, NaN for a policy without personality
    policy: list[str]  # (A,) policy kind driving each agent slot
    checkpoint: list[str]  # (A,) checkpoint id ("" for none)
    outcome: np.ndarray  # (E, A) int8 engine status code at the end (GOAL ... TIMEOUT)
    outcome_step: np.ndarray  # (E, A) int32 step of the outcome (-1 if none)
    dt: float
    labels: dict[str, np.ndarray] = field(default_factory=dict)  # see episode_labels()
    scene_id: list[str | None] | None = None  # (E,) counterfactual scene (None: ordinary)

    @property
    def num_episodes(self) -> int:
        return len(self.episode_id)

    @property
    def num_agents(self) -> int:
        return self.present.shape[1]

    def agent_steps(self) -> int:
        """Rows on which a car was driving (valid and not yet crashed or off the road)."""
        steps = np.arange(self.steps["valid"].shape[1])[None, :, None]
        ended = (self.outcome_step[:, None, :] >= 0) & (steps > self.outcome_step[:, None, :])
        return int((self.steps["valid"] & ~ended).sum())


@njit(cache=True)
def _snapshot(t, live, kin, applied, cl, cs, n_seg, seg, direction, length, status,
              outcome_step, collided, offroad, half_l, lidar_range, obs, cols, flags,
              lidar):  # fmt: skip
    """Record step ``t`` of the envs with ``live[e]`` into ``cols`` (F, E, T1, A) float32 (the
    order of FLOAT_COLUMNS) and ``flags`` (B, E, T1, A) bool (the order of BOOL_COLUMNS),
    and, when t > 0, the commands that led from t-1 to t on row t-1; ``lidar``
    (E, T1, A, rays) is filled when it has any rays."""
    for e in range(kin.shape[0]):
        if not live[e]:
            continue
        for a in range(kin.shape[1]):
            st = status[e, a]
            if t > 0:
                # the command from step t-1 to t belongs to row t-1, if the car was on the
                # road there and has started
                if st != K.PENDING and flags[_VALID, e, t - 1, a]:
                    cols[_ACCEL_CMD, e, t - 1, a] = applied[e, a, 0]
                    cols[_STEER_CMD, e, t - 1, a] = applied[e, a, 1]
                else:
                    cols[_ACCEL_CMD, e, t - 1, a] = 0.0
                    cols[_STEER_CMD, e, t - 1, a] = 0.0
            on_road = st == K.IN_PLAY or st == K.COLLISION or st == K.OFFROAD
            valid = on_road or outcome_step[e, a] == t
            flags[_COLLIDED, e, t, a] = collided[e, a]
            flags[_OFFROAD, e, t, a] = offroad[e, a]
            flags[_VALID, e, t, a] = valid
            x, y, yaw, v = kin[e, a, 0], kin[e, a, 1], kin[e, a, 2], kin[e, a, 3]
            delta = float(applied[e, a, 1])
            beta = math.atan(0.5 * math.tan(delta))
            j = seg[e, a]
            if j < 0 or j >= n_seg[e]:
                j = 0
            s_c, d_c, _ = K.frenet(x, y, cl[e], cs[e], j)
            cols[_X, e, t, a] = x
            cols[_Y, e, t, a] = y
            cols[_YAW, e, t, a] = (yaw + math.pi) % (2 * math.pi) - math.pi
            cols[_S, e, t, a] = s_c if direction[e, a] > 0 else length[e] - s_c
            cols[_D, e, t, a] = d_c
            # a car that did not move on a step (done, pending) has no rate on it
            if valid:
                cols[_SPEED, e, t, a] = v
                cols[_VX, e, t, a] = v * math.cos(yaw + beta)
                cols[_VY, e, t, a] = v * math.sin(yaw + beta)
                cols[_ACCEL, e, t, a] = applied[e, a, 0]
                cols[_YAW_RATE, e, t, a] = v * math.sin(beta) / half_l
            for k in range(lidar.shape[3]):
                lidar[e, t, a, k] = obs[e, a, k] * lidar_range


Actor = Callable[[NarrowRoadEngine], np.ndarray]


def record(
    spec: Spec,
    level: int,
    split: str,
    maps: Sequence[RoadMap],
    actor: Actor,
    alphas: np.ndarray,
    policy: Sequence[str],
    checkpoint: Sequence[str],
    episode_ids: Sequence[str],
    threads: int | None = None,
    lidar: bool = False,
    scene_ids: Sequence[str | None] | None = None,
) -> EpisodeBatch:
    """Run one episode on each map with ``actor`` (engine -> (E, A, 2) actions) and record
    every step. ``alphas`` is (E, A) or broadcastable; NaN marks "no personality" (the
    engine then mixes with alpha = 1, i.e. the own reward only). ``lidar`` also records each
    car's lidar ranges [m] as ``steps["lidar"]`` (E, T1, A, rays). ``scene_ids`` names the
    counterfactual scene of each episode (None: an ordinary episode)."""
    E = len(maps)
    alphas = np.broadcast_to(np.asarray(alphas, np.float32), (E, maps[0].num_agents)).copy()
    eng_alpha = np.where(np.isnan(alphas), 1.0, alphas)
    # an actor that reads no observation (``actor.needs_obs`` False: the rule driver) lets
    # the engine skip them, unless the lidar is recorded: the same rows, faster
    observe = lidar or getattr(actor, "needs_obs", True)
    eng = NarrowRoadEngine(spec, level, E, autoreset=False, alphas=eng_alpha, threads=threads,
                           observe=observe)  # fmt: skip
    eng.reset(maps=list(maps))
    A = eng.num_agents
    T1 = spec.level(level).horizon_steps + 1
    f32 = np.float32
    # one array per dtype, the columns views of it: the step kernel writes them all
    floats = np.zeros((len(FLOAT_COLUMNS), E, T1, A), f32)
    flags = np.zeros((len(BOOL_COLUMNS), E, T1, A), np.bool_)
    cols = {c: floats[i] for i, c in enumerate(FLOAT_COLUMNS)}
    cols.update({c: flags[i] for i, c in enumerate(BOOL_COLUMNS)})
    rays = spec.engine.lidar_rays
    lidar_arr = np.zeros((E, T1, A, rays if lidar else 0), f32)
    if lidar:
        cols["lidar"] = lidar_arr
    half_l = 0.5 * spec.engine.car_length_m
    num_steps = np.zeros(E, np.int32)
    finished = np.zeros(E, np.bool_)

    def snapshot(t: int, live: np.ndarray) -> None:
        _snapshot(t, live, eng.kin, eng.applied, eng.cl, eng.cs, eng.n_seg, eng.seg,
                  eng.direction, eng.length, eng.status, eng.outcome_step, eng.collided,
                  eng.offroad, half_l, spec.engine.lidar_range_m, eng.obs, floats, flags,
                  lidar_arr)  # fmt: skip

    snapshot(0, ~finished)
    t = 0
    while not finished.all() and t < T1 - 1:
        out = eng.step(actor(eng))
        t += 1
        snapshot(t, ~finished)
        newly = out.env_done & ~finished
        num_steps[newly] = t + 1
        finished |= out.env_done
    num_steps[~finished] = t + 1
    outcome = eng.status.copy()
    roles = np.array(["left" if d > 0 else "right" for d in maps[0].direction])
    return_batch = EpisodeBatch(
        level=level,
        split=split,
        episode_id=list(episode_ids),
        map_seed=np.array([m.seed for m in maps], np.int64),
        maps=list(maps),
        num_steps=num_steps,
        steps=cols,
        length=np.full((E, A), spec.engine.car_length_m, f32),
        width=np.full((E, A), spec.engine.car_width_m, f32),
        role=roles,
        present=eng.present.copy(),
        alpha=alphas,
        policy=list(policy),
        checkpoint=list(checkpoint),
        outcome=outcome,
        outcome_step=eng.outcome_step.copy(),
        dt=spec.engine.dt_s,
        scene_id=None if scene_ids is None else list(scene_ids),
    )
    return_batch.labels = episode_labels(return_batch)
    return return_batch


def _box(b: EpisodeBatch, e: int, t: int, a: int) -> np.ndarray:
    out = np.empty((4, 2))
    st = b.steps
    K.car_corners(float(st["x"][e, t, a]), float(st["y"][e, t, a]), float(st["yaw"][e, t, a]),
                  float(b.length[e, a]), float(b.width[e, a]), out)  # fmt: skip
    return out


def _car(b: EpisodeBatch, a: int) -> tuple[np.ndarray, ...]:
    """Car a's (x, y, yaw, vx, vy) of every step, (E, T1) each, and its (length, width),
    (E, 1) each: the arguments of :func:`time_to_collision`."""
    st = b.steps
    return (st["x"][:, :, a], st["y"][:, :, a], st["yaw"][:, :, a], st["vx"][:, :, a],
            st["vy"][:, :, a], b.length[:, None, a], b.width[:, None, a])  # fmt: skip


def _discs(x, y, yaw, length, width):
    """Three discs covering a car's box (radius width/2, centres along its heading)."""
    r = 0.5 * width
    off = 0.5 * length - r
    cx, cy = np.cos(yaw), np.sin(yaw)
    return [(x + k * off * cx, y + k * off * cy) for k in (-1.0, 0.0, 1.0)], r


def time_to_collision(car_i: tuple, car_j: tuple) -> np.ndarray:
    """Time to collision under constant velocities [s]: the first time any disc of car i
    touches any disc of car j (inf if never; 0 if they already touch). Each car is
    (x, y, yaw, vx, vy, length, width), arrays that broadcast together."""
    xi, yi, yaw_i, vxi, vyi, li, wi = car_i
    xj, yj, yaw_j, vxj, vyj, lj, wj = car_j
    di, ri = _discs(xi, yi, yaw_i, li, wi)
    dj, rj = _discs(xj, yj, yaw_j, lj, wj)
    vx = vxj - vxi
    vy = vyj - vyi
    vv = vx * vx + vy * vy
    rr = (ri + rj) ** 2
    best = np.full(np.broadcast(vx, rr).shape, np.inf, np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        for xi, yi in di:
            for xj, yj in dj:
                px, py = xj - xi, yj - yi
                c = px * px + py * py - rr
                bq = px * vx + py * vy
                disc = bq * bq - vv * c
                t = (-bq - np.sqrt(np.maximum(disc, 0.0))) / vv
                hit = np.where(c <= 0, 0.0, np.where((disc >= 0) & (bq < 0) & (t >= 0), t, np.inf))
                best = np.minimum(best, hit)
    return best


def episode_labels(b: EpisodeBatch) -> dict[str, np.ndarray]:
    """Interaction labels per episode, computed from the recorded steps.

    min_distance_m: least centre-to-centre distance between two valid cars (NaN if never
    two on the road together); min_ttc_s: least time to collision over steps under constant
    velocities, each car covered by three discs of its half width (0 once they touch, NaN if
    never on a collision course); collision_with: (E, A) "car" if the crashed agent's box
    overlaps another car's on its collision step, else "obstacle" ("" if it did not crash);
    first_collision_step (-1 if none); pass_step: first step at which the first left and
    first right car have passed each other along the road (-1 if they never did);
    yielder: agent id of the car that gave way (-1 if none: neither slowed below 2 m/s
    in the 10 s before the pass), yield_step, yield_s [m along the centreline from the
    left end], yield_x, yield_y: where the yielder's slowest stretch before the pass
    began (speed within 0.1 m/s of its minimum: where it stopped to wait).
    """
    E, T1, A = b.steps["x"].shape
    x, y = b.steps["x"], b.steps["y"]
    valid = b.steps["valid"]
    min_dist = np.full(E, np.nan, np.float32)
    min_ttc = np.full(E, np.nan, np.float32)
    diag = math.hypot(float(b.length.max()), float(b.width.max())) if b.length.size else 0.0
    coll_with = np.full((E, A), "", dtype=object)
    first_coll = np.full(E, -1, np.int32)
    for i in range(A):
        for j in range(i + 1, A):
            both = valid[:, :, i] & valid[:, :, j]
            dx, dy = x[:, :, j] - x[:, :, i], y[:, :, j] - y[:, :, i]
            dist = np.hypot(dx, dy)
            dd = np.where(both, dist, np.inf)
            m = dd.min(axis=1)
            ok = np.isfinite(m)
            min_dist[ok] = np.fmin(min_dist[ok], m[ok])
            ttc = np.where(both, time_to_collision(_car(b, i), _car(b, j)), np.inf)
            m = ttc.min(axis=1)
            ok = np.isfinite(m)
            min_ttc[ok] = np.fmin(min_ttc[ok], m[ok])
    for e in range(E):
        for a in range(A):
            if b.outcome[e, a] != K.COLLISION:
                continue
            t = int(b.outcome_step[e, a])
            first_coll[e] = t if first_coll[e] < 0 else min(first_coll[e], t)
            box_a = _box(b, e, t, a)
            hit_car = False
            for o in range(A):
                gone = b.outcome[e, o] == K.GOAL and b.outcome_step[e, o] <= t
                if o != a and valid[e, t, o] and not gone:
                    if math.hypot(x[e, t, o] - x[e, t, a], y[e, t, o] - y[e, t, a]) <= diag:
                        hit_car |= bool(K.boxes_overlap(box_a, _box(b, e, t, o)))
            coll_with[e, a] = "car" if hit_car else "obstacle"
    pass_step = np.full(E, -1, np.int32)
    yielder = np.full(E, -1, np.int32)
    yield_step = np.full(E, -1, np.int32)
    yield_s = np.full(E, np.nan, np.float32)
    yield_x = np.full(E, np.nan, np.float32)
    yield_y = np.full(E, np.nan, np.float32)
    lefts = np.flatnonzero(b.role == "left")
    rights = np.flatnonzero(b.role == "right")
    if len(lefts) and len(rights):
        li, ri = lefts[0], rights[0]
        window = int(round(10.0 / b.dt))
        for e in range(E):
            if not (b.present[e, li] and b.present[e, ri]):
                continue
            m = b.maps[e]
            # centreline s of each car, from the left end
            s_l = b.steps["s"][e, :, li]
            s_r = m.length - b.steps["s"][e, :, ri]
            seen_l = np.maximum.accumulate(np.where(valid[e, :, li], s_l, -np.inf))
            seen_r = np.minimum.accumulate(np.where(valid[e, :, ri], s_r, np.inf))
            passed = np.flatnonzero(seen_l > seen_r)
            if len(passed) == 0:
                continue
            p = int(passed[0])
            pass_step[e] = p
            lo = max(0, p - window)
            best, best_v, best_t = -1, 2.0, -1
            for a in (li, ri):
                sp = np.where(valid[e, lo : p + 1, a], b.steps["speed"][e, lo : p + 1, a], np.inf)
                if np.isfinite(sp).any():
                    k = lo + int(np.argmin(sp))
                    v_min = float(sp.min())
                    if v_min < best_v:
                        # walk back to where this slowest stretch began
                        speed, ok = b.steps["speed"][e, :, a], valid[e, :, a]
                        while k > 0 and ok[k - 1] and speed[k - 1] <= v_min + 0.1:
                            k -= 1
                        best, best_v, best_t = a, v_min, k
            if best >= 0:
                yielder[e], yield_step[e] = best, best_t
                s_own = b.steps["s"][e, best_t, best]
                yield_s[e] = s_own if best == li else m.length - s_own
                yield_x[e] = x[e, best_t, best]
                yield_y[e] = y[e, best_t, best]
    return {
        "min_distance_m": min_dist,
        "min_ttc_s": min_ttc,
        "collision_with": coll_with,
        "first_collision_step": first_coll,
        "pass_step": pass_step,
        "yielder": yielder,
        "yield_step": yield_step,
        "yield_s": yield_s,
        "yield_x": yield_x,
        "yield_y": yield_y,
    }
