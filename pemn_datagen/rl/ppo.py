"""One PPO core for PeMN and the baselines, stepping the batched engine directly.

Storage is shaped (T steps, E envs, A cars, ...); one batched policy call per step over all
cars; the critics see the whole env (see ``nets``) and are evaluated once per rollout.
PeMN fits two value streams (self, cooperative), and its advantage is the sum of the two
streams' GAE advantages; the baselines fit one.

Reward per algorithm (from the engine's streams):
- pemn:  self = alpha r_d + r_p (r_d + r_p with nobody within 40 m), coop = beta sum r_d,j.
- ippo, mfpo: own reward r_d + r_p (no personality).
- mappo: the team's mean of r_d + r_p over the cars in play.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from ..config import Spec
from ..sim import codes
from ..sim.engine import NarrowRoadEngine
from ..sim.rule import RuleDriver, prior_config
from .nets import STREAMS, Actor, Critic, RunningNorm, valid_rows

log = logging.getLogger(__name__)


class Policy(torch.nn.Module):
    """Observation normaliser + actor + critic; what a checkpoint holds."""

    def __init__(
        self, algo: str, obs_dim: int, n_agents: int, hidden: list[int], conditioned: bool,
        init_log_std: float,
    ):  # fmt: skip
        super().__init__()
        self.algo = algo
        self.obs_dim = obs_dim
        self.n_agents = n_agents
        self.hidden = list(hidden)
        self.conditioned = conditioned
        self.norm = RunningNorm(obs_dim)
        self.actor = Actor(obs_dim, hidden, conditioned, init_log_std)
        self.critic = Critic(algo, obs_dim, n_agents, hidden, conditioned)

    def meta(self) -> dict:
        return {
            "algo": self.algo,
            "obs_dim": self.obs_dim,
            "n_agents": self.n_agents,
            "hidden": self.hidden,
            "conditioned": self.conditioned,
        }

    @torch.no_grad()
    def act(self, obs: np.ndarray, alpha: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Actions (..., 2) for observations (..., D) and personalities (...)."""
        o = self.norm(torch.from_numpy(np.ascontiguousarray(obs)))
        a = torch.from_numpy(np.ascontiguousarray(alpha, dtype=np.float32))
        if deterministic:
            out = self.actor(o, a)
        else:
            out = self.actor.dist(o, a).sample()
        return out.clamp(-1, 1).numpy()


@dataclass
class IterStats:
    agent_steps: int
    episodes: int = 0
    outcomes: dict[str, int] = field(default_factory=dict)
    reward_self: float = 0.0
    reward_coop: float = 0.0
    sps: float = 0.0
    time_env: float = 0.0
    time_infer: float = 0.0
    time_update: float = 0.0
    extra: dict[str, float] = field(default_factory=dict)

    def rate(self, name: str) -> float:
        n = sum(self.outcomes.values())
        return self.outcomes.get(name, 0) / n if n else float("nan")

    def row(self) -> dict:
        return {
            "agent_steps": self.agent_steps,
            "episodes": self.episodes,
            "reward_self": self.reward_self,
            "reward_coop": self.reward_coop,
            "success": self.rate("goal"),
            "collision": self.rate("collision"),
            "offroad": self.rate("offroad"),
            "deadlock": self.rate("deadlock"),
            "timeout": self.rate("timeout"),
            "sps": self.sps,
            **self.extra,
        }


_OUTCOMES = {c: codes.OUTCOME_NAMES[c] for c in codes.ENDED}


def gae(
    rew: torch.Tensor, values: torch.Tensor, done: torch.Tensor, valid: torch.Tensor,
    gamma: float, lam: float,
) -> torch.Tensor:  # fmt: skip
    """Generalised advantage estimates per stream.

    rew (T, E, A, S); values (T + 1, E, A, S), the last row bootstrapping the rollout's
    end; done (T, E, A): the car's episode ended at t (a timeout's bootstrap is already in
    its reward); valid (T, E, A): the car acted at t. Invalid steps get 0 and cut the
    recursion (a car's steps before it entered or after it finished)."""
    done_f = done.float().unsqueeze(-1)
    vmask = valid.float().unsqueeze(-1)
    adv = torch.zeros_like(rew)
    last = torch.zeros_like(rew[0])
    for t in reversed(range(rew.shape[0])):
        nonterm = 1.0 - done_f[t]
        delta = rew[t] + gamma * values[t + 1] * nonterm - values[t]
        last = (delta + gamma * lam * nonterm * last) * vmask[t]
        adv[t] = last
    return adv


