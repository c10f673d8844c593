"""Recording, writing and loading datasets. The loaders are re-exported here (lazily, so
that the build's writers do not import them):

    from pemn_datagen.data import TrajectoryWindows, EpisodeDataset, StepStream
"""

from __future__ import annotations

_LOADERS = (
    "TrajectoryWindows",
    "EpisodeDataset",
    "StepStream",
    "ShardBatchSampler",
    "collate_windows",
    "collate_episodes",
    "WindowBatch",
    "Filter",
    "select_episodes",
)


def __getattr__(name: str):
    if name in _LOADERS:
        from . import loaders

        return getattr(loaders, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
