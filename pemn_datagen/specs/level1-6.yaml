# The six difficulty levels of the narrow-road meeting scenario, as distributions.
# Every range is [low, high], sampled uniformly per map; defaults live in pemn_datagen/spec.py.
# Obstacles stand on alternating sides and block the centre line: a lone car must steer
# around each one, two cars never fit beside one, and the gaps are the avoidance areas.
name: level1-6
seed: 0

engine:
  dt_s: 0.1              # [s] 10 Hz
  v_max_mps: 12.0        # [m/s]
  v_min_mps: 0.0         # [m/s] negative allows reversing
  deadlock_time_s: 4.0   # all cars within 1 m for 4 s -> deadlock (ours; null = paper)
  deadlock_distance_m: 1.0

reward:                  # paper section 3.2
  k1_progress: 0.1
  k2_speed: 0.05
  goal: 20.0
  collision: -30.0
  offroad: -30.0
  timeout: 0.0
  deadlock: -10.0        # ours; the paper has no deadlock outcome
  coop_radius_m: 40.0

levels:
  # Gaps of 42 m or more: each one is an avoidance area where one car waits in its lane
  # while the other comes through the corridor and swerves back behind it (the rule driver
  # needs ~18 m to swerve in or out at 4 m/s beside a 3 m corridor, plus a car length).
  - level: 1             # easy: straight, few obstacles, long gaps
    horizon_steps: 500
    road: {geometry: [straight], length_m: [150, 170], width_m: [7.0, 7.5]}
    obstacles: {count: [2, 2], length_m: [4.5, 5.5], free_width_m: [3.2, 3.4], gap_m: [44, 52]}
  - level: 2             # straight, more obstacles
    horizon_steps: 600
    road: {geometry: [straight], length_m: [190, 210], width_m: [7.0, 7.5]}
    obstacles: {count: [3, 3], length_m: [4.5, 5.5], free_width_m: [3.1, 3.4], gap_m: [42, 48]}
  - level: 3             # one arc
    horizon_steps: 600
    road: {geometry: [arc], length_m: [190, 210], width_m: [7.0, 7.5], turn_deg: [30, 60]}
    obstacles: {count: [3, 3], length_m: [4.5, 5.5], free_width_m: [3.1, 3.4], gap_m: [42, 48]}
  - level: 4             # S-bend, varying width
    horizon_steps: 700
    road: {geometry: [s_bend], length_m: [235, 255], width_m: [7.2, 7.6],
           width_variation_m: [0.0, 0.3], turn_deg: [20, 35]}
    obstacles: {count: [4, 4], length_m: [4.5, 5.5], free_width_m: [3.0, 3.3], gap_m: [42, 46]}
  - level: 5             # arc or S-bend with a bottleneck
    horizon_steps: 800
    road: {geometry: [arc, s_bend], length_m: [265, 285], width_m: [7.6, 8.0],
           width_variation_m: [0.0, 0.2], bottleneck_depth_m: [0.4, 0.8], turn_deg: [25, 40]}
    obstacles: {count: [4, 5], length_m: [4.5, 5.5], free_width_m: [2.9, 3.2], gap_m: [42, 44]}
  - level: 6             # dense and winding
    horizon_steps: 900
    road: {geometry: [s_bend], length_m: [305, 320], width_m: [7.6, 8.0],
           width_variation_m: [0.0, 0.2], bottleneck_depth_m: [0.4, 0.8], turn_deg: [30, 45]}
    obstacles: {count: [5, 6], length_m: [4.5, 5.5], free_width_m: [2.9, 3.2], gap_m: [42, 43]}

personality:
  alphas: [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]   # left x right grid: 36 pairs per level

training:
  algorithms: [pemn, ippo, mappo, mfpo]
  # One recipe for every level (docs/results.md "One recipe"). The warm start: DAgger on the
  # rule driver, 1M samples x 12 passes a round, the step size cosine-decayed in each round
  warm_start: rule_bc
  bc_samples: 1000000
  bc_epochs: 12
  bc_lr_schedule: cosine
  # the clone's error toward accelerating costs 10x its error toward braking: a clone cannot
  # fit the rule's brake-or-go step, and an error toward going is a collision where one
  # toward braking is a delay
  bc_over_accel_weight: 10.0
  # the conditioned clone imitates a rule driver whose alpha sets its give-way margin
  # (2 s - 6 s x alpha), how long it holds its right of way (20 m x alpha) and its speed, and
  # times an oncoming car with nothing left to wait for at 8 m/s x (1 - alpha) or more;
  # strength 0 = the paper (personality from the reward alone)
  bc_prior: {strength: 1.0, margin_span_s: 6.0, commit_span_m: 20.0, cruise_span: 0.25,
             oncoming_min_mps: 8.0}
  # PPO keeps imitating that rule driver on its own states: each update adds 3 x the clone's
  # loss between the actor's mean action and the rule's (kickstarting). Held to the clone
  # instead (warm_start), a poor clone stays poor; with no anchor, PPO under the paper's
  # reward drifts from a safe clone by an amount that changes with the seed
  bc_anchor: 3.0
  bc_anchor_target: rule
  budget_agent_steps: 4000000    # per level: the alpha-conditioned PeMN base
  pair_budget_agent_steps: 200000  # each personality pair: a fine-tune of the base
  baseline_budget_agent_steps: 1500000  # IPPO, MAPPO, MFPO: each from its own clone
  num_envs: 512
  seed: 0
  threads: 1             # a job a core: --jobs 2 (the default) fills this machine's two
  ppo: {lr: 0.0003, gamma: 0.99, gae_lambda: 0.95, clip: 0.2, epochs: 2, hidden: [64, 64]}

generation:
  episodes_per_pair: {train: 200, val: 20, test: 20}
  seed: 0
  rule: true             # also the rule driver over the personality grid (policy "rule")
  # counterfactual scenes: 32 test maps per level, each driven by all 75 pairs (the 36 PeMN
  # pairs, 3 baselines, 36 rule pairs): 2,400 episodes a level beside 18,000 (+13 %); no
  # MCAP for them (about 1.2 GB; `pemn-datagen show DIR --scene ID` views a scene's runs)
  counterfactual: {scenes: 32, split: test, mcap: false}
  # MCAP (Foxglove) for the ordinary test shards only: an MCAP file takes ~3x the bytes of
  # its steps table; `all` writes one for every shard, `none` for no shard
  mcap: test