def car_rows(valid: torch.Tensor) -> torch.Tensor:
    """(N, A) valid mask -> (N, A): each valid car's row in the table of valid cars in
    row-major order (``valid.reshape(-1).nonzero()``), -1 for the others. For env rows idx,
    ``r = car_rows(valid)[idx].reshape(-1)`` then ``r[r >= 0]`` are the rows of their valid
    cars, in the order that ``x[idx][valid[idx]]`` lists them."""
    out = torch.full((valid.numel(),), -1, dtype=torch.long)
    live = valid.reshape(-1).nonzero().squeeze(1)
    out[live] = torch.arange(len(live))
    return out.reshape(valid.shape)


class Trainer:
    """PPO on one level. ``alphas=None`` trains a personality-conditioned policy (each car's
    alpha drawn per episode); a (left, right) pair trains that pair; baselines ignore alpha."""

    def __init__(
        self,
        spec: Spec,
        level: int,
        algo: str = "pemn",
        alphas: tuple[float, float] | None = None,
        seed: int = 0,
        num_envs: int | None = None,
        policy: Policy | None = None,
    ):
        if algo not in STREAMS:
            raise ValueError(f"algo: unknown algorithm {algo!r}; use one of {sorted(STREAMS)}")
        self.spec, self.level, self.algo = spec, level, algo
        tr = spec.training
        self.cfg = tr.ppo
        torch.set_num_threads(tr.threads)
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.conditioned = algo == "pemn"  # alpha is an input (fixed for a pair job)
        self.pair = None if alphas is None else (float(alphas[0]), float(alphas[1]))
        E = num_envs or tr.num_envs
        self.eng = NarrowRoadEngine(spec, level, E, seed=seed, threads=tr.threads)
        self.E, self.A, self.D = E, self.eng.num_agents, self.eng.obs_dim
        self.n_end = self.A // 2
        self.policy = policy or Policy(
            algo, self.D, self.A, self.cfg.hidden, self.conditioned, self.cfg.init_log_std
        )
        self.opt = torch.optim.Adam(self.policy.parameters(), lr=self.cfg.lr, eps=1e-5)
        self._set_alphas(np.ones(E, bool))
        self.obs = self.eng.reset().copy()
        self.update_norm = True  # run_job turns it off for a warm-started policy
        self.anchor_coef = self.anchor_start = tr.anchor_coef(level)
        self.anchor_decay = tr.bc_anchor_decay_agent_steps  # None: the weight stays
        self.anchor: torch.nn.Module | None = None  # see set_anchor
        self.teacher: RuleDriver | None = None  # the rule driver, when it is the anchor
        self.over_accel = tr.over_accel_weight(level)  # the teacher's loss, as the clone's
        self.reward_alpha = tr.reward_alpha if self.conditioned else None  # an ablation
        self.agent_steps = 0
        self.iteration = 0

    def set_anchor(self) -> None:
        """Hold the actor's mean network as it is now (the warm start) as the anchor: each
        update adds ``training.bc_anchor`` x the mean squared distance between the actor's
        mean action and the anchor's on the rollout's states. No-op when the weight is 0."""
        if self.anchor_coef <= 0:
            return
        tr = self.spec.training
        if tr.bc_anchor_target == "rule":  # the rule driver's action in each rollout state
            prior = prior_config(tr.bc_prior, self.level) if self.conditioned else None
            self.teacher = RuleDriver(prior)
            return
        self.anchor = copy.deepcopy(self.policy.actor.mean).requires_grad_(False)

    # ------------------------------------------------------------------ personalities
    def _set_alphas(self, envs: np.ndarray) -> None:
        n = int(envs.sum())
        if not n:
            return
        if self.algo != "pemn":
            new = np.ones((n, self.A))  # baselines: no mixing, own reward
        elif self.pair is not None:
            new = np.repeat(np.array(self.pair), self.n_end)[None].repeat(n, 0)
        elif self.spec.training.alpha_sampling == "grid":
            grid = np.array(self.spec.personality.alphas)
            new = grid[self.rng.integers(len(grid), size=(n, self.A))]
        else:
            new = self.rng.uniform(0, 1, (n, self.A))
        self.eng.alpha[envs] = new

    # ------------------------------------------------------------------ rollout
    def _rewards(self, out) -> np.ndarray:
        """(E, A, streams) rewards of this step for the algorithm."""
        if self.algo == "pemn":
            return np.stack([out.reward_self, out.reward_coop], -1)
        own = out.reward_dense + out.reward_terminal
        if self.algo == "mappo":
            live = self._valid_now
            team = (own * live).sum(1, keepdims=True) / np.maximum(live.sum(1, keepdims=True), 1)
            own = np.where(live, team, 0.0)
        return own[..., None]

    def collect(self) -> dict:
        T, E, A, D, S = self.cfg.rollout_steps, self.E, self.A, self.D, STREAMS[self.algo]
        buf = {
            "obs": np.zeros((T + 1, E, A, D), np.float32),
            "valid": np.zeros((T + 1, E, A), bool),
            "alpha": np.zeros((T + 1, E, A), np.float32),
            "act": np.zeros((T, E, A, 2), np.float32),
            "logp": np.zeros((T, E, A), np.float32),
            "rew": np.zeros((T, E, A, S), np.float32),
            "done": np.zeros((T, E, A), bool),
            "boot_obs": [],  # (t, env, obs (A, D), valid (A,), alpha (A,)) for timeouts
        }
        # the anchor's targets, the rule driver's actions (none once a decay has ended it)
        teacher = self.teacher if self.anchor_coef > 0 else None
        if teacher is not None:
            buf["teach"] = np.zeros((T, E, A, 2), np.float32)
        st = IterStats(agent_steps=0)
        t_env = t_inf = 0.0
        sums = np.zeros(2)
        for t in range(T):
            valid = self.eng.status == codes.IN_PLAY
            self._valid_now = valid
            buf["obs"][t] = self.obs
            buf["valid"][t] = valid
            buf["alpha"][t] = self.eng.alpha
            if teacher is not None:
                buf["teach"][t] = teacher(self.eng)
            t0 = time.perf_counter()
            with torch.no_grad():
                o = self.policy.norm(torch.from_numpy(self.obs))
                al = torch.from_numpy(self.eng.alpha)
                dist = self.policy.actor.dist(o, al)
                act = dist.sample()
                logp = dist.log_prob(act).sum(-1)
            act_np = act.numpy()
            t1 = time.perf_counter()
            if self.reward_alpha is None:
                out = self.eng.step(np.clip(act_np, -1, 1))
            else:  # the ablation: the reward's alpha fixed, the cars' own kept for the rest
                own = self.eng.alpha.copy()
                self.eng.alpha[...] = self.reward_alpha
                out = self.eng.step(np.clip(act_np, -1, 1))
                self.eng.alpha[...] = own
            t2 = time.perf_counter()
            t_inf += t1 - t0
            t_env += t2 - t1
            buf["act"][t] = act_np
            buf["logp"][t] = logp.numpy()
            buf["rew"][t] = self._rewards(out)
            buf["done"][t] = out.done
            st.agent_steps += int(valid.sum())
            sums += [(out.reward_self * valid).sum(), (out.reward_coop * valid).sum()]
            ended = out.done & valid
            if ended.any():
                for code, name in _OUTCOMES.items():
                    k = int((ended & (out.outcome == code)).sum())
                    if k:
                        st.outcomes[name] = st.outcomes.get(name, 0) + k
                trunc = ended & (out.outcome == codes.TIMEOUT)
                for e in np.flatnonzero(trunc.any(1)):
                    src = out.final_obs[e] if out.env_done[e] else out.obs[e]
                    buf["boot_obs"].append((t, int(e), src.copy(), valid[e].copy(),
                                            self.eng.alpha[e].copy(), trunc[e].copy()))  # fmt: skip
            st.episodes += int(out.env_done.sum())
            if out.env_done.any():
                self._set_alphas(out.env_done)
            self.obs = out.obs.copy()
        buf["obs"][T] = self.obs
        buf["valid"][T] = self.eng.status == codes.IN_PLAY
        buf["alpha"][T] = self.eng.alpha
        st.reward_self, st.reward_coop = (sums / max(st.agent_steps, 1)).tolist()
        st.time_env, st.time_infer = t_env, t_inf
        buf["stats"] = st
        return buf

    # ------------------------------------------------------------------ update
    def _values(self, obs, valid, act, alpha) -> torch.Tensor:
        """Critic values (..., A, streams) of normalised observations (..., A, D)."""
        n = obs.shape[:-2]
        v = self.policy.critic(obs.reshape(-1, self.A, self.D), valid.reshape(-1, self.A),
                               act.reshape(-1, self.A, 2), alpha.reshape(-1, self.A))  # fmt: skip
        return v.reshape(*n, self.A, -1)

    def update(self, buf: dict, critic_only: bool = False) -> dict[str, float]:
        cfg = self.cfg
        T = cfg.rollout_steps
        obs = torch.from_numpy(buf["obs"])
        valid = torch.from_numpy(buf["valid"])
        alpha = torch.from_numpy(buf["alpha"])
        act_all = torch.zeros((T + 1, self.E, self.A, 2))
        act_all[:T] = torch.from_numpy(buf["act"])
        pol = self.policy
        with torch.no_grad():
            # the statistics do not change during the update: normalise every observation
            # once (elementwise, so the same numbers as normalising each minibatch)
            obs = pol.norm(obs)
            # what the critic's heads and the actor read, one row per valid car in (t, env,
            # car) order, built once: each minibatch gathers its rows (the same numbers as
            # building them per minibatch, without rebuilding them each time)
            n_rows = (T + 1) * self.E
            live = valid.reshape(-1).nonzero().squeeze(1)
            crit_in = pol.critic.inputs(
                obs.reshape(n_rows, self.A, self.D), valid.reshape(n_rows, self.A),
                act_all.reshape(n_rows, self.A, 2), alpha.reshape(n_rows, self.A), live,
            )  # fmt: skip
            values = pol.critic.scatter(pol.critic.heads(*crit_in), live, n_rows, self.A)
            values = values.reshape(T + 1, self.E, self.A, -1)  # (T+1, E, A, S)
            rew = torch.from_numpy(buf["rew"]).clone()
            for t, e, o_f, v_f, a_f, trunc in buf["boot_obs"]:
                vb = self._values(
                    pol.norm(torch.from_numpy(o_f)[None]), torch.from_numpy(v_f)[None],
                    torch.zeros(1, self.A, 2), torch.from_numpy(a_f)[None],
                )[0]  # fmt: skip
                rew[t, e] += cfg.gamma * vb * torch.from_numpy(trunc)[:, None]
            done = torch.from_numpy(buf["done"])
            adv = gae(rew, values, done, valid[:T], cfg.gamma, cfg.gae_lambda)
            ret = adv + values[:T]
            # the rollout's cars: the first n_cars of live (row T's cars come last, never gathered)
            n_env_steps = T * self.E
            car_row = car_rows(valid[:T].reshape(n_env_steps, self.A))
            n_cars = int(valid[:T].sum())
            live_t = live[:n_cars]

            def cars(x: torch.Tensor) -> torch.Tensor:  # (T[+1], E, A, ...) -> (cars, ...)
                return valid_rows(x.flatten(0, 1), live_t)

            act_in = pol.actor.inputs(cars(obs), cars(alpha))
            c_act, c_logp = cars(torch.from_numpy(buf["act"])), cars(torch.from_numpy(buf["logp"]))
            c_adv, c_ret = cars(adv.sum(-1)), cars(ret)
            if "teach" in buf:
                anchor = cars(torch.from_numpy(buf["teach"]))
            else:
                anchor = self.anchor(act_in) if self.anchor is not None else None
        mb = max(1, cfg.minibatch // self.A)
        stats = {"pg_loss": 0.0, "v_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0, "clipfrac": 0.0,
                 "anchor": 0.0}  # fmt: skip
        n_mb = 0
        # minibatches of env-steps (a car's critic sees its env); their valid cars' rows are
        # gathered with index_select, the same values as x[mask] and much faster
        for _ in range(cfg.epochs):
            perm = torch.randperm(n_env_steps)
            for i in range(0, n_env_steps, mb):
                rows = car_row.index_select(0, perm[i : i + mb]).reshape(-1)
                rows = rows[rows >= 0]  # the valid cars, row-major
                if not len(rows):
                    continue
                v = pol.critic.heads(*(x.index_select(0, rows) for x in crit_in))
                v_loss = ((v - c_ret.index_select(0, rows)) ** 2).sum(-1).mean()
                if critic_only:
                    loss = cfg.vf_coef * v_loss
                    pg_loss = ent = kl = clipfrac = anc = torch.tensor(0.0)
                else:
                    dist = pol.actor.dist_of(act_in.index_select(0, rows))
                    logp = dist.log_prob(c_act.index_select(0, rows)).sum(-1)
                    logp_mb = c_logp.index_select(0, rows)
                    ratio = (logp - logp_mb).exp()
                    a = c_adv.index_select(0, rows)
                    a = (a - a.mean()) / (a.std() + 1e-8)
                    pg_loss = -torch.min(ratio * a, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * a)
                    pg_loss = pg_loss.mean()
                    ent = dist.entropy().sum(-1).mean()
                    loss = pg_loss + cfg.vf_coef * v_loss - cfg.ent_coef * ent
                    if anchor is None or self.anchor_coef <= 0:
                        # not measured: no anchor (0, as ever), or one a decay has ended (nan)
                        ended = self.teacher is not None or self.anchor is not None
                        anc = torch.tensor(math.nan if ended else 0.0)
                    else:  # squared distance of the mean actions from the warm start's
                        # toward the rule teacher: the clone's own loss
                        w = self.over_accel if self.teacher is not None else 1.0
                        anc = clone_error(dist.loc, anchor.index_select(0, rows), w)
                        anc = anc.sum(-1).mean()
                        loss = loss + self.anchor_coef * anc
                    with torch.no_grad():
                        kl = ((ratio - 1) - (logp - logp_mb)).mean()
                        clipfrac = ((ratio - 1).abs() > cfg.clip).float().mean()
                if not torch.isfinite(loss):
                    raise FloatingPointError(
                        f"PPO update, iteration {self.iteration}: the loss is "
                        f"{float(loss.detach())} (level {self.level}, {self.algo}): the policy "
                        "diverged; try a lower training.ppo.lr or max_grad_norm"
                    )
                self.opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.max_grad_norm)
                self.opt.step()
                for k, val in zip(stats, (pg_loss, v_loss, ent, kl, clipfrac, anc), strict=True):
                    stats[k] += float(val.detach())
                n_mb += 1
        # observation statistics from this rollout, for the next one (updating them before
        # the gradient steps would change the behaviour policy under the stored log-probs);
        # frozen for a warm-started actor: they are part of the function it was fitted as
        if self.update_norm:
            self.policy.norm.update(torch.from_numpy(buf["obs"][:T][buf["valid"][:T]]))
        return {k: v / max(n_mb, 1) for k, v in stats.items()}

    # ------------------------------------------------------------------ loop
    def train(self, budget: int, on_iter: Callable[[IterStats], None] | None = None) -> list[dict]:
        """PPO until ``budget`` more agent-steps; returns the training curve rows."""
        rows = []
        start = self.agent_steps
        self.stop = False  # on_iter may set it to end training early
        while self.agent_steps - start < budget and not self.stop:
            frac = (self.agent_steps - start) / budget
            if self.anchor_decay is not None:  # from the job's first step, to 0
                left = 1.0 - self.agent_steps / self.anchor_decay
                self.anchor_coef = self.anchor_start * max(left, 0.0)
            if self.cfg.lr_schedule == "linear":
                for g in self.opt.param_groups:
                    g["lr"] = self.cfg.lr * (1.0 - frac)
            t0 = time.perf_counter()
            buf = self.collect()
            st: IterStats = buf["stats"]
            t1 = time.perf_counter()
            warm = self.iteration < self.cfg.value_warmup_iters
            st.extra.update(self.update(buf, critic_only=warm))
            t2 = time.perf_counter()
            self.agent_steps += st.agent_steps
            self.iteration += 1
            st.time_update = t2 - t1
            st.sps = st.agent_steps / max(t2 - t0, 1e-9)
            st.agent_steps = self.agent_steps
            log_std = float(self.policy.actor.log_std.mean().detach())
            st.extra.update(
                {"time_env": st.time_env, "time_infer": st.time_infer,
                 "time_update": st.time_update, "log_std": log_std}
            )  # fmt: skip
            rows.append(st.row())
            if on_iter:
                on_iter(st)
        return rows


