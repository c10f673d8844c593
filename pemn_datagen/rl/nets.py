"""Actor and critics. Shapes: N samples, A cars per env, D observation size.

Every critic takes the whole env's view (obs (N, A, D), valid (N, A), act (N, A, 2), alpha
(N, A)) and returns values (N, A, streams) for each car, so the trainer treats them alike:

- pemn:  V_s(o_i, alpha_i) + V_c(o_c,i, alpha_i); o_c,i = the other cars' observations,
         embedded one by one and mean-pooled over the valid ones (any number of cars).
         Two streams: self and cooperative.
- ippo:  V(o_i), own reward.
- mappo: V(o_i, o_others...) on the joint observation (padded, with a valid mask), team reward.
- mfpo:  V(o_i, mean of neighbours' o_j, mean of neighbours' a_j), own reward.

The actor is decentralised: pi(o_i), or pi(o_i, alpha_i, o_i * (alpha_i - 0.5)) when
personality-conditioned.
"""

from __future__ import annotations

import torch
from torch import nn

STREAMS = {"pemn": 2, "ippo": 1, "mappo": 1, "mfpo": 1}


def mlp(n_in: int, hidden: list[int], n_out: int, out_scale: float = 1.0) -> nn.Sequential:
    layers: list[nn.Module] = []
    last = n_in
    for h in hidden:
        lin = nn.Linear(last, h)
        nn.init.orthogonal_(lin.weight, 2**0.5)
        nn.init.zeros_(lin.bias)
        layers += [lin, nn.ReLU()]
        last = h
    out = nn.Linear(last, n_out)
    nn.init.orthogonal_(out.weight, out_scale)
    nn.init.zeros_(out.bias)
    layers.append(out)
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Gaussian policy on the car's own (normalised) observation, plus alpha if conditioned."""

    def __init__(self, obs_dim: int, hidden: list[int], conditioned: bool, init_log_std: float):
        super().__init__()
        self.conditioned = conditioned
        # conditioned: the observation, alpha and the observation scaled by (alpha - 0.5), so
        # that alpha can shift any decision threshold linearly (with alpha as one more input,
        # the clone of the personality prior blurred the personalities together)
        n_in = 2 * obs_dim + 1 if conditioned else obs_dim
        self.mean = mlp(n_in, hidden, 2, out_scale=0.01)
        self.log_std = nn.Parameter(torch.full((2,), float(init_log_std)))

    def inputs(self, obs: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
        """What the mean network reads: the observation, and alpha terms if conditioned."""
        if not self.conditioned:
            return obs
        al = alpha.unsqueeze(-1)
        return torch.cat([obs, al, obs * (al - 0.5)], -1)

    def forward(self, obs: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
        return self.mean(self.inputs(obs, alpha))

    def dist(self, obs: torch.Tensor, alpha: torch.Tensor) -> torch.distributions.Normal:
        return self.dist_of(self.inputs(obs, alpha))

    def dist_of(self, inputs: torch.Tensor) -> torch.distributions.Normal:
        """The action distribution for precomputed ``inputs(obs, alpha)``."""
        mu = self.mean(inputs)
        # no argument validation (it checks every tensor each call); the PPO update stops on
        # a non-finite loss instead
        return torch.distributions.Normal(
            mu, self.log_std.exp().expand_as(mu), validate_args=False
        )  # fmt: skip


def other_cars(x: torch.Tensor) -> torch.Tensor:
    """(N, A, ...) -> (N, A, A-1, ...): for each car, the other cars in index order."""
    n_agents = x.shape[1]
    idx = torch.tensor([j for i in range(n_agents) for j in range(n_agents) if j != i])
    return x.index_select(1, idx).reshape(x.shape[0], n_agents, n_agents - 1, *x.shape[2:])


def valid_rows(x: torch.Tensor, live: torch.Tensor) -> torch.Tensor:
    """x[valid] for (N, A, ...) x, given live = valid.reshape(-1).nonzero()[:, 0]: the same
    rows in the same order, by index_select (about 3x faster than a boolean mask here)."""
    return x.reshape(-1, *x.shape[2:]).index_select(0, live)


class Critic(nn.Module):
    def __init__(self, algo: str, obs_dim: int, n_agents: int, hidden: list[int], cond: bool):
        super().__init__()
        if algo not in STREAMS:
            raise ValueError(f"algo: unknown algorithm {algo!r}; use one of {sorted(STREAMS)}")
        self.algo = algo
        self.cond = cond
        c = int(cond)
        if algo == "pemn":
            self.v_self = mlp(obs_dim + c, hidden, 1)
            self.enc = mlp(obs_dim + c, hidden[:1], hidden[0])
            self.v_coop = mlp(hidden[0] + 1, hidden[1:] or hidden, 1)
        elif algo == "ippo":
            self.v = mlp(obs_dim + c, hidden, 1)
        elif algo == "mappo":
            self.v = mlp(obs_dim * n_agents + (n_agents - 1) + c, hidden, 1)
        else:  # mfpo
            self.v = mlp(2 * obs_dim + 2 + 1 + c, hidden, 1)

    def forward(self, obs, valid, act, alpha) -> torch.Tensor:
        """Values (N, A, streams); computed only for the valid cars (zeros elsewhere)."""
        n, n_agents = valid.shape
        live = valid.reshape(-1).nonzero().squeeze(1)
        if not len(live):
            return obs.new_zeros(n, n_agents, STREAMS[self.algo])
        return self.scatter(self.heads(*self.inputs(obs, valid, act, alpha, live)), live, n,
                            n_agents)  # fmt: skip

    def inputs(self, obs, valid, act, alpha, live) -> tuple[torch.Tensor, ...]:
        """What the heads read, one row per valid car (``live`` as for ``valid_rows``). The
        PPO update builds these once per rollout and gathers minibatch rows from them."""
        own = valid_rows(obs, live)  # (K, D)
        a = valid_rows(alpha, live).unsqueeze(-1)
        own_in = torch.cat([own, a], -1) if self.cond else own
        if self.algo == "ippo":
            return (own_in,)
        others = valid_rows(other_cars(obs), live)  # (K, A-1, D)
        ov = valid_rows(other_cars(valid.float()), live).unsqueeze(-1)  # (K, A-1, 1)
        if self.algo == "pemn":
            ax = a.unsqueeze(1).expand(*others.shape[:2], 1)
            return own_in, (torch.cat([others, ax], -1) if self.cond else others), ov
        if self.algo == "mappo":
            return own_in, others, ov
        return own_in, others, ov, valid_rows(other_cars(act), live)  # mfpo

    def heads(self, *inputs: torch.Tensor) -> torch.Tensor:
        """Values (K, streams) of the valid cars from ``inputs``."""
        if self.algo == "ippo":
            return self.v(inputs[0])
        own_in, others, ov = inputs[:3]
        count = ov.sum(1)
        if self.algo == "pemn":
            z = self.enc(others)
            pooled = (z * ov).sum(1) / count.clamp(min=1.0)
            v_c = self.v_coop(torch.cat([pooled, (count > 0).float()], -1))
            return torch.cat([self.v_self(own_in), v_c], -1)
        if self.algo == "mappo":
            return self.v(torch.cat([own_in, (others * ov).flatten(1), ov[..., 0]], -1))
        # mfpo: mean field of the neighbours' observations and actions
        mean_o = (others * ov).sum(1) / count.clamp(min=1.0)
        mean_a = (inputs[3] * ov).sum(1) / count.clamp(min=1.0)
        return self.v(torch.cat([own_in, mean_o, mean_a, (count > 0).float()], -1))

    @staticmethod
    def scatter(v: torch.Tensor, live: torch.Tensor, n: int, n_agents: int) -> torch.Tensor:
        """(K, S) values of the valid cars -> (N, A, S), zeros for the others."""
        out = v.new_zeros(n * n_agents, v.shape[-1]).index_copy(0, live, v)
        return out.reshape(n, n_agents, -1)


class RunningNorm(nn.Module):
    """Observation normalisation with running mean and variance (kept in the checkpoint)."""

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.double()
        n = x.shape[0]
        if n == 0:
            return
        m, v = x.mean(0), x.var(0, unbiased=False)
        tot = self.count + n
        delta = m - self.mean
        self.mean += delta * n / tot
        self.var = (self.var * self.count + v * n + delta**2 * self.count * n / tot) / tot
        self.count = tot

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.mean.float()) / torch.sqrt(self.var.float() + 1e-8)).clamp(-10, 10)
