"""``narrow_road_v0``: a PettingZoo ``ParallelEnv`` over the batched engine (one env).

>>> from pemn_datagen.envs import narrow_road_v0
>>> env = narrow_road_v0.parallel_env(level=1, alphas=(0.2, 0.8))
>>> obs, infos = env.reset(seed=0)
>>> obs, rew, term, trunc, infos = env.step({a: env.action_space(a).sample() for a in env.agents})

Agents are named by the end they enter from, in the engine's agent order: ``left_0``,
``left_1``, ... (drive +s) then ``right_0``, ... (drive -s); ``_0`` leads its queue.

- A car still waiting out its start delay (engine status ``pending``) is in ``agents``: its
  action is ignored and its observation is zeros until it enters the road.
- A car left out of a solo episode (status ``absent``) is not in ``agents`` at all.
- A car whose episode ends is *terminated* (goal, collision, offroad, deadlock) or
  *truncated* (timeout, pending cars included) and leaves ``agents`` after that step. Its
  last observation is the engine's observation at that step (for bootstrapping); a pending
  car that times out gets zeros.

Seeding: ``reset(seed=s)`` restarts the engine's map stream at seed ``s % 2**24`` (the engine
takes seeds in [0, 2**24)); ``reset()`` draws the next map of the current stream. A fresh env
starts at the spec's ``seed``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from ..config import Spec, default_spec, load_spec
from ..scenario import box_corners
from ..sim import kernels as K
from ..sim.engine import SPLITS, NarrowRoadEngine, check_alphas, check_seed

SEED_MODULUS = 2**24
"""Engine seeds lie in [0, 2**24); larger or negative seeds are taken modulo this."""

_TERMINATED = (K.GOAL, K.COLLISION, K.OFFROAD, K.DEADLOCK)
_LIVE = (K.IN_PLAY, K.PENDING)


def parallel_env(**kwargs: Any) -> NarrowRoadParallelEnv:
    """The narrow-road ParallelEnv; keyword arguments as :class:`NarrowRoadParallelEnv`."""
    return NarrowRoadParallelEnv(**kwargs)


def _resolve_spec(spec: object) -> Spec:
    if spec is None:
        return default_spec()
    if isinstance(spec, Spec):
        return spec
    if isinstance(spec, (str, os.PathLike)):
        return load_spec(spec)
    raise TypeError(f"spec: expected a Spec, a spec file path or None, got {type(spec).__name__}")


class NarrowRoadParallelEnv(ParallelEnv):
    """One narrow-road episode at a time, every car an agent.

    Args:
        level: difficulty level, one of the spec's ``levels``.
        alphas: personality (selfishness, in [0, 1]): one number for every car, a
            ``(left, right)`` pair (per end), or one per agent in ``possible_agents`` order.
        spec: a :class:`~pemn_datagen.config.Spec`, a spec file path, or None for the default
            ``specs/level1-6.yaml``.
        split: map seed range, ``train``, ``val`` or ``test`` (disjoint maps).
        render_mode: None or ``"rgb_array"``.
    """

    metadata = {"name": "narrow_road_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(
        self,
        level: int = 1,
        alphas: object = (0.5, 0.5),
        spec: Spec | str | os.PathLike | None = None,
        split: str = "train",
        render_mode: str | None = None,
    ):
        self.spec = _resolve_spec(spec)
        if isinstance(level, bool) or not isinstance(level, (int, np.integer)):
            raise ValueError(f"level: must be an integer level number, got {level!r}")
        self.level = int(level)
        self.level_spec = self.spec.level(self.level)  # ValueError naming `level` if unknown
        if split not in SPLITS:
            raise ValueError(f"split: unknown split {split!r}; use one of {sorted(SPLITS)}")
        self.split = split
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode: {render_mode!r} is not supported; use None or "
                f"{' or '.join(map(repr, self.metadata['render_modes']))}"
            )
        self.render_mode = render_mode

        n_end = self.level_spec.spawn.agents_per_end
        # the map sampler's convention: the first n_end cars enter at s = 0 (+1), then the rest
        self._direction = np.array([1] * n_end + [-1] * n_end, dtype=np.int8)
        self.roles = ["left" if d > 0 else "right" for d in self._direction]
        self.possible_agents = [f"left_{k}" for k in range(n_end)] + [
            f"right_{k}" for k in range(n_end)
        ]
        self._index = {name: a for a, name in enumerate(self.possible_agents)}
        self._alpha = self._expand_alphas(alphas)

        self._seed = self.spec.seed % SEED_MODULUS
        self._engine = self._make_engine(self._seed)
        n_agents = len(self.possible_agents)
        dim = self._engine.obs_dim
        rays = self.spec.engine.lidar_rays
        low = np.full(dim, -np.inf, np.float32)
        high = np.full(dim, np.inf, np.float32)
        low[:rays], high[:rays] = 0.0, 1.0  # lidar distances / range
        self.observation_spaces = {
            name: spaces.Box(low, high, (dim,), np.float32) for name in self.possible_agents
        }
        self.action_spaces = {
            name: spaces.Box(-1.0, 1.0, (2,), np.float32) for name in self.possible_agents
        }
        self.state_space = spaces.Box(-np.inf, np.inf, (4 * n_agents,), np.float32)
        self.agents: list[str] = []
        self._started = False
        self._rew_self = np.zeros(n_agents, np.float64)
        self._rew_coop = np.zeros(n_agents, np.float64)

    # ------------------------------------------------------------------ setup
    def _expand_alphas(self, alphas: object) -> np.ndarray:
        n = len(self.possible_agents)
        try:
            arr = np.asarray(alphas, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"alphas: must be numbers in [0, 1], got {alphas!r}") from None
        check_alphas(arr, arr.shape)  # range check, message naming `alphas`
        if arr.ndim == 0:
            return np.full(n, float(arr))
        if arr.shape == (2,):  # (left, right): one per end
            return np.where(self._direction > 0, arr[0], arr[1])
        if arr.shape == (n,):
            return arr.copy()
        raise ValueError(
            f"alphas: give one alpha, a (left, right) pair or one per agent ({n}: "
            f"{', '.join(self.possible_agents)}), got shape {arr.shape}"
        )

    def _make_engine(self, seed: int) -> NarrowRoadEngine:
        return NarrowRoadEngine(
            self.spec,
            self.level,
            num_envs=1,
            seed=seed,
            split=self.split,
            alphas=self._alpha[None].astype(np.float32),
            autoreset=False,
        )

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    @property
    def map_seed(self) -> int:
        """Seed of the current episode's map (``scenario.sample_map``); -1 before reset."""
        return int(self._engine.map_seeds[0]) if self._started else -1

    # ------------------------------------------------------------------ API
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        if seed is not None:
            self._seed = check_seed(seed) % SEED_MODULUS
            self._engine = self._make_engine(self._seed)
        eng = self._engine
        eng.reset()
        if not np.array_equal(eng.direction[0], self._direction):
            raise RuntimeError(
                f"map {eng.map_seeds[0]}: agent directions {eng.direction[0].tolist()} do not "
                f"follow the left-then-right order of {self.possible_agents}"
            )
        self._started = True
        self._rew_self[:] = 0.0
        self._rew_coop[:] = 0.0
        status = eng.status[0]
        self.agents = [n for n in self.possible_agents if status[self._index[n]] != K.ABSENT]
        poses = eng.poses()[0]
        obs = {n: eng.obs[0, self._index[n]].copy() for n in self.agents}
        infos = {n: self._info(n, status, poses) for n in self.agents}
        return obs, infos

    def _check_action(self, name: str, action: object) -> np.ndarray:
        arr = np.asarray(action)
        if arr.dtype.kind not in "iuf":
            raise ValueError(f"actions[{name!r}]: expected real numbers, got dtype {arr.dtype}")
        if arr.shape != (2,):
            raise ValueError(
                f"actions[{name!r}]: expected shape (2,) (accel, steer), got {arr.shape}"
            )
        if not np.isfinite(arr).all():
            raise ValueError(f"actions[{name!r}]: non-finite value in {arr.tolist()}")
        return arr

    def step(self, actions: Mapping[str, object]) -> tuple[dict, dict, dict, dict, dict]:
        if not self._started:
            raise RuntimeError("step: call reset() first")
        if not self.agents:
            raise RuntimeError("step: the episode is over (no agents left); call reset()")
        if not isinstance(actions, Mapping):
            raise ValueError(
                f"actions: expected a dict of agent name -> action, got {type(actions).__name__}"
            )
        unknown = [k for k in actions if k not in self._index]
        if unknown:
            raise ValueError(
                f"actions: unknown agent(s) {unknown}; agents are {self.possible_agents}"
            )
        missing = [n for n in self.agents if n not in actions]
        if missing:
            raise ValueError(f"actions: no action for live agent(s) {missing}")
        eng = self._engine
        buf = np.zeros((1, len(self.possible_agents), 2), np.float32)
        for n in self.agents:  # actions of agents already out are ignored
            buf[0, self._index[n]] = self._check_action(n, actions[n])
        out = eng.step(buf)
        self._rew_self[:] = out.reward_self[0]
        self._rew_coop[:] = out.reward_coop[0]
        status = eng.status[0]
        poses = eng.poses()[0]
        obs, rewards, terminations, truncations, infos = {}, {}, {}, {}, {}
        for n in self.agents:
            a = self._index[n]
            st = int(status[a])
            obs[n] = eng.obs[0, a].copy()
            rewards[n] = float(out.reward[0, a])
            terminations[n] = st in _TERMINATED
            truncations[n] = st == K.TIMEOUT
            infos[n] = self._info(n, status, poses)
        self.agents = [n for n in self.agents if status[self._index[n]] in _LIVE]
        return obs, rewards, terminations, truncations, infos

    def _info(self, name: str, status: np.ndarray, poses: np.ndarray) -> dict[str, Any]:
        a = self._index[name]
        st = int(status[a])
        return {
            "pose": tuple(float(v) for v in poses[a]),
            "outcome": K.OUTCOME_NAMES[st],
            "pending": st == K.PENDING,
            "reward_self": float(self._rew_self[a]),
            "reward_coop": float(self._rew_coop[a]),
            "alpha": float(self._alpha[a]),
            "role": self.roles[a],
        }

    def state(self) -> np.ndarray:
        """All agents' (x, y, yaw, speed), in ``possible_agents`` order, flat float32."""
        return self._engine.poses()[0].reshape(-1).astype(np.float32)

    # ------------------------------------------------------------------ render
    def render(self) -> np.ndarray | None:
        """Top-down RGB frame (H, W, 3) uint8 of the road, obstacles and cars."""
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render: no render_mode was given; construct the env with render_mode='rgb_array'"
            )
            return None
        if not self._started:
            raise RuntimeError("render: call reset() first")
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        eng = self._engine
        road = eng.maps[0]
        left, right = road.edges()
        pts = np.concatenate([left, right])
        lo, hi = pts.min(axis=0) - 4.0, pts.max(axis=0) + 4.0
        span = hi - lo
        scale = min(800.0 / span[0], 800.0 / span[1])  # px per metre
        dpi = 100
        width, height = max(round(span[0] * scale), 64), max(round(span[1] * scale), 64)
        fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi, facecolor="#5a8f3c")
        canvas = FigureCanvasAgg(fig)
        ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
        ax.fill(*np.concatenate([left, right[::-1]]).T, color="#b0b0b0", zorder=0)
        ax.plot(*left.T, color="white", lw=1.0)
        ax.plot(*right.T, color="white", lw=1.0)
        ax.plot(*road.centerline.T, color="white", lw=0.5, ls="--")
        for c in road.obstacle_corners():
            ax.fill(*c.T, color="#6b3f1f", zorder=1)
        es = self.spec.engine
        status = eng.status[0]
        for a, pose in enumerate(eng.poses()[0]):
            st = int(status[a])
            if not K.is_body(st) and st != K.PENDING:
                continue  # absent, or reached the goal and left the road
            box = np.array([[pose[0], pose[1], pose[2], es.car_length_m, es.car_width_m]])
            color = "#1f5fbf" if self._direction[a] > 0 else "#e07b00"
            crashed = st in (K.COLLISION, K.OFFROAD)
            ax.fill(
                *box_corners(box)[0].T,
                fc=color,
                alpha=0.4 if st == K.PENDING else 1.0,
                ec="red" if crashed else "black",
                lw=1.5 if crashed else 0.5,
                zorder=2,
            )
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_axis_off()
        canvas.draw()
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        self.agents = []
        self._started = False
