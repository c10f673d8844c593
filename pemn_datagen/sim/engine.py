"""The batched narrow-road engine: all state in arrays shaped (envs, agents, ...).

>>> eng = NarrowRoadEngine(spec, level=1, num_envs=512, seed=0)
>>> obs = eng.reset()                      # (E, A, D) float32
>>> out = eng.step(actions)                # actions (E, A, 2) in [-1, 1]: accel, steer
>>> out.reward, out.reward_self, out.reward_coop, out.done, out.env_done

One fused numba kernel steps every env (``kernels.step_kernel``); envs whose episode ended
are reset in place on the next map of their seed stream (masked auto-reset), and the
observation returned for them is the first of the new episode; the last one is in
``out.final_obs``.

Log replay: ``set_replay(env, agent, poses, outcome, outcome_step)`` makes a car follow a
recorded trajectory instead of its actions for the rest of the episode (see
``kernels.step_kernel`` and :mod:`.replay`); a reset clears it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numba
import numpy as np

from .. import mapgen
from ..scenario import RoadMap, box_corners, sample_map
from ..spec import Spec
from . import kernels as K

log = logging.getLogger(__name__)

SPLITS = {"train": 0, "val": 1, "test": 2}
_SPLIT_SHIFT = 56
_SEED_SHIFT = 32


def map_seed(split: str, seed: int, index: int) -> int:
    """Seed of the ``index``-th map drawn by an engine seeded ``seed`` in ``split``.

    Splits use disjoint ranges, so train, val and test never share a map.
    """
    if split not in SPLITS:
        raise ValueError(f"split: unknown split {split!r}; use one of {sorted(SPLITS)}")
    if not 0 <= seed < 2 ** (_SPLIT_SHIFT - _SEED_SHIFT):
        raise ValueError(f"seed: must be in [0, 2**24), got {seed}")
    return (SPLITS[split] << _SPLIT_SHIFT) + (seed << _SEED_SHIFT) + index


def check_seed(seed: object, name: str = "seed") -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"{name}: must be an integer, got {type(seed).__name__} {seed!r}")
    return int(seed)


def check_alphas(alphas: object, shape: tuple[int, int], name: str = "alphas") -> np.ndarray:
    """Broadcast personalities to (E, A) float32, each in [0, 1]."""
    try:
        arr = np.asarray(alphas, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be numbers in [0, 1], got {alphas!r}") from None
    if not np.all(np.isfinite(arr)) or np.any(arr < 0) or np.any(arr > 1):
        raise ValueError(f"{name}: personality must lie in [0, 1], got {alphas!r}")
    try:
        return np.ascontiguousarray(np.broadcast_to(arr, shape), dtype=np.float32)
    except ValueError:
        raise ValueError(
            f"{name}: shape {arr.shape} does not broadcast to (envs, agents) = {shape}"
        ) from None


@dataclass
class StepOutput:
    """What one engine step returns. (E, A) arrays unless noted; all views of engine
    buffers, valid until the next call."""

    obs: np.ndarray  # (E, A, D) float32, after auto-reset
    reward: np.ndarray  # float32: reward_self + reward_coop
    reward_self: np.ndarray  # float32: alpha r_d + r_p (r_d + r_p with nobody in range)
    reward_coop: np.ndarray  # float32: beta * sum of in-range others' r_d
    reward_dense: np.ndarray  # float32: r_d alone
    reward_terminal: np.ndarray  # float32: r_p alone (goal, collision, ..., never mixed)
    done: np.ndarray  # bool: the agent's episode ended at this step
    outcome: np.ndarray  # int8 status codes after the step (kernels.IN_PLAY ...), pre-reset
    env_done: np.ndarray  # (E,) bool: the env's episode ended (and it was reset)
    final_obs: np.ndarray  # (E, A, D) float32 last observation before the reset


class NarrowRoadEngine:
    def __init__(
        self,
        spec: Spec,
        level: int,
        num_envs: int,
        seed: int = 0,
        split: str = "train",
        alphas: object = 0.5,
        autoreset: bool = True,
        threads: int | None = None,
    ):
        if (
            isinstance(num_envs, bool)
            or not isinstance(num_envs, (int, np.integer))
            or num_envs < 1
        ):
            raise ValueError(f"num_envs: must be a positive integer, got {num_envs!r}")
        self.spec = spec
        self.level_spec = spec.level(level)
        self.level = level
        self.seed = check_seed(seed)
        map_seed(split, self.seed, 0)  # validates split and seed range
        self.split = split
        self.autoreset = autoreset
        es = spec.engine
        self.num_envs = E = int(num_envs)
        self.num_agents = A = 2 * self.level_spec.spawn.agents_per_end
        self.obs_dim = K.obs_size(es.lidar_rays, es.route_points, es.nearest_cars, es.route_zones)
        # a tiny batch is faster on one thread than split; numba's thread count is a
        # per-calling-thread setting, so every kernel call sets this engine's own
        want = threads or es.threads
        self.threads = max(1, min(want if E >= 8 else 1, numba.config.NUMBA_NUM_THREADS))
        P, O, _ = mapgen.buffer_sizes(self.level_spec)
        self._g = mapgen.level_params(self.level_spec, es)
        self._scal = np.zeros((E, mapgen.N_SCALARS), np.float64)
        f64, f32 = np.float64, np.float32
        # map buffers (one map per env)
        self.cl = np.zeros((E, P, 2), f64)
        self.cs = np.zeros((E, P), f64)
        self.hw = np.ones((E, P), f64)
        self.edge_l = np.zeros((E, P, 2), f64)
        self.edge_r = np.zeros((E, P, 2), f64)
        # last point of the straight edge run from each point (K.edge_runs), per side
        self.edge_run = np.tile(np.arange(1, P + 1, dtype=np.int32), (E, 2, 1))
        self.n_seg = np.ones(E, np.int32)
        self.obs_c = np.zeros((E, O, 4, 2), f64)
        self.n_obs = np.zeros(E, np.int32)
        self.obs_s = np.zeros((E, O, 2), f64)  # s interval of each obstacle [m]
        self.obs_side = np.zeros((E, O), np.int8)  # -1 blocks d < 0, +1 blocks d > 0
        self.obs_free = np.zeros((E, O), f64)  # free width beside it [m]
        self.length = np.ones(E, f64)
        self.goal_r = np.ones(E, f64)
        self.spawn = np.zeros((E, A, 4), f64)
        self.start_step = np.zeros((E, A), np.int32)
        self.present = np.ones((E, A), np.bool_)
        self.direction = np.zeros((E, A), np.int8)
        self.alpha = check_alphas(alphas, (E, A))
        # agent state
        self.kin = np.zeros((E, A, 4), f64)  # x, y, yaw, speed [m, m, rad, m/s]
        self.applied = np.zeros((E, A, 2), f32)  # applied accel [m/s^2], steer [rad]
        self.last_u = np.zeros((E, A, 2), f32)  # last normalised action
        self.seg = np.zeros((E, A), np.int32)
        self.route_r = np.zeros((E, A), f64)
        self.status = np.full((E, A), K.ABSENT, np.int8)
        self.outcome_step = np.full((E, A), -1, np.int32)
        self.anchor = np.zeros((E, A, 2), f64)
        self.anchor_step = np.zeros((E, A), np.int32)
        self.collided = np.zeros((E, A), np.bool_)
        self.offroad = np.zeros((E, A), np.bool_)
        self.t = np.zeros(E, np.int32)
        # outputs
        self.obs = np.zeros((E, A, self.obs_dim), f32)
        self.final_obs = np.zeros_like(self.obs)
        self.rew = np.zeros((E, A), f32)
        self.rew_self = np.zeros((E, A), f32)
        self.rew_coop = np.zeros((E, A), f32)
        self.rew_dense = np.zeros((E, A), f32)
        self.rew_term = np.zeros((E, A), f32)
        self.env_done = np.zeros(E, np.bool_)
        self._prev_status = np.zeros((E, A), np.int8)
        # log replay: which cars follow a log, and their logs (the pose and command buffers
        # get their horizon + 1 rows on the first set_replay; one row until then)
        self.replay = np.zeros((E, A), np.bool_)
        self.log_pose = np.zeros((E, A, 1, 4), f64)  # x, y, yaw, speed after t steps
        self.log_cmd = np.zeros((E, A, 1, 2), f32)  # accel [m/s^2], steer [rad] from t
        self.log_outcome = np.full((E, A), K.ABSENT, np.int8)
        self.log_outcome_step = np.full((E, A), -1, np.int32)
        self.prm = self._params()
        ang = 2 * np.pi * np.arange(es.lidar_rays) / es.lidar_rays
        self.ray_dirs = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        self._explicit: dict[int, RoadMap] = {}  # maps given to reset(maps=...)
        self.map_seeds = np.full(E, -1, np.int64)
        self.episodes_started = 0
        self._mask = np.zeros(E, np.bool_)

    # ------------------------------------------------------------------ setup
    def _params(self) -> np.ndarray:
        es, rw, lv = self.spec.engine, self.spec.reward, self.level_spec
        prm = np.zeros(K.N_PARAMS, np.float64)
        prm[K.P_DT] = es.dt_s
        prm[K.P_VMAX] = es.v_max_mps
        prm[K.P_VMIN] = es.v_min_mps
        prm[K.P_AMAX] = es.accel_max
        prm[K.P_SMAX] = es.steer_max_rad
        prm[K.P_CAR_L] = es.car_length_m
        prm[K.P_CAR_W] = es.car_width_m
        prm[K.P_RANGE] = es.lidar_range_m
        prm[K.P_ROUTE_SP] = es.route_spacing_m
        prm[K.P_DEAD_STEPS] = (
            0 if es.deadlock_time_s is None else round(es.deadlock_time_s / es.dt_s)
        )
        prm[K.P_DEAD_DIST] = es.deadlock_distance_m
        prm[K.P_HORIZON] = lv.horizon_steps
        prm[K.P_K1] = rw.k1_progress
        prm[K.P_K2] = rw.k2_speed
        prm[K.P_R_GOAL] = rw.goal
        prm[K.P_R_COLL] = rw.collision
        prm[K.P_R_OFF] = rw.offroad
        prm[K.P_R_TIMEOUT] = rw.timeout
        prm[K.P_R_DEAD] = rw.deadlock
        prm[K.P_RADIUS] = rw.coop_radius_m
        prm[K.P_CAR_RANGE] = es.car_sensing_range_m
        prm[K.P_ZONES] = es.route_zones
        return prm

    def load_map(self, env: int, road: RoadMap) -> None:
        """Write a map into env ``env``'s buffers (takes effect at its next reset)."""
        n = len(road.s)
        if n > self.cl.shape[1] or len(road.obstacles) > self.obs_c.shape[1]:
            raise ValueError(
                f"map: {n} points / {len(road.obstacles)} obstacles exceed this engine's "
                f"buffers ({self.cl.shape[1]} / {self.obs_c.shape[1]}): sample it from level "
                f"{self.level}"
            )
        if road.num_agents != self.num_agents:
            raise ValueError(f"map: {road.num_agents} agents, engine has {self.num_agents}")
        self.cl[env, :n] = road.centerline
        self.cl[env, n:] = road.centerline[-1]
        self.cs[env, :n] = road.s
        self.cs[env, n:] = road.s[-1]
        self.hw[env, :n] = road.half_width
        self.hw[env, n:] = road.half_width[-1]
        left, right = road.edges()
        spacing = road.length / (n - 1)
        for edge in (left, right):
            longest = np.linalg.norm(np.diff(edge, axis=0), axis=1).max()
            if longest > K.EDGE_SEG_MAX * spacing:
                raise ValueError(
                    f"map: a road-edge segment of {longest:.2f} m is longer than "
                    f"{K.EDGE_SEG_MAX} x the {spacing:.2f} m centreline spacing: the road "
                    f"bends too sharply for its width (map seed {road.seed})"
                )
        self.edge_l[env, :n] = left
        self.edge_r[env, :n] = right
        self.n_seg[env] = n - 1
        K.edge_runs(np.array([env], np.int64), self.edge_l, self.edge_r, self.n_seg, self.edge_run)
        no = len(road.obstacles)
        self.n_obs[env] = no
        if no:
            self.obs_c[env, :no] = box_corners(road.obstacles)
            self.obs_s[env, :no] = road.obstacle_s
            self.obs_side[env, :no] = road.obstacle_side
            self.obs_free[env, :no] = road.free_width
        self.length[env] = road.length
        self.goal_r[env] = road.goal_r
        self.spawn[env] = road.spawn
        self.start_step[env] = road.start_step
        self.present[env] = road.present
        self.direction[env] = road.direction
        self._explicit[env] = road
        self.map_seeds[env] = road.seed

    def _draw_maps(self, envs: np.ndarray) -> None:
        """The next maps of the seed stream, one per env in ``envs`` (in order)."""
        envs = np.asarray(envs, np.int64)
        seeds = [
            map_seed(self.split, self.seed, self.episodes_started + i) for i in range(len(envs))
        ]
        self.episodes_started += len(envs)
        states = np.array([mapgen.seed_state(s, self.level) for s in seeds], np.uint64)
        numba.set_num_threads(self.threads)
        mapgen.sample_into(
            envs,
            states,
            self._g,
            self.cl,
            self.cs,
            self.hw,
            self.edge_l,
            self.edge_r,
            self.n_seg,
            self.obs_c,
            self.n_obs,
            self.obs_s,
            self.obs_side,
            self.obs_free,
            self.length,
            self.goal_r,
            self.spawn,
            self.start_step,
            self.present,
            self.direction,
            self._scal,
        )
        K.edge_runs(envs, self.edge_l, self.edge_r, self.n_seg, self.edge_run)
        self.map_seeds[envs] = seeds
        for e in envs:
            self._explicit.pop(int(e), None)

    def road_map(self, env: int) -> RoadMap:
        """The map env ``env`` is on, as a ``RoadMap`` (redrawn from its seed if needed)."""
        if env in self._explicit:
            return self._explicit[env]
        return sample_map(self.level_spec, self.spec.engine, int(self.map_seeds[env]))

    @property
    def maps(self) -> _MapView:
        """``engine.maps[e]``: the map of env e (see ``road_map``)."""
        return _MapView(self)

    def _reset_kernel(self, mask: np.ndarray) -> None:
        numba.set_num_threads(self.threads)
        K.reset_kernel(
            mask,
            self.cl,
            self.cs,
            self.hw,
            self.edge_l,
            self.edge_r,
            self.edge_run,
            self.n_seg,
            self.obs_c,
            self.n_obs,
            self.obs_s,
            self.obs_side,
            self.length,
            self.goal_r,
            self.spawn,
            self.start_step,
            self.present,
            self.direction,
            self.kin,
            self.applied,
            self.last_u,
            self.seg,
            self.route_r,
            self.status,
            self.outcome_step,
            self.anchor,
            self.anchor_step,
            self.collided,
            self.offroad,
            self.t,
            self.prm,
            self.ray_dirs,
            self.spec.engine.route_points,
            self.spec.engine.nearest_cars,
            self.obs,
        )

    # ------------------------------------------------------------------ API
    def reset(self, maps: list[RoadMap] | None = None) -> np.ndarray:
        """Start a new episode in every env: on ``maps`` if given, else on the next maps of
        the seed stream. Returns the observations (E, A, D)."""
        if maps is not None:
            if len(maps) != self.num_envs:
                raise ValueError(f"maps: need {self.num_envs} maps, got {len(maps)}")
            for e, m in enumerate(maps):
                self.load_map(e, m)
        else:
            self._draw_maps(np.arange(self.num_envs))
        self.replay[...] = False
        self._reset_kernel(np.ones(self.num_envs, np.bool_))
        return self.obs

    def set_replay(
        self,
        env: int,
        agent: int,
        poses: object,
        outcome: int,
        outcome_step: int,
        commands: object | None = None,
    ) -> None:
        """Drive car ``agent`` of env ``env`` from a log for the rest of this episode.

        Call it after ``reset`` and before the episode's first step. ``poses`` (T, 4) are
        the car's x, y, yaw, speed [m, m, rad, m/s] after t steps (row 0: its start pose;
        rows after it left the road are not read), T <= horizon + 1; on each step it is in
        play the car is put at the next row instead of integrating its action (which is
        ignored), and it ends with status ``outcome`` (kernels.GOAL ... TIMEOUT) on step
        ``outcome_step``: the engine never judges it, but it is a body the other cars
        collide with and sense. ``commands`` (T, 2): accel [m/s^2] and steer [rad] applied
        from step t to t + 1 (shown as its ``applied``; zeros if not given).
        """
        E, A = self.num_envs, self.num_agents
        env, agent = int(env), int(agent)
        if not (0 <= env < E and 0 <= agent < A):
            raise ValueError(f"set_replay: no car {agent} in env {env} ({E} envs, {A} agents)")
        if self.t[env] != 0:
            raise ValueError(
                f"set_replay: env {env} is at step {self.t[env]}; replay a log "
                "from the start of an episode (after reset, before step)"
            )
        if not self.present[env, agent]:
            raise ValueError(f"set_replay: car {agent} of env {env} is absent from its map")
        T1 = self.level_spec.horizon_steps + 1
        pose = np.asarray(poses, np.float64)
        if pose.ndim != 2 or pose.shape[1] != 4 or not 2 <= len(pose) <= T1:
            raise ValueError(
                f"set_replay: poses must be (T, 4) with 2 <= T <= {T1} "
                f"(horizon + 1), got shape {pose.shape}"
            )
        T = len(pose)
        cmd = np.zeros((T, 2), np.float32) if commands is None else np.asarray(commands)
        if cmd.shape != (T, 2):
            raise ValueError(f"set_replay: commands must be ({T}, 2), got {cmd.shape}")
        cmd = cmd.astype(np.float32)
        outcome, outcome_step = int(outcome), int(outcome_step)
        if outcome not in (K.GOAL, K.COLLISION, K.OFFROAD, K.DEADLOCK, K.TIMEOUT):
            raise ValueError(
                f"set_replay: outcome must be an end status (GOAL ... TIMEOUT), got {outcome}"
            )
        start = int(self.start_step[env, agent])
        if not 1 <= outcome_step < T:
            raise ValueError(
                f"set_replay: outcome_step {outcome_step} outside the log's steps 1 .. {T - 1}"
            )
        horizon = self.level_spec.horizon_steps
        if outcome_step <= start and (outcome != K.TIMEOUT or outcome_step != horizon):
            raise ValueError(
                f"set_replay: car {agent} enters on step {start}, so it cannot "
                f"end on step {outcome_step} but by the timeout on step "
                f"{horizon}"
            )
        # the rows the kernel reads: poses of steps start+1 .. outcome_step, commands before
        if not (
            np.isfinite(pose[start + 1 : outcome_step + 1]).all()
            and np.isfinite(cmd[start:outcome_step]).all()
        ):
            raise ValueError(
                f"set_replay: non-finite pose or command between steps {start} and {outcome_step}"
            )
        if self.log_pose.shape[2] != T1:
            self.log_pose = np.zeros((E, A, T1, 4), np.float64)
            self.log_cmd = np.zeros((E, A, T1, 2), np.float32)
        self.log_pose[env, agent, :T] = pose
        self.log_pose[env, agent, T:] = pose[-1]
        self.log_cmd[env, agent, :T] = cmd
        self.log_cmd[env, agent, T:] = 0.0
        self.log_outcome[env, agent] = outcome
        self.log_outcome_step[env, agent] = outcome_step
        self.replay[env, agent] = True

    def clear_replay(self, env: int | None = None) -> None:
        """Let the replayed cars of env ``env`` (all envs if None) be driven by their actions
        again from the next step on (a reset does this too)."""
        if env is None:
            self.replay[...] = False
        else:
            self.replay[int(env)] = False

    def set_alphas(self, alphas: object) -> None:
        self.alpha[...] = check_alphas(alphas, (self.num_envs, self.num_agents))

    def check_actions(self, actions: object) -> np.ndarray:
        arr = np.asarray(actions)
        shape = (self.num_envs, self.num_agents, 2)
        if arr.shape != shape:
            raise ValueError(f"actions: expected shape {shape} (envs, agents, 2), got {arr.shape}")
        if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
            raise ValueError(f"actions: expected real numbers, got dtype {arr.dtype}")
        arr = np.ascontiguousarray(arr, dtype=np.float32)
        if not np.isfinite(arr).all():
            e, a, _ = np.argwhere(~np.isfinite(arr))[0]
            raise ValueError(f"actions: non-finite value for env {e}, agent {a}")
        return arr

    def step(self, actions: object) -> StepOutput:
        acts = self.check_actions(actions)
        self._prev_status[...] = self.status
        numba.set_num_threads(self.threads)
        K.step_kernel(
            acts,
            self.cl,
            self.cs,
            self.hw,
            self.edge_l,
            self.edge_r,
            self.edge_run,
            self.n_seg,
            self.obs_c,
            self.n_obs,
            self.obs_s,
            self.obs_side,
            self.length,
            self.goal_r,
            self.start_step,
            self.direction,
            self.alpha,
            self.kin,
            self.applied,
            self.last_u,
            self.seg,
            self.route_r,
            self.status,
            self.outcome_step,
            self.anchor,
            self.anchor_step,
            self.collided,
            self.offroad,
            self.t,
            self.prm,
            self.ray_dirs,
            self.spec.engine.route_points,
            self.spec.engine.nearest_cars,
            self.obs,
            self.rew,
            self.rew_self,
            self.rew_coop,
            self.rew_dense,
            self.rew_term,
            self.env_done,
            bool(self.replay.any()),
            self.replay,
            self.log_pose,
            self.log_cmd,
            self.log_outcome,
            self.log_outcome_step,
        )
        live_before = (self._prev_status == K.IN_PLAY) | (self._prev_status == K.PENDING)
        done = live_before & (self.status != K.IN_PLAY) & (self.status != K.PENDING)
        outcome = self.status.copy()
        if self.autoreset and self.env_done.any():
            ids = np.flatnonzero(self.env_done)
            self.final_obs[ids] = self.obs[ids]
            self.replay[ids] = False  # a log belongs to the episode that ended
            self._draw_maps(ids)
            self._mask[...] = False
            self._mask[ids] = True
            self._reset_kernel(self._mask)
        return StepOutput(
            obs=self.obs,
            reward=self.rew,
            reward_self=self.rew_self,
            reward_coop=self.rew_coop,
            reward_dense=self.rew_dense,
            reward_terminal=self.rew_term,
            done=done,
            outcome=outcome,
            env_done=self.env_done.copy(),
            final_obs=self.final_obs,
        )

    # ------------------------------------------------------------------ views
    def poses(self) -> np.ndarray:
        """(E, A, 4) x, y, yaw (wrapped to (-pi, pi]), speed."""
        out = self.kin.copy()
        out[..., 2] = (out[..., 2] + math.pi) % (2 * math.pi) - math.pi
        return out


class _MapView:
    def __init__(self, eng: NarrowRoadEngine):
        self._eng = eng

    def __len__(self) -> int:
        return self._eng.num_envs

    def __getitem__(self, env: int) -> RoadMap:
        return self._eng.road_map(int(env))
