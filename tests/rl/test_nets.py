"""The critics: each sees only the cars in play; rows gathered for a minibatch."""

from __future__ import annotations

import pytest
import torch

from pemn_datagen.rl.nets import Critic


@pytest.mark.parametrize("algo", ["pemn", "ippo", "mappo", "mfpo"])
def test_critics_see_only_valid_cars(algo):
    torch.manual_seed(0)
    crit = Critic(algo, obs_dim=5, n_agents=3, hidden=[8, 8], cond=algo == "pemn")
    obs = torch.randn(4, 3, 5)
    valid = torch.tensor([[1, 1, 0]] * 4, dtype=torch.bool)
    act = torch.randn(4, 3, 2)
    alpha = torch.rand(4, 3)
    v = crit(obs, valid, act, alpha)
    assert v.shape == (4, 3, 2 if algo == "pemn" else 1)
    assert (v[:, 2] == 0).all()
    obs2, act2 = obs.clone(), act.clone()
    obs2[:, 2] += 100.0  # an absent car's observation must not matter
    act2[:, 2] += 100.0
    assert torch.equal(crit(obs2, valid, act2, alpha), v)
    if algo != "ippo":  # the centralised / cooperative critics do read the others
        obs3 = obs.clone()
        obs3[:, 1] += 1.0
        assert not torch.allclose(crit(obs3, valid, act, alpha)[:, 0], v[:, 0])


def test_car_rows_gathers_a_minibatchs_valid_cars_in_mask_order():
    """The update gathers each minibatch's cars from a table of valid cars built once; the rows
    must be the cars (and the order) that boolean-masking the minibatch gives."""
    from pemn_datagen.rl.ppo import car_rows

    g = torch.Generator().manual_seed(0)
    valid = torch.rand(50, 3, generator=g) < 0.6
    x = torch.randn(50, 3, 4, generator=g)  # a per-car quantity, env rows x cars
    table = x[valid]  # the valid cars, row-major
    rows_of = car_rows(valid)
    assert (rows_of[~valid] == -1).all()
    for idx in (torch.randperm(50, generator=g)[:17], torch.tensor([3, 3, 0]), torch.arange(50)):
        r = rows_of.index_select(0, idx).reshape(-1)
        r = r[r >= 0]
        assert torch.equal(table.index_select(0, r), x[idx][valid[idx]])
    assert (car_rows(torch.zeros(4, 2, dtype=torch.bool)) == -1).all()


@pytest.mark.parametrize("algo", ["pemn", "ippo", "mappo", "mfpo", "ego"])
def test_critic_heads_on_gathered_rows_equal_the_minibatch_forward(algo):
    """What the update computes (the heads on rows gathered from inputs built once for the
    rollout) is bit for bit what the critic gives the minibatch's env rows, for every critic
    the trainer is given (the ego's included)."""
    from pemn_datagen.ego import EgoCritic
    from pemn_datagen.rl.ppo import car_rows

    g = torch.Generator().manual_seed(1)
    n, cars, dim = 40, 3, 6
    obs, act = torch.randn(n, cars, dim, generator=g), torch.randn(n, cars, 2, generator=g)
    valid, alpha = torch.rand(n, cars, generator=g) < 0.7, torch.rand(n, cars, generator=g)
    if algo == "ego":
        critic = EgoCritic(dim, cars, [16, 16])
    else:
        critic = Critic(algo, dim, cars, [16, 16], cond=algo == "pemn")
    with torch.no_grad():
        table = critic.inputs(obs, valid, act, alpha, valid.reshape(-1).nonzero().squeeze(1))
        for idx in (torch.randperm(n, generator=g)[:13], torch.tensor([5])):
            r = car_rows(valid).index_select(0, idx).reshape(-1)
            got = critic.heads(*(x.index_select(0, r[r >= 0]) for x in table))
            m = valid[idx]
            want = critic(obs[idx], m, act[idx], alpha[idx])[m]
            assert got.shape == want.shape and torch.equal(got, want)
