# A tiny spec for tests: two short levels, small budgets.
name: smoke
seed: 7
levels:
  - level: 1
    horizon_steps: 400
    road: {geometry: [straight], length_m: [115, 125], width_m: [7.0, 7.2]}
    obstacles: {count: [2, 2], length_m: [4.5, 5.0], free_width_m: [3.2, 3.4], gap_m: [42, 44]}
  - level: 3
    horizon_steps: 400
    road: {geometry: [arc], length_m: [120, 130], width_m: [7.0, 7.2], turn_deg: [30, 45]}
    obstacles: {count: [2, 2], length_m: [4.5, 5.0], free_width_m: [3.2, 3.4], gap_m: [42, 46]}
personality:
  alphas: [0.0, 1.0]
training:
  budget_agent_steps: 6000
  pair_budget_agent_steps: 2000
  bc_samples: 4000
  bc_epochs: 1
  num_envs: 8
  threads: 1
  ppo: {rollout_steps: 16, minibatch: 256, hidden: [16, 16], value_warmup_iters: 1}
generation:
  episodes_per_pair: {train: 2, val: 1, test: 1}
  counterfactual: {scenes: 1, split: test}
  mcap: test             # the test shards (ordinary and scenes) have MCAP, the others not
