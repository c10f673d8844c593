"""The batched engine's state: a few named tuples of arrays that the numba kernels take.

Shapes: E envs, A agents per env, P centreline points, O obstacles, R lidar rays, D
observation size, T1 the log rows of a replayed car (horizon + 1, one until a log is set).
Every array is C-contiguous and owned by the engine; a kernel writes through them (a named
tuple is passed by value, its arrays by reference), but never through a tuple's field inside
a ``prange`` loop: numba 0.68 drops those writes (take the array out before the loop).

- :class:`Road`: each env's map (what ``scenario.sampler`` or ``load_map`` writes; fixed
  in an episode);
- :class:`Cars`: the cars' state, which the kernels advance;
- :class:`Outputs`: what a step or reset writes for the caller;
- :class:`Logs`: the recorded trajectories of replayed cars;
- :class:`Config`: the parameters and sensor layout, fixed for an engine;
- :class:`Params`: the float64 parameter vector ``Config.params``, whose field order is its
  index (``P_DT`` ... are the indices, by name).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .codes import ABSENT

f64, f32 = np.float64, np.float32


class Road(NamedTuple):
    """One map per env (what ``scenario.sampler`` and ``load_map`` write; fixed during an episode);
    the points past a map's last one repeat it."""

    centerline: np.ndarray  # (E, P, 2) float64 [m]
    centerline_s: np.ndarray  # (E, P) float64: arc length at each point [m]
    half_width: np.ndarray  # (E, P) float64 [m]
    edge_left: np.ndarray  # (E, P, 2) float64: road edge at d = +half width [m]
    edge_right: np.ndarray  # (E, P, 2) float64: road edge at d = -half width [m]
    edge_run: np.ndarray  # (E, 2, P) int32: end of the straight edge run (kernels.edge_runs)
    n_segments: np.ndarray  # (E,) int32: centreline segments (points - 1)
    obstacle_corners: np.ndarray  # (E, O, 4, 2) float64 [m]
    n_obstacles: np.ndarray  # (E,) int32
    obstacle_s: np.ndarray  # (E, O, 2) float64: s interval of each obstacle [m]
    obstacle_side: np.ndarray  # (E, O) int8: -1 blocks d < 0, +1 blocks d > 0
    obstacle_free: np.ndarray  # (E, O) float64: free width beside it [m]
    length: np.ndarray  # (E,) float64 [m]
    goal_progress: np.ndarray  # (E,) float64: route progress at which a car is at its goal
    spawn: np.ndarray  # (E, A, 4) float64: start pose x, y, yaw, speed
    start_step: np.ndarray  # (E, A) int32: step on which the car enters
    present: np.ndarray  # (E, A) bool: the car is on this map
    direction: np.ndarray  # (E, A) int8: +1 drives towards increasing s, -1 against

    @classmethod
    def allocate(cls, envs: int, points: int, obstacles: int, agents: int) -> Road:
        E, P, O, A = envs, points, obstacles, agents
        return cls(
            centerline=np.zeros((E, P, 2), f64),
            centerline_s=np.zeros((E, P), f64),
            half_width=np.ones((E, P), f64),
            edge_left=np.zeros((E, P, 2), f64),
            edge_right=np.zeros((E, P, 2), f64),
            edge_run=np.tile(np.arange(1, P + 1, dtype=np.int32), (E, 2, 1)),
            n_segments=np.ones(E, np.int32),
            obstacle_corners=np.zeros((E, O, 4, 2), f64),
            n_obstacles=np.zeros(E, np.int32),
            obstacle_s=np.zeros((E, O, 2), f64),
            obstacle_side=np.zeros((E, O), np.int8),
            obstacle_free=np.zeros((E, O), f64),
            length=np.ones(E, f64),
            goal_progress=np.ones(E, f64),
            spawn=np.zeros((E, A, 4), f64),
            start_step=np.zeros((E, A), np.int32),
            present=np.ones((E, A), np.bool_),
            direction=np.zeros((E, A), np.int8),
        )


class Cars(NamedTuple):
    """The state of every car (and each env's step count)."""

    pose: np.ndarray  # (E, A, 4) float64: x, y, yaw, speed [m, m, rad, m/s]
    applied: np.ndarray  # (E, A, 2) float32: applied accel [m/s^2], steer [rad]
    last_action: np.ndarray  # (E, A, 2) float32: last normalised action
    segment: np.ndarray  # (E, A) int32: the centreline segment the car is on
    progress: np.ndarray  # (E, A) float64: distance along its own route (s, or length - s)
    status: np.ndarray  # (E, A) int8: codes.IN_PLAY ... PENDING
    outcome_step: np.ndarray  # (E, A) int32: step its episode ended on (-1 not yet)
    anchor: np.ndarray  # (E, A, 2) float64: where it last moved the deadlock distance
    anchor_step: np.ndarray  # (E, A) int32: and when
    collided: np.ndarray  # (E, A) bool: hit something on the last step
    offroad: np.ndarray  # (E, A) bool: left the road on the last step
    alpha: np.ndarray  # (E, A) float32: personality in [0, 1]
    episode_step: np.ndarray  # (E,) int32: steps taken in the env's episode

    @classmethod
    def allocate(cls, envs: int, agents: int, alpha: np.ndarray) -> Cars:
        E, A = envs, agents
        return cls(
            pose=np.zeros((E, A, 4), f64),
            applied=np.zeros((E, A, 2), f32),
            last_action=np.zeros((E, A, 2), f32),
            segment=np.zeros((E, A), np.int32),
            progress=np.zeros((E, A), f64),
            status=np.full((E, A), ABSENT, np.int8),
            outcome_step=np.full((E, A), -1, np.int32),
            anchor=np.zeros((E, A, 2), f64),
            anchor_step=np.zeros((E, A), np.int32),
            collided=np.zeros((E, A), np.bool_),
            offroad=np.zeros((E, A), np.bool_),
            alpha=alpha,
            episode_step=np.zeros(E, np.int32),
        )


