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

State: ``eng.road`` (the maps), ``eng.cars`` (the cars), ``eng.outputs`` (what a step writes),
``eng.logs`` (replay logs) and ``eng.config`` (parameters and sensor layout), the named tuples
of :mod:`.state` that the kernels take. The older flat names (``eng.kin``, ``eng.cl``,
``eng.status`` ...) read the same arrays (``_alias``).
"""

from __future__ import annotations

import logging
import math
import operator
from dataclasses import dataclass

import numba
import numpy as np

from ..config import Spec
from ..scenario import RoadMap, box_corners, sample_map, sampler
from . import kernels as K
from .codes import COLLISION, DEADLOCK, GOAL, IN_PLAY, OFFROAD, PENDING, TIMEOUT, obs_size
from .state import Cars, Config, Logs, Outputs, Params, Road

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
    outcome: np.ndarray  # int8 status codes after the step (codes.IN_PLAY ...), pre-reset
    env_done: np.ndarray  # (E,) bool: the env's episode ended (and it was reset)
    final_obs: np.ndarray  # (E, A, D) float32 last observation before the reset


class _Bound:
    """A kernel called through its compiled function for the types of its first call's
    arguments. Numba's dispatcher types every argument on every call, the arrays of a
    named tuple one by one: some 8 us a step for the engine's state, more than a one-env
    step computes. The engine's arguments keep their types (its arrays are made once, the
    replay logs grow in shape only; actions, masks and env lists are coerced before the
    call), which the compiled function relies on: it does not check them."""

    def __init__(self, kernel):
        self.kernel = kernel
        self.compiled = None

    def __call__(self, *args):
        if self.compiled is None:
            self.compiled = self.kernel.compile(tuple(numba.typeof(a) for a in args))
        return self.compiled(*args)


def _alias(path: str) -> property:
    """A read-only name for an array of the engine's state: ``kin = _alias("cars.pose")``."""
    return property(operator.attrgetter(path), doc=f"The engine's ``{path}``.")


