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

Evaluation (:func:`ego_table`), per level on fresh held-out test-split maps: each method
(the baselines' self-play checkpoints, and ``ours``) drives the ego car against each
traffic (every personality of the grid, reactive; each baseline driving the background
car), the ego entering from the left in even episodes and from the right in odd ones; one
batched engine per cell runs all its episodes at once, on the same maps for every cell.
Metrics, of the ego car only: success (reached its goal) with a 95 % Wilson interval,
safety (1 - collision rate) and efficiency (N_success - N_failure) / T, with every
non-goal outcome a failure and T the ego's summed driving time in minutes (from its entry
to its outcome).

Outputs: ``<root>/ego/level=<L>/ours-<mode>-<key>/`` (``policy.pt``, ``curve.parquet``,
``job.json`` last, the directory renamed into place when finished), and the table rows
(:func:`write_table`: CSV, one row per cell, and Markdown).

Modules: ``traffic`` (the dataset's traffic and its checks), ``train`` (ego PPO),
``table`` (Table 1 and its CSV / Markdown output).
"""

from __future__ import annotations

from .table import (
    CSV_COLUMNS,
    METRICS,
    CellResult,
    ego_table,
    markdown,
    run_cell,
    table_markdown,
    write_table,
)
from .traffic import (
    BASELINES,
    MODES,
    PAPER_LEVELS,
    EgoError,
    MixedDriver,
    Traffic,
    load_traffic,
    population_spec,
    traffic_name,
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
    load_ego,
    train_ego,
    train_logs,
)

__all__ = [
    "BASELINES", "CSV_COLUMNS", "DEFAULT_BUDGET", "METRICS", "MODES", "PAPER_LEVELS",
    "CellResult", "EgoCritic", "EgoEnv", "EgoError", "EgoPolicy", "EgoTrainer",
    "MixedDriver", "Traffic", "default_budget", "ego_dir", "ego_key", "ego_table",
    "load_ego", "load_traffic", "markdown", "population_spec", "run_cell", "table_markdown",
    "traffic_name", "train_ego", "train_logs", "write_table",
]  # fmt: skip