def clone_error(pred: torch.Tensor, label: torch.Tensor, over_accel_weight: float) -> torch.Tensor:
    """The clone's squared error per (accel, steer), the acceleration's weighed
    ``over_accel_weight`` times where ``pred`` accelerates harder than ``label``."""
    err2 = (pred - label) ** 2
    if over_accel_weight != 1.0:
        err2[:, 0] *= torch.where(pred[:, 0] > label[:, 0], over_accel_weight, 1.0)
    return err2


def behaviour_clone(
    spec: Spec, level: int, policy: Policy, samples: int, epochs: int, seed: int = 0,
    num_envs: int = 256, rounds: int = 4, over_accel_weight: float = 1.0,
    lr_schedule: str = "constant",
) -> list[float]:  # fmt: skip
    """Imitate the rule driver with DAgger: round 0 records the rule driver driving; each
    later round lets the current actor drive (the rule driver only labels the states it
    visits), so the clone learns to recover from its own mistakes. Fits the actor's mean and
    the observation normaliser; returns each round's final mean squared error. A
    personality-conditioned actor imitates the rule driver with ``training.bc_prior``.
    ``over_accel_weight`` weighs the squared acceleration error where the clone accelerates
    harder than the rule driver (``training.bc_over_accel_weight``; 1: mean squared error);
    ``lr_schedule`` "cosine" decays Adam's step size 1e-3 -> 1e-4 over each round's passes
    (``training.bc_lr_schedule``).

    The samples are held once, normalised in place (the statistics are fixed after round
    0): one float32 observation a sample, whatever the number of rounds."""
    eng = NarrowRoadEngine(spec, level, num_envs, seed=seed, threads=spec.training.threads)
    drv = RuleDriver(prior_config(spec.training.bc_prior, level) if policy.conditioned else None)
    rng = np.random.default_rng(seed)
    grid = np.array(spec.personality.alphas)
    eng.alpha[...] = grid[rng.integers(len(grid), size=eng.alpha.shape)]
    obs = eng.reset()
    # a round stops at the first step past its share: at most one step's cars over it
    cap = samples + rounds * eng.num_envs * eng.num_agents
    xs = torch.empty((cap, eng.obs_dim), dtype=torch.float32)
    ys = torch.empty((cap, 2), dtype=torch.float32)
    als = torch.empty(cap, dtype=torch.float32)
    n = 0  # rows held
    opt = torch.optim.Adam(policy.actor.mean.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(seed)
    errors = []
    scale = None  # the normaliser's (mean, std), fixed after round 0
    for rnd in range(rounds):
        goal = n + samples // rounds
        first = n
        while n < goal:
            valid = eng.status == codes.IN_PLAY
            label = drv(eng)
            k = int(valid.sum())
            xs[n : n + k] = torch.from_numpy(obs[valid])
            ys[n : n + k] = torch.from_numpy(label[valid])
            als[n : n + k] = torch.from_numpy(eng.alpha[valid])
            n += k
            act = label.copy() if rnd == 0 else policy.act(obs, eng.alpha)
            out = eng.step(act)
            if out.env_done.any():
                k = int(out.env_done.sum())
                eng.alpha[out.env_done] = grid[rng.integers(len(grid), size=(k, eng.num_agents))]
            obs = out.obs
        if rnd == 0:
            policy.norm.update(xs[:n])
            norm = policy.norm
            scale = (norm.mean.float(), torch.sqrt(norm.var.float() + 1e-8))
        with torch.no_grad():  # RunningNorm.forward in place, on this round's new rows
            xs[first:n].sub_(scale[0]).div_(scale[1]).clamp_(-10, 10)
        x, y, al = xs[:n], ys[:n], als[:n]
        steps = epochs * -(-n // 4096)
        step = 0
        for _ in range(epochs):
            perm = torch.randperm(n, generator=gen)
            for i in range(0, n, 4096):
                if lr_schedule == "cosine":
                    lr = 1e-4 + 0.5 * (1e-3 - 1e-4) * (1 + math.cos(math.pi * step / steps))
                    for g in opt.param_groups:
                        g["lr"] = lr
                step += 1
                idx = perm[i : i + 4096]  # index_select: the rows of x[idx], faster
                pred = policy.actor(x.index_select(0, idx), al.index_select(0, idx))
                loss = clone_error(pred, y.index_select(0, idx), over_accel_weight).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
        errors.append(float(loss.detach()))
        log.info("behaviour cloning round %d: %d samples, mse %.5f", rnd, n, errors[-1])
    return errors
