from __future__ import annotations

from pathlib import Path

import pytest

SMOKE = Path(__file__).resolve().parents[2] / "specs" / "smoke.yaml"
# small budgets and one baseline (the content need not be good driving: the tests read
# the tables back independently), and 2 cars per end on level 1, so that level-1 episodes
# have 3 neighbours and level-3 episodes 1
LOADER_OVERRIDES = [
    "training.bc_samples=1000",
    "training.budget_agent_steps=1000",
    "training.pair_budget_agent_steps=500",
    "training.algorithms=[pemn,ippo]",
    "levels[0].spawn.agents_per_end=2",
]


@pytest.fixture(scope="session")
def loaders_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The loaders' dataset, built once: read it, never change it."""
    from pemn_datagen.config import load_spec
    from pemn_datagen.pipeline.build import build

    out = tmp_path_factory.mktemp("loaders") / "ds"
    build(load_spec(SMOKE, LOADER_OVERRIDES), out, workers=1, report=False)
    return out
