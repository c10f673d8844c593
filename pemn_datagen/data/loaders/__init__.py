"""PyTorch datasets over a built dataset's Parquet shards.

Three views of the same shards (``<root>/{steps,agents,episodes,maps}/level-<L>/<stem>.parquet``,
one *shard* = the four files of one stem):

- :class:`TrajectoryWindows` (map-style): one item per (episode, agent, current step) window
  with ``history`` steps up to and including the current step and ``future`` steps after it,
  in the agent's frame or the map frame, the nearest neighbours padded to a fixed count,
  nearby road-edge polylines and obstacle boxes as fixed-size tensors, and labels.
- :class:`EpisodeDataset` (map-style): one item per episode, every agent, full length;
  :class:`SceneBatchSampler` batches it by counterfactual scene (every pair's run of one map
  and start state together).
- :class:`StepStream` (iterable): the step rows of the kept episodes, in batches, split by
  DataLoader worker and by distributed rank so that together they read every kept episode
  exactly once; a seeded shuffle of the shard order that :meth:`StepStream.set_epoch` varies.

Filters (``where=``, see :class:`Filter`) are pushed down to Parquet (pyarrow dataset
expressions, which skip row groups by their statistics): path pruning on the ``level-<L>``
folder and the ``part-<split>-...`` file name, then predicates on the small ``episodes``
and ``agents`` tables, then ``episode_id`` predicates on the ``steps`` and ``maps`` reads.
(pyarrow rather than polars: polars' thread pool is not fork-safe, and DataLoader workers
are forked on Linux.) No view reads all shards into memory: a dataset holds
a small index, and each process (each DataLoader worker) keeps at most ``cache_shards``
decoded shards.

Every file a view reads is checked against ``manifest.json`` (size and sha256, with
``verify=True``, hashed once per file and process and cached by path, size and mtime) and
its schema version (:func:`.schema.check_parquet`, always); a problem raises
:class:`.schema.DatasetError` naming the file.

Units follow the schema: positions in m, angles in rad (CCW from +x), speeds in m/s, steps of
``dt`` (0.1 s) from the start of the episode.
"""

from __future__ import annotations

from ..schema import OUTCOMES
from .batches import (
    Episode,
    Episodes,
    StepBatch,
    WindowBatch,
    WindowItems,
    collate_episodes,
    collate_windows,
)
from .episodes import EpisodeDataset, SceneBatchSampler, StepStream
from .selection import (
    FRAMES,
    ROLES,
    STATE_FEATURES,
    STEP_FEATURES,
    Filter,
    Selection,
    ShardInfo,
    select_episodes,
)
from .windows import ShardBatchSampler, TrajectoryWindows

__all__ = [
    "FRAMES",
    "OUTCOMES",
    "ROLES",
    "STATE_FEATURES",
    "STEP_FEATURES",
    "Episode",
    "EpisodeDataset",
    "Episodes",
    "Filter",
    "SceneBatchSampler",
    "Selection",
    "ShardBatchSampler",
    "ShardInfo",
    "StepBatch",
    "StepStream",
    "TrajectoryWindows",
    "WindowBatch",
    "WindowItems",
    "collate_episodes",
    "collate_windows",
    "select_episodes",
]
