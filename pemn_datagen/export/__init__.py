"""A dataset's episodes in the formats that trajectory-prediction and simulation tools read:
Argoverse 2 motion forecasting (:mod:`.av2`) and ScenarioNet (:mod:`.scenarionet`).

>>> from pemn_datagen.export import export_dataset
>>> export_dataset("datasets/level1-6", "av2", "datasets/exports/av2", where={"level": 1})

Streamed shard by shard, resumable, with a sidecar table (``tracks.parquet``) of what the
formats cannot hold (personality, policy, outcome, who gave way). ``docs/export.md`` gives
the mapping of each format.
"""

from __future__ import annotations

from .av2 import Av2Format, Window
from .base import ExportError, Item
from .run import FORMATS, ExportSummary, export_dataset, make_format
from .scenarionet import ScenarioNetFormat
from .scenes import Car, Road, Scene, shard_scenes
from .where import parse_where

__all__ = [
    "FORMATS",
    "Av2Format",
    "Car",
    "ExportError",
    "ExportSummary",
    "Item",
    "Road",
    "ScenarioNetFormat",
    "Scene",
    "Window",
    "export_dataset",
    "make_format",
    "parse_where",
    "shard_scenes",
]
