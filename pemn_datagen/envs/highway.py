"""The narrow-road scenario as a highway-env environment: the reference the engine is checked
against.

>>> env = make_highway_env(spec, level=1, seed=0, render_mode="rgb_array")
>>> obs, info = env.reset()                 # (A, D) float32: the engine's observation
>>> obs, reward, terminated, truncated, info = env.step(actions)   # (A, 2) in [-1, 1]
>>> frame = env.render()                    # (H, W, 3) uint8

or ``gymnasium.make("pemn/NarrowRoad-v0", config={"spec": spec, "level": 1})`` (registered on
import of this module).

Built from highway-env pieces: a ``RoadNetwork`` with one lane per direction (``NarrowRoadLane``,
a ``PolyLaneFixedWidth`` on the centreline offset by -+ half_width / 2; right-hand traffic, so
the left car drives +s in d < 0), highway-env ``Obstacle`` objects for the obstacle boxes, and
``PemnVehicle`` cars: highway-env's kinematic bicycle ``Vehicle`` whose speed is kept in
[v_min, v_max] the way the engine keeps it. One vehicle step per env step
(simulation_frequency = policy_frequency = 1 / dt).

Where it follows the engine rather than highway-env's defaults, on purpose:

- Actions are cast to float32 and clipped to [-1, 1] (the engine's ``check_actions``), then
  applied with ``vehicle.act`` as ``u * accel_max`` and ``u * steer_max_rad``. highway-env's
  ``ContinuousAction`` maps them with ``lmap`` (-a + (u + 1) a), which differs from ``u * a`` in
  the last bit for about half of all steering values; the action *space* is still highway-env's
  ``MultiAgentAction`` of ``ContinuousAction``.
- Collisions are highway-env's ``handle_collisions`` called with dt = 0, so ``crashed`` means the
  boxes actually overlap now (touching counts), as in the engine. highway-env's predictive
  ``will_intersect`` / ``impact`` (which flags a crash one step ahead and shifts the car) is not
  reproduced unless ``config["predictive_collisions"]`` is True (stock highway-env behaviour).
- Status bookkeeping mirrors ``kernels.step_kernel``, codes of ``sim.codes`` (IN_PLAY ...);
  collision (``crashed``) before off road (any footprint corner farther from the centreline
  polyline than the half width there, by exact projection) before goal (route coordinate of the
  car's centre >= goal_r); a crashed or off-road car stops at once (speed 0) and stays on the road
  as a body that is no longer stepped (so highway-env's crashed override never runs); a car at its
  goal leaves ``road.vehicles``; a pending car (start delay) joins ``road.vehicles`` at its start
  step; deadlock and timeout as in the engine. Rewards are the engine's (dense r_d, terminal r_p,
  personality mixing with ``config["alphas"]``), per agent in ``info["agents_rewards"]``; the
  scalar reward is their sum.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import gymnasium
import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import action_factory
from highway_env.envs.common.graphics import EnvViewer
from highway_env.envs.common.observation import ObservationType
from highway_env.road.lane import LineType, PolyLaneFixedWidth
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Obstacle

from ..config import EngineSpec, Spec, default_spec, load_spec
from ..scenario import RoadMap, box_corners, project_polyline, sample_map
from ..sim import kernels as K
from ..sim import reference
from ..sim.engine import check_alphas, map_seed

ENV_ID = "pemn/NarrowRoad-v0"

RED = (255, 100, 100)
LEFT_COLOR = (50, 200, 0)
RIGHT_COLOR = (100, 200, 255)


class PemnVehicle(Vehicle):
    """highway-env's kinematic bicycle ``Vehicle``; the one change is that the speed stays in
    [MIN_SPEED, MAX_SPEED] exactly as in the engine: the acceleration is clamped to
    [(MIN_SPEED - v) / dt, (MAX_SPEED - v) / dt] (highway-env clamps only once the speed is
    already out of range, with a gain of 1 / s)."""

    DT = 0.1  # [s] until ``step`` is called with its dt

    @classmethod
    def from_spec(cls, road: Road | None, pose: np.ndarray, engine: EngineSpec) -> PemnVehicle:
        """A car at pose (x, y, yaw, speed) with the spec's size and speed range."""
        v = cls(road, [float(pose[0]), float(pose[1])], float(pose[2]), float(pose[3]))
        v.LENGTH = engine.car_length_m
        v.WIDTH = engine.car_width_m
        v.diagonal = math.sqrt(v.LENGTH**2 + v.WIDTH**2)
        v.MIN_SPEED = engine.v_min_mps
        v.MAX_SPEED = engine.v_max_mps
        v.DT = engine.dt_s
        return v

    def step(self, dt: float) -> None:
        self.DT = dt
        super().step(dt)

    def clip_actions(self) -> None:
        if self.crashed:  # highway-env's override, kept; the env never steps a crashed car
            self.action["steering"] = 0
            self.action["acceleration"] = -1.0 * self.speed
        self.action["steering"] = float(self.action["steering"])
        acc = float(self.action["acceleration"])
        dt = self.DT
        self.action["acceleration"] = min(
            max(acc, (self.MIN_SPEED - self.speed) / dt), (self.MAX_SPEED - self.speed) / dt
        )