class NarrowRoadEngine:
    # the flat names that other modules read the state's arrays by (the same arrays)
    cl = _alias("road.centerline")
    cs = _alias("road.centerline_s")
    hw = _alias("road.half_width")
    edge_l = _alias("road.edge_left")
    edge_r = _alias("road.edge_right")
    n_seg = _alias("road.n_segments")
    obs_c = _alias("road.obstacle_corners")
    n_obs = _alias("road.n_obstacles")
    obs_s = _alias("road.obstacle_s")
    obs_side = _alias("road.obstacle_side")
    obs_free = _alias("road.obstacle_free")
    length = _alias("road.length")
    spawn = _alias("road.spawn")
    start_step = _alias("road.start_step")
    present = _alias("road.present")
    direction = _alias("road.direction")
    kin = _alias("cars.pose")
    applied = _alias("cars.applied")
    last_u = _alias("cars.last_action")
    seg = _alias("cars.segment")
    route_r = _alias("cars.progress")
    status = _alias("cars.status")
    outcome_step = _alias("cars.outcome_step")
    collided = _alias("cars.collided")
    offroad = _alias("cars.offroad")
    alpha = _alias("cars.alpha")
    t = _alias("cars.episode_step")
    obs = _alias("outputs.obs")
    final_obs = _alias("outputs.final_obs")
    rew = _alias("outputs.reward")
    env_done = _alias("outputs.env_done")
    replay = _alias("logs.replay")
    prm = _alias("config.params")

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
        observe: bool = True,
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
        # observe=False: the kernels skip the observations (``obs`` stays as it was), for an
        # actor that reads none (the rule driver) when no lidar is recorded; the motion, the
        # outcomes and the rewards are the same
        self.observe = bool(observe)
        es = spec.engine
        self.num_envs = E = int(num_envs)
        self.num_agents = A = 2 * self.level_spec.spawn.agents_per_end
        self.obs_dim = obs_size(es.lidar_rays, es.route_points, es.nearest_cars, es.route_zones)
        # a tiny batch is faster on one thread than split; numba's thread count is a
        # per-calling-thread setting, so every kernel call sets this engine's own
        want = threads or es.threads
        self.threads = max(1, min(want if E >= 8 else 1, numba.config.NUMBA_NUM_THREADS))
        P, O, _ = sampler.buffer_sizes(self.level_spec)
        self._map_params = sampler.level_params(self.level_spec, es)
        self._map_scalars = np.zeros((E, sampler.N_SCALARS), np.float64)  # the sampler's scratch
        self.road = Road.allocate(E, P, O, A)
        self.cars = Cars.allocate(E, A, check_alphas(alphas, (E, A)))
        self.outputs = Outputs.allocate(E, A, self.obs_dim)
        self.logs = Logs.allocate(E, A)
        ang = 2 * np.pi * np.arange(es.lidar_rays) / es.lidar_rays
        self.config = Config(
            params=self._params(),
            ray_dirs=np.stack([np.cos(ang), np.sin(ang)], axis=1),
            route_points=es.route_points,
            nearest=es.nearest_cars,
        )
        self._prev_status = np.zeros((E, A), np.int8)
        self._reset_kernel_bound = _Bound(K.reset_kernel)
        self._step_kernel_bound = _Bound(K.step_kernel)
        self._edge_runs_bound = _Bound(K.edge_runs)
        self._explicit: dict[int, RoadMap] = {}  # maps given to reset(maps=...)
        self.map_seeds = np.full(E, -1, np.int64)
        self.episodes_started = 0
        self._mask = np.zeros(E, np.bool_)

    # ------------------------------------------------------------------ setup
    def _params(self) -> np.ndarray:
        es, rw, lv = self.spec.engine, self.spec.reward, self.level_spec
        return Params(
            dt=es.dt_s,
            v_max=es.v_max_mps,
            v_min=es.v_min_mps,
            accel_max=es.accel_max,
            steer_max=es.steer_max_rad,
            car_length=es.car_length_m,
            car_width=es.car_width_m,
            lidar_range=es.lidar_range_m,
            route_spacing=es.route_spacing_m,
            deadlock_steps=0 if es.deadlock_time_s is None else round(es.deadlock_time_s / es.dt_s),
            deadlock_distance=es.deadlock_distance_m,
            horizon=lv.horizon_steps,
            k1_progress=rw.k1_progress,
            k2_speed=rw.k2_speed,
            r_goal=rw.goal,
            r_collision=rw.collision,
            r_offroad=rw.offroad,
            r_timeout=rw.timeout,
            r_deadlock=rw.deadlock,
            coop_radius=rw.coop_radius_m,
            car_range=es.car_sensing_range_m,
            zones=es.route_zones,
            observe=1.0 if self.observe else 0.0,
        ).vector()

    def load_map(self, env: int, road: RoadMap) -> None:
        """Write a map into env ``env``'s buffers (takes effect at its next reset)."""
        r = self.road
        n = len(road.s)
        points, obstacles = r.centerline.shape[1], r.obstacle_corners.shape[1]
        if n > points or len(road.obstacles) > obstacles:
            raise ValueError(
                f"map: {n} points / {len(road.obstacles)} obstacles exceed this engine's "
                f"buffers ({points} / {obstacles}): sample it from level {self.level}"
            )
        if road.num_agents != self.num_agents:
            raise ValueError(f"map: {road.num_agents} agents, engine has {self.num_agents}")
        r.centerline[env, :n] = road.centerline
        r.centerline[env, n:] = road.centerline[-1]
        r.centerline_s[env, :n] = road.s
        r.centerline_s[env, n:] = road.s[-1]
        r.half_width[env, :n] = road.half_width
        r.half_width[env, n:] = road.half_width[-1]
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
        r.edge_left[env, :n] = left
        r.edge_right[env, :n] = right
        r.n_segments[env] = n - 1
        self._edge_runs_bound(np.array([env], np.int64), r)
        no = len(road.obstacles)
        r.n_obstacles[env] = no
        if no:
            r.obstacle_corners[env, :no] = box_corners(road.obstacles)
            r.obstacle_s[env, :no] = road.obstacle_s
            r.obstacle_side[env, :no] = road.obstacle_side
            r.obstacle_free[env, :no] = road.free_width
        r.length[env] = road.length
        r.goal_progress[env] = road.goal_r
        r.spawn[env] = road.spawn
        r.start_step[env] = road.start_step
        r.present[env] = road.present
        r.direction[env] = road.direction
        self._explicit[env] = road
        self.map_seeds[env] = road.seed

    def _draw_maps(self, envs: np.ndarray) -> None:
        """The next maps of the seed stream, one per env in ``envs`` (in order)."""
        envs = np.ascontiguousarray(envs, np.int64)
        seeds = [
            map_seed(self.split, self.seed, self.episodes_started + i) for i in range(len(envs))
        ]
        self.episodes_started += len(envs)
        states = np.array([sampler.seed_state(s, self.level) for s in seeds], np.uint64)
        numba.set_num_threads(self.threads)
        r = self.road
        sampler.sample_into(envs, states, self._map_params, r.centerline, r.centerline_s,
                           r.half_width, r.edge_left, r.edge_right, r.n_segments,
                           r.obstacle_corners, r.n_obstacles, r.obstacle_s, r.obstacle_side,
                           r.obstacle_free, r.length, r.goal_progress, r.spawn, r.start_step,
                           r.present, r.direction, self._map_scalars)  # fmt: skip
        self._edge_runs_bound(envs, r)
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
        """Start the episodes of the envs in ``mask`` on the maps in their buffers."""
        mask = np.ascontiguousarray(mask, np.bool_)
        if mask.shape != (self.num_envs,):
            raise ValueError(f"mask: expected shape ({self.num_envs},), got {mask.shape}")
        numba.set_num_threads(self.threads)
        self._reset_kernel_bound(mask, self.road, self.cars, self.logs, self.config, self.outputs)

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
        self.logs.replay[...] = False
        self._reset_kernel(np.ones(self.num_envs, np.bool_))
        return self.outputs.obs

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
        ignored), and it ends with status ``outcome`` (codes.GOAL ... TIMEOUT) on step
        ``outcome_step``: the engine never judges it, but it is a body the other cars
        collide with and sense. ``commands`` (T, 2): accel [m/s^2] and steer [rad] applied
        from step t to t + 1 (shown as its ``applied``; zeros if not given).
        """
        E, A = self.num_envs, self.num_agents
        env, agent = int(env), int(agent)
        if not (0 <= env < E and 0 <= agent < A):
            raise ValueError(f"set_replay: no car {agent} in env {env} ({E} envs, {A} agents)")
        step = self.cars.episode_step[env]
        if step != 0:
            raise ValueError(
                f"set_replay: env {env} is at step {step}; replay a log "
                "from the start of an episode (after reset, before step)"
            )
        if not self.road.present[env, agent]:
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
        if outcome not in (GOAL, COLLISION, OFFROAD, DEADLOCK, TIMEOUT):
            raise ValueError(
                f"set_replay: outcome must be an end status (GOAL ... TIMEOUT), got {outcome}"
            )
        start = int(self.road.start_step[env, agent])
        if not 1 <= outcome_step < T:
            raise ValueError(
                f"set_replay: outcome_step {outcome_step} outside the log's steps 1 .. {T - 1}"
            )
        horizon = self.level_spec.horizon_steps
        if outcome_step <= start and (outcome != TIMEOUT or outcome_step != horizon):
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
        if self.logs.pose.shape[2] != T1:
            rows = Logs.allocate(E, A, T1)
            self.logs = self.logs._replace(pose=rows.pose, command=rows.command)
        logs = self.logs
        logs.pose[env, agent, :T] = pose
        logs.pose[env, agent, T:] = pose[-1]
        logs.command[env, agent, :T] = cmd
        logs.command[env, agent, T:] = 0.0
        logs.outcome[env, agent] = outcome
        logs.outcome_step[env, agent] = outcome_step
        logs.replay[env, agent] = True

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
        status, out = self.cars.status, self.outputs
        self._prev_status[...] = status
        numba.set_num_threads(self.threads)
        any_replay = bool(self.logs.replay.any())
        self._step_kernel_bound(acts, self.road, self.cars, self.logs, any_replay, self.config, out)
        live_before = (self._prev_status == IN_PLAY) | (self._prev_status == PENDING)
        done = live_before & (status != IN_PLAY) & (status != PENDING)
        outcome = status.copy()
        if self.autoreset and out.env_done.any():
            ids = np.flatnonzero(out.env_done)
            out.final_obs[ids] = out.obs[ids]
            self.logs.replay[ids] = False  # a log belongs to the episode that ended
            self._draw_maps(ids)
            self._mask[...] = False
            self._mask[ids] = True
            self._reset_kernel(self._mask)
        return StepOutput(
            obs=out.obs,
            reward=out.reward,
            reward_self=out.reward_self,
            reward_coop=out.reward_coop,
            reward_dense=out.reward_dense,
            reward_terminal=out.reward_terminal,
            done=done,
            outcome=outcome,
            env_done=out.env_done.copy(),
            final_obs=out.final_obs,
        )

    # ------------------------------------------------------------------ views
    def poses(self) -> np.ndarray:
        """(E, A, 4) x, y, yaw (wrapped to (-pi, pi]), speed."""
        out = self.cars.pose.copy()
        out[..., 2] = (out[..., 2] + math.pi) % (2 * math.pi) - math.pi
        return out


class _MapView:
    def __init__(self, eng: NarrowRoadEngine):
        self._eng = eng

    def __len__(self) -> int:
        return self._eng.num_envs

    def __getitem__(self, env: int) -> RoadMap:
        return self._eng.road_map(int(env))
