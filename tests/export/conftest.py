from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from pemn_datagen.export import Car, Road, Scene, Window, export_dataset

#: a short window, so that the smoke dataset's short episodes give many AV2 scenarios
SHORT = Window(history=10, future=20, stride=15)


def read_table(root: Path, table: str) -> pl.DataFrame:
    """Every file of ``table`` that the dataset's manifest lists, read whole (independent of
    the export's readers and of the folder layout)."""
    doc = json.loads((root / "manifest.json").read_text())
    files = [str(root / e["path"]) for e in doc["files"]
             if e["path"].startswith(f"{table}/") and e["path"].endswith(".parquet")]  # fmt: skip
    assert files, f"no {table} files in the manifest"
    return pl.concat([pl.read_parquet(f, hive_partitioning=False) for f in files],
                     how="diagonal_relaxed")  # fmt: skip


@pytest.fixture(scope="session")
def short() -> Window:
    return SHORT


@pytest.fixture(scope="session")
def tables(built: Path) -> dict[str, pl.DataFrame]:
    return {t: read_table(built, t) for t in ("steps", "agents", "episodes", "maps")}


@pytest.fixture(scope="session")
def av2_export(built: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The smoke dataset as AV2 scenarios of the short window: read it, never change it."""
    out = tmp_path_factory.mktemp("export") / "av2"
    export_dataset(built, "av2", out, window=SHORT)
    return out


@pytest.fixture(scope="session")
def scenarionet_export(built: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The smoke dataset as ScenarioNet scenarios: read it, never change it."""
    out = tmp_path_factory.mktemp("export") / "scenarionet"
    export_dataset(built, "scenarionet", out)
    return out


@pytest.fixture
def toy_scene() -> Scene:
    """30 steps on a straight 60 m road with one obstacle: car 0 (left, alpha 0.2) drives
    +x from step 0, car 1 (right, no personality) enters at step 5 and gives way."""
    T = 30
    t = np.arange(T, dtype=np.float32) * np.float32(0.1)
    x = np.stack([5 + 1.0 * np.arange(T), 55 - 0.5 * np.arange(T)], -1).astype(np.float32)
    y = np.tile(np.array([-1.5, 1.5], np.float32), (T, 1))
    yaw = np.tile(np.array([0.0, np.pi], np.float32), (T, 1))
    vx = np.tile(np.array([10.0, -5.0], np.float32), (T, 1))
    valid = np.ones((T, 2), bool)
    valid[:5, 1] = False
    s = np.linspace(0, 60, 31, dtype=np.float32)
    road = Road(
        left_edge=np.stack([s, np.full_like(s, 3.5)], -1),
        right_edge=np.stack([s, np.full_like(s, -3.5)], -1),
        centerline=np.stack([s, np.zeros_like(s)], -1),
        obstacles=np.array([[[32, -3.5], [32, 0.5], [28, 0.5], [28, -3.5]]], np.float32),
    )
    cars = (
        Car(0, "left", 0.2, 0.8, "pemn", "ck", "goal", 29, 5.0, 2.0),
        Car(1, "right", None, None, "ippo", None, "goal", 29, 4.5, 1.8),
    )
    state = {"x": x, "y": y, "yaw": yaw, "vx": vx, "vy": np.zeros((T, 2), np.float32)}
    return Scene("toy", 1, "train", 7, 0.1, t, cars, state, valid, road, yielder=1)