class NarrowRoadLane(PolyLaneFixedWidth):
    """highway-env's ``PolyLaneFixedWidth`` (cheap to build: PolyLane samples its width with a
    Python loop, ~0.25 s for a 250 m lane, and floors it at 4 m) whose ``width_at`` follows the
    map's half width, so that the drawn lane lines sit on the road edges and centre line."""

    def __init__(self, points: np.ndarray, widths: np.ndarray, line_types: tuple) -> None:
        super().__init__(
            [tuple(p) for p in points], width=float(np.mean(widths)), line_types=line_types
        )
        seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
        self._s = np.concatenate([[0.0], np.cumsum(seg)])
        self._w = np.asarray(widths, dtype=np.float64)

    def width_at(self, longitudinal: float) -> float:
        return float(np.interp(longitudinal, self._s, self._w))


def build_road(road_map: RoadMap, np_random=None, record_history: bool = False) -> Road:
    """The map as a highway-env ``Road``: two lanes and the obstacles (no vehicles yet)."""
    c, hw = road_map.centerline, road_map.half_width
    n = road_map.normals()
    off = n * (hw / 2)[:, None]
    net = RoadNetwork()
    # the left car's lane: d = -hw/2, drives +s; its right line is the road edge
    net.add_lane(
        "west", "east", NarrowRoadLane(c - off, hw, (LineType.CONTINUOUS, LineType.STRIPED))
    )
    # the right car's lane: d = +hw/2, drives -s (points reversed); the centre line is drawn once
    net.add_lane(
        "east",
        "west",
        NarrowRoadLane((c + off)[::-1], hw[::-1], (LineType.CONTINUOUS, LineType.NONE)),
    )
    road = Road(network=net, np_random=np_random, record_history=record_history)
    for cx, cy, yaw, length, width in road_map.obstacles:
        o = Obstacle(road, [cx, cy], heading=float(yaw))
        o.LENGTH = float(length)
        o.WIDTH = float(width)
        o.diagonal = math.sqrt(o.LENGTH**2 + o.WIDTH**2)
        road.objects.append(o)
    return road


def off_road(road_map: RoadMap, pose: np.ndarray, engine: EngineSpec) -> bool:
    """Whether any footprint corner lies farther from the centreline polyline than the half
    width there (exact projection onto the nearest segment, as the engine's off-road test)."""
    box = np.array([[pose[0], pose[1], pose[2], engine.car_length_m, engine.car_width_m]])
    corners = box_corners(box)[0]
    _, d, j = project_polyline(road_map.centerline, road_map.s, corners)
    cl, hw = road_map.centerline, road_map.half_width
    seg = cl[j + 1] - cl[j]
    t = np.clip(np.sum((corners - cl[j]) * seg, axis=1) / np.sum(seg * seg, axis=1), 0.0, 1.0)
    half = hw[j] + t * (hw[j + 1] - hw[j])
    return bool(np.any(np.abs(d) > half))


class NarrowRoadObservation(ObservationType):
    """The engine's observation (A, D) float32, computed by ``reference.observe``."""

    def space(self) -> spaces.Box:
        env = self.env
        return spaces.Box(-np.inf, np.inf, (env.num_agents, env.obs_dim), dtype=np.float32)

    def observe(self) -> np.ndarray:
        return self.env.observe_agents()


class _Viewer(EnvViewer):
    """highway-env's viewer, centred on the whole map rather than on the first car."""

    def window_position(self) -> np.ndarray:
        return self.env.view_centre()