class Outputs(NamedTuple):
    """What the kernels write for the caller; (E, A) float32 rewards of the last step."""

    obs: np.ndarray  # (E, A, D) float32
    final_obs: np.ndarray  # (E, A, D) float32: last observation before an auto-reset
    reward: np.ndarray  # reward_self + reward_coop
    reward_self: np.ndarray  # alpha r_d + r_p (r_d + r_p with nobody in range)
    reward_coop: np.ndarray  # (1 - alpha) * sum of in-range others' r_d
    reward_dense: np.ndarray  # r_d alone
    reward_terminal: np.ndarray  # r_p alone
    env_done: np.ndarray  # (E,) bool: the env's episode has ended

    @classmethod
    def allocate(cls, envs: int, agents: int, obs_dim: int) -> Outputs:
        E, A = envs, agents
        return cls(
            obs=np.zeros((E, A, obs_dim), f32),
            final_obs=np.zeros((E, A, obs_dim), f32),
            reward=np.zeros((E, A), f32),
            reward_self=np.zeros((E, A), f32),
            reward_coop=np.zeros((E, A), f32),
            reward_dense=np.zeros((E, A), f32),
            reward_terminal=np.zeros((E, A), f32),
            env_done=np.zeros(E, np.bool_),
        )


class Logs(NamedTuple):
    """Log replay: which cars follow a log, and their logs (see the ``kernels`` module doc).
    The engine gives the pose and command buffers their horizon + 1 rows on its first
    ``set_replay``; they have one row until then."""

    replay: np.ndarray  # (E, A) bool: the car is replayed
    pose: np.ndarray  # (E, A, T1, 4) float64: x, y, yaw, speed after t steps
    command: np.ndarray  # (E, A, T1, 2) float32: accel [m/s^2], steer [rad] from t
    outcome: np.ndarray  # (E, A) int8: its recorded end status
    outcome_step: np.ndarray  # (E, A) int32: and the step it ends on

    @classmethod
    def allocate(cls, envs: int, agents: int, rows: int = 1) -> Logs:
        E, A = envs, agents
        return cls(
            replay=np.zeros((E, A), np.bool_),
            pose=np.zeros((E, A, rows, 4), f64),
            command=np.zeros((E, A, rows, 2), f32),
            outcome=np.full((E, A), ABSENT, np.int8),
            outcome_step=np.full((E, A), -1, np.int32),
        )


class Config(NamedTuple):
    """What is fixed for an engine."""

    params: np.ndarray  # (N_PARAMS,) float64: a Params vector
    ray_dirs: np.ndarray  # (R, 2) float64: lidar ray directions in the car's frame
    route_points: int  # route points in an observation
    nearest: int  # nearest cars in an observation


class Params(NamedTuple):
    """The engine's parameters; the field order is their index in ``Config.params``."""

    dt: float  # step [s]
    v_max: float  # [m/s]
    v_min: float  # [m/s]
    accel_max: float  # [m/s^2] at action 1
    steer_max: float  # [rad] at action 1
    car_length: float  # [m]
    car_width: float  # [m]
    lidar_range: float  # [m]
    route_spacing: float  # between route points [m]
    deadlock_steps: float  # still this many steps is a deadlock (0: no deadlock)
    deadlock_distance: float  # moving less than this is still [m]
    horizon: float  # steps of an episode
    k1_progress: float  # dense reward per metre of progress
    k2_speed: float  # dense reward per unit of speed / v_max
    r_goal: float  # terminal rewards
    r_collision: float
    r_offroad: float
    r_timeout: float
    r_deadlock: float
    coop_radius: float  # others within it mix into the reward [m]
    car_range: float  # cars farther than this are not observed [m]
    zones: float  # obstacle zones in an observation
    observe: float  # 1: write every car's observation after a step; 0: skip (nobody reads it)

    def vector(self) -> np.ndarray:
        return np.array(self, np.float64)


INDEX = Params(*range(len(Params._fields)))
"""The index of each parameter in the vector."""
N_PARAMS = len(INDEX)
P_DT = INDEX.dt
P_VMAX = INDEX.v_max
P_VMIN = INDEX.v_min
P_AMAX = INDEX.accel_max
P_SMAX = INDEX.steer_max
P_CAR_L = INDEX.car_length
P_CAR_W = INDEX.car_width
P_RANGE = INDEX.lidar_range
P_ROUTE_SP = INDEX.route_spacing
P_DEAD_STEPS = INDEX.deadlock_steps
P_DEAD_DIST = INDEX.deadlock_distance
P_HORIZON = INDEX.horizon
P_K1 = INDEX.k1_progress
P_K2 = INDEX.k2_speed
P_R_GOAL = INDEX.r_goal
P_R_COLL = INDEX.r_collision
P_R_OFF = INDEX.r_offroad
P_R_TIMEOUT = INDEX.r_timeout
P_R_DEAD = INDEX.r_deadlock
P_RADIUS = INDEX.coop_radius
P_CAR_RANGE = INDEX.car_range
P_ZONES = INDEX.zones
P_OBSERVE = INDEX.observe
