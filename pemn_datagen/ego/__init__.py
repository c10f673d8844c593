"""An ego policy trained against background traffic of diverse personalities, and the
paper's Table 1 evaluation (section "Adaptive Cooperation with Traffic Flow Modeled with
Different Personalities").

Background traffic, per env, is everything but the ego car:

- ``reactive``: a population policy of the dataset. A personality ``alpha`` is the PeMN
  policy of the pair (alpha, alpha) (its fine-tune, else the conditioned base; the car gets
  alpha as its input); a baseline (``ippo``, ``mappo``, ``mfpo``) is that baseline's own
  checkpoint. Ego training draws alpha from the personality grid per episode.
- ``replay``: a recorded train-split PeMN episode of the dataset. The ego takes the start
  (and so the goal) of one of its recorded cars, chosen at random; the other cars follow
  their logs exactly (:mod:`pemn_datagen.sim.replay`); the map is re-drawn from the episode's seed.

Ego training (:func:`train_ego`) is the population's PPO (:class:`~pemn_datagen.rl.ppo.Trainer`,
unchanged: same rollout storage, GAE, clipped loss and value loss) on a view of the engine
(:class:`EgoEnv`) in which only the ego car is "in play": its transitions alone train. The
ego has no personality input (a plain actor, warm-started from the level's rule-driver
clone if the spec says ``warm_start: rule_bc``), its reward is its own r_d + r_p, and its
critic is centralised (:class:`EgoCritic`: it also sees the other cars' observations).
An episode ends for training when the ego's does.

Evaluation (:func:`ego_study`, module ``study``), per level on fresh held-out test-split
maps: every method drives the ego car against each traffic (every personality of the grid,
reactive; each baseline driving the background car), the ego entering from the left in
even episodes and from the right in odd ones; one batched engine per cell runs all its
episodes at once, on the same maps for every method. The methods: the baselines trained
by self-play, ours, and the ablation (the same ego learner trained against one
personality, the rule driver, or a baseline's traffic), all at the same budget and warm
start, each over several training seeds; then the cross-play view, every run against
partners that no run trained against (``traffic.HELD_OUT``: the conditioned base off the
grid, mixed personalities, perturbed and erratic rule drivers, optionally a population of
another seed), with ours against each row paired by seed (Holm-corrected p, probability of
improvement, the seeds a 0.05 difference needs). Metrics, of the ego car only: success
(reached its goal) with a 95 % Wilson interval of the pooled episodes and a t interval over
seeds, safety (1 - collision rate) and efficiency (N_success - N_failure) / T, with every
non-goal outcome a failure and T the ego's summed driving time in minutes (from its entry
to its outcome).

Outputs: ``<root>/ego/level=<L>/<name>-<key>/`` (``ours-<mode>`` or
``ego-<traffic>-<mode>``; ``policy.pt``, ``curve.parquet``, ``job.json`` last, the directory
renamed into place when finished), and the table rows (:func:`write_table`: CSV, one row
per cell, Markdown, and the study's record as JSON).

Modules: ``traffic`` (the dataset's traffic and its checks), ``train`` (ego PPO),
``table`` (a cell, and the CSV / Markdown output), ``study`` (every run trained and
evaluated).
"""

from __future__ import annotations

from .study import (
    ORDINARY,
    SEEDS,
    SELF_PLAY,
    Run,
    check_held_out,
    ego_study,
    eval_partners,
    evaluation_maps,
    evaluation_name,
    evaluation_spec,
    seed_spec,
    study_runs,
    training_partner_ids,
)
from .table import (
    CSV_COLUMNS,
    METRICS,
    PAPER_TABLE1,
    CellResult,
    ablation_markdown,
    comparison_tables,
    comparisons,
    cross_play_tables,
    markdown,
    run_cell,
    table_markdown,
    write_table,
)
from .traffic import (
    BASELINES,
    DEFAULT_HELD_OUT,
    EVAL_GROUPS,
    GRID,
    HELD_OUT,
    HELD_OUT_SEED,
    MODES,
    PAPER_LEVELS,
    RULE,
    RULE_VARIANTS,
    EgoError,
    ErraticDriver,
    MixedDriver,
    Traffic,
    held_out_population_spec,
    held_out_traffic,
    load_traffic,
    off_grid_alphas,
    partner_id,
    population_spec,
    prior_range,
    reactive_traffic,
    recorded_partner_ids,
    rule_behaviour,
    traffic_filter,
    traffic_name,
    train_traffic_names,
)
from .train import (
    DEFAULT_BUDGET,
    EgoCritic,
    EgoEnv,
    EgoPolicy,
    EgoTrainer,
    default_budget,
    ego_dir,
    ego_key,
    ego_name,
    load_ego,
    train_ego,
    train_logs,
)

__all__ = [
    "BASELINES", "CSV_COLUMNS", "DEFAULT_BUDGET", "DEFAULT_HELD_OUT", "EVAL_GROUPS", "GRID",
    "HELD_OUT", "HELD_OUT_SEED", "METRICS", "MODES", "ORDINARY", "PAPER_LEVELS", "PAPER_TABLE1",
    "RULE", "RULE_VARIANTS", "SEEDS", "SELF_PLAY", "CellResult", "EgoCritic", "EgoEnv",
    "EgoError", "EgoPolicy", "EgoTrainer", "ErraticDriver", "MixedDriver", "Run", "Traffic",
    "ablation_markdown", "check_held_out", "comparison_tables", "comparisons",
    "cross_play_tables", "default_budget", "ego_dir", "ego_key", "ego_name", "ego_study",
    "eval_partners", "evaluation_maps", "evaluation_name", "evaluation_spec",
    "held_out_population_spec", "held_out_traffic", "load_ego",
    "load_traffic", "markdown", "off_grid_alphas", "partner_id", "population_spec",
    "prior_range", "reactive_traffic", "recorded_partner_ids", "rule_behaviour", "run_cell",
    "seed_spec", "study_runs", "table_markdown", "traffic_filter", "traffic_name",
    "train_ego", "train_logs", "train_traffic_names", "training_partner_ids", "write_table",
]  # fmt: skip