class NarrowRoadHighwayEnv(AbstractEnv):
    """Narrow-road meeting scenario on highway-env (see the module docstring).

    Config keys besides highway-env's: ``spec`` (a Spec, a path to a spec YAML, or None for
    ``spec.default_spec()``, i.e. ``specs/level1-6.yaml``), ``level``, ``seed`` and ``split``
    (the map stream: episode k plays the map ``map_seed(split, seed, k)``, the same stream as a
    one-env engine; ``reset(seed=s)`` restarts it at seed s), ``road_map`` (a fixed RoadMap;
    ``reset(options={"road_map": m})`` plays m once), ``alphas`` (personalities for the reward
    mixing), ``predictive_collisions`` (stock highway-env collision handling).
    ``scaling`` None fits the whole map in the screen.
    """

    metadata = {"render_modes": ["human", "rgb_array"]}

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        self._spec_src: object = object()
        self.road_map: RoadMap | None = None
        self._stream_seed = 0
        self._episode = 0
        self._options_map: RoadMap | None = None
        super().__init__(config, render_mode)
        # the reset inside AbstractEnv.__init__ does not use up a map of the stream
        self._stream_seed = int(self.config["seed"])
        self._episode = 0

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            {
                "spec": None,
                "level": 1,
                "seed": 0,
                "split": "train",
                "road_map": None,
                "alphas": 0.5,
                "predictive_collisions": False,
                "action": {
                    "type": "MultiAgentAction",
                    "action_config": {"type": "ContinuousAction", "clip": True},
                },
                "simulation_frequency": 10,
                "policy_frequency": 10,
                "screen_width": 1000,
                "screen_height": 400,
                "scaling": None,
                "centering_position": [0.5, 0.5],
            }
        )
        return config

    # ------------------------------------------------------------------ setup
    def configure(self, config: dict | None) -> None:
        super().configure(config)
        src = self.config["spec"]
        if src is not self._spec_src:
            self._spec_src = src
            if src is None:
                spec = default_spec()
            elif isinstance(src, Spec):
                spec = src
            elif isinstance(src, (str, Path)):
                spec = load_spec(src)
            else:
                raise TypeError(f"config['spec']: a Spec, a path or None, got {type(src).__name__}")
            self.pemn_spec = spec
        self.level_spec = self.pemn_spec.level(int(self.config["level"]))
        es = self.engine_spec = self.pemn_spec.engine
        self.num_agents = 2 * self.level_spec.spawn.agents_per_end
        self.obs_dim = K.obs_size(es.lidar_rays, es.route_points, es.nearest_cars, es.route_zones)
        self.dt = es.dt_s
        self.config["simulation_frequency"] = self.config["policy_frequency"] = 1.0 / es.dt_s
        ac = self.config["action"].get("action_config", {})
        ac["acceleration_range"] = (-es.accel_max, es.accel_max)
        ac["steering_range"] = (-es.steer_max_rad, es.steer_max_rad)
        self.alpha = check_alphas(self.config["alphas"], (1, self.num_agents))[0]
        if "seed" in (config or {}):
            self._stream_seed = int(self.config["seed"])
            self._episode = 0

    def define_spaces(self) -> None:
        self.observation_type = NarrowRoadObservation(self)
        self.action_type = action_factory(self, self.config["action"])
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:  # engine seeds lie in [0, 2**24), as narrow_road_v0 takes them
            self._stream_seed = int(seed) % 2**24
            self._episode = 0
        self._options_map = (options or {}).get("road_map")
        return super().reset(seed=seed, options=options)

    def _next_map(self) -> RoadMap:
        if self._options_map is not None:
            m, self._options_map = self._options_map, None
        elif self.config["road_map"] is not None:
            m = self.config["road_map"]
        else:
            seed = map_seed(self.config["split"], self._stream_seed, self._episode)
            self._episode += 1
            m = sample_map(self.level_spec, self.engine_spec, seed)
        if m.num_agents != self.num_agents:
            raise ValueError(f"road_map: {m.num_agents} agents, level has {self.num_agents}")
        return m

    def _reset(self) -> None:
        m = self.road_map = self._next_map()
        es = self.engine_spec
        A = self.num_agents
        self.road = build_road(m, self.np_random, self.config["show_trajectories"])
        self.controlled_vehicles = [
            PemnVehicle.from_spec(self.road, m.spawn[a], es) for a in range(A)
        ]
        self.status = np.full(A, K.IN_PLAY, np.int8)
        self.status[m.start_step > 0] = K.PENDING
        self.status[~m.present] = K.ABSENT
        for a, v in enumerate(self.controlled_vehicles):
            v.color = LEFT_COLOR if m.direction[a] > 0 else RIGHT_COLOR
            if self.status[a] == K.IN_PLAY:
                self.road.vehicles.append(v)
        self.t = 0
        self.last_u = np.zeros((A, 2), np.float32)
        self.outcome_step = np.full(A, -1, np.int32)
        self.route_r = np.array([self._route(a) for a in range(A)])
        self.anchor = m.spawn[:, :2].copy()
        self.anchor_step = np.zeros(A, np.int32)
        self.agent_rewards = np.zeros(A, np.float32)
        self.agent_rewards_dense = np.zeros(A, np.float32)
        self.agents_done = np.zeros(A, bool)
        self.env_done = False

    # ------------------------------------------------------------------ state views
    def kin(self) -> np.ndarray:
        """(A, 4) x, y, heading (unwrapped), speed of every car."""
        return np.array(
            [[v.position[0], v.position[1], v.heading, v.speed] for v in self.controlled_vehicles],
            dtype=np.float64,
        )

    def _route(self, a: int) -> float:
        m = self.road_map
        s, _, _ = m.project(self.controlled_vehicles[a].position)
        return float(s) if m.direction[a] > 0 else m.length - float(s)

    def observe_agents(self) -> np.ndarray:
        """The engine's observation: ``reference.observe`` for the cars in play, plus the last
        observation of each car whose episode ended at this step (as the engine gives it, for
        bootstrapping); zeros for the rest."""
        if self.road_map is None:
            return np.zeros((self.num_agents, self.obs_dim), np.float32)
        kin, horizon = self.kin(), self.level_spec.horizon_steps
        obs = reference.observe(
            self.road_map,
            kin,
            self.status,
            self.last_u,
            self.t,
            horizon,
            self.engine_spec,
            self.outcome_step,
        )
        return obs

    # ------------------------------------------------------------------ dynamics
    def _check_action(self, action) -> np.ndarray:
        if action is None:
            return np.zeros((self.num_agents, 2), np.float32)
        u = np.asarray(action, dtype=np.float32).reshape(self.num_agents, 2)
        if not np.isfinite(u).all():
            raise ValueError("actions: non-finite value")
        return np.clip(u, np.float32(-1.0), np.float32(1.0))

    def _simulate(self, action=None) -> None:
        es, rw = self.engine_spec, self.pemn_spec.reward
        m = self.road_map
        A, dt = self.num_agents, self.dt
        vs = self.controlled_vehicles
        u = self._check_action(action)
        self.t += 1
        self.steps += 1
        t = self.t
        was = self.status == K.IN_PLAY
        r_old = self.route_r.copy()
        rd = np.zeros(A)
        rp = np.zeros(A)
        # --- kinematics: one highway-env vehicle step of the cars in play ---
        for a in np.flatnonzero(was):
            self.last_u[a] = u[a]
            vs[a].act(
                {
                    "acceleration": float(u[a, 0]) * es.accel_max,
                    "steering": float(u[a, 1]) * es.steer_max_rad,
                }
            )
            vs[a].step(dt)
            self.route_r[a] = self._route(a)
        # --- collisions: as highway-env's Road.step, on actual overlap (dt = 0) ---
        cdt = dt if self.config["predictive_collisions"] else 0.0
        bodies = self.road.vehicles
        for i, veh in enumerate(bodies):
            for other in bodies[i + 1 :]:
                veh.handle_collisions(other, cdt)
            for other in self.road.objects:
                veh.handle_collisions(other, cdt)
        if not self.config["predictive_collisions"]:
            for veh in bodies:
                veh.impact = None
        kin = self.kin()
        # --- outcomes and dense rewards ---
        for a in np.flatnonzero(was):
            rd[a] = rw.k1_progress * (self.route_r[a] - r_old[a]) + rw.k2_speed * kin[a, 3] / (
                es.v_max_mps
            )
            if vs[a].crashed:
                self.status[a] = K.COLLISION
                rp[a] = rw.collision
            elif off_road(m, kin[a], es):
                self.status[a] = K.OFFROAD
                rp[a] = rw.offroad
            elif self.route_r[a] >= m.goal_r:
                self.status[a] = K.GOAL
                rp[a] = rw.goal
            if self.status[a] != K.IN_PLAY:
                self.outcome_step[a] = t
                if self.status[a] == K.GOAL:
                    self.road.vehicles.remove(vs[a])
                else:  # crashed cars stop where they are
                    vs[a].speed = 0.0
                    vs[a].color = RED
        kin = self.kin()
        # --- deadlock: every car in play moved less than a set distance for a set time ---
        play = np.flatnonzero(self.status == K.IN_PLAY)
        pending = np.any(self.status == K.PENDING)
        dead_steps = 0 if es.deadlock_time_s is None else round(es.deadlock_time_s / es.dt_s)
        all_still = True
        for a in play:
            dx, dy = kin[a, 0] - self.anchor[a, 0], kin[a, 1] - self.anchor[a, 1]
            if dx * dx + dy * dy > es.deadlock_distance_m**2:
                self.anchor[a] = kin[a, :2]
                self.anchor_step[a] = t
            if t - self.anchor_step[a] < dead_steps:
                all_still = False
        if dead_steps > 0 and len(play) > 0 and not pending and all_still:
            self.status[play] = K.DEADLOCK
            self.outcome_step[play] = t
            rp[play] += rw.deadlock
        # --- timeout ---
        if t >= self.level_spec.horizon_steps:
            for a in range(A):
                if self.status[a] in (K.IN_PLAY, K.PENDING):
                    if self.status[a] == K.IN_PLAY:
                        rp[a] += rw.timeout
                    self.status[a] = K.TIMEOUT
                    self.outcome_step[a] = t
        # --- personality mixing: r = alpha r_d + (1 - alpha) sum_j r_d,j (in range) + r_p ---
        rew = np.zeros(A)
        for a in np.flatnonzero(was):
            near = [
                b
                for b in np.flatnonzero(was)
                if b != a
                and (kin[b, 0] - kin[a, 0]) ** 2 + (kin[b, 1] - kin[a, 1]) ** 2
                <= rw.coop_radius_m**2
            ]
            al = float(self.alpha[a])
            if near:
                rew[a] = al * rd[a] + rp[a] + (1.0 - al) * sum(rd[b] for b in near)
            else:
                rew[a] = rd[a] + rp[a]
        self.agent_rewards = rew.astype(np.float32)
        self.agent_rewards_dense = rd.astype(np.float32)
        self.agents_done = was & (self.status != K.IN_PLAY)
        # --- cars whose start delay is over enter the road ---
        for a in range(A):
            if self.status[a] == K.PENDING and t >= m.start_step[a]:
                self.status[a] = K.IN_PLAY
                self.anchor[a] = kin[a, :2]
                self.anchor_step[a] = t
                self.road.vehicles.append(vs[a])
        self.env_done = not np.any((self.status == K.IN_PLAY) | (self.status == K.PENDING))

    # ------------------------------------------------------------------ gym API
    def _reward(self, action) -> float:
        return float(np.sum(self.agent_rewards))

    def _is_truncated(self) -> bool:
        return bool(self.env_done and self.t >= self.level_spec.horizon_steps)

    def _is_terminated(self) -> bool:
        return bool(self.env_done and not self._is_truncated())

    def _info(self, obs, action=None) -> dict:
        return {
            "status": self.status.copy(),
            "outcome": tuple(K.OUTCOME_NAMES[s] for s in self.status),
            "agents_rewards": tuple(float(r) for r in self.agent_rewards),
            "agents_rewards_dense": tuple(float(r) for r in self.agent_rewards_dense),
            "agents_terminated": tuple(bool(d) for d in self.agents_done),
            "crashed": tuple(bool(v.crashed) for v in self.controlled_vehicles),
            "speed": tuple(float(v.speed) for v in self.controlled_vehicles),
            "t": self.t,
            "map_seed": None if self.road_map is None else self.road_map.seed,
        }

    # ------------------------------------------------------------------ rendering
    def view_centre(self) -> np.ndarray:
        if self.road_map is None:
            return np.zeros(2)
        c = self.road_map.centerline
        return 0.5 * (c.min(axis=0) + c.max(axis=0))

    def _fit_scaling(self) -> float:
        c = self.road_map.centerline
        ext = c.max(axis=0) - c.min(axis=0) + 2 * float(self.road_map.half_width.max()) + 10.0
        return float(
            min(self.config["screen_width"] / ext[0], self.config["screen_height"] / ext[1])
        )

    def render(self) -> np.ndarray | None:
        if self.render_mode is not None and self.viewer is None:
            if self.config["offscreen_rendering"]:
                os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
            self.viewer = _Viewer(self)
            # highway-env's viewer draws nothing under SDL_VIDEODRIVER=dummy; offscreen it draws
            # on a plain pygame Surface, which the dummy driver supports
            self.viewer.enabled = True
        if self.viewer is not None and self.config["scaling"] is None and self.road_map is not None:
            self.viewer.sim_surface.scaling = self._fit_scaling()
        return super().render()


def make_highway_env(
    spec: Spec | str | Path | None,
    level: int,
    seed: int = 0,
    road_map: RoadMap | None = None,
    render_mode: str | None = None,
    **config,
) -> NarrowRoadHighwayEnv:
    """The highway-env environment of ``level`` of ``spec`` (extra keywords go to its config)."""
    cfg = {"spec": spec, "level": level, "seed": seed, "road_map": road_map, **config}
    return NarrowRoadHighwayEnv(config=cfg, render_mode=render_mode)


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="pemn_datagen.envs.highway:NarrowRoadHighwayEnv")
