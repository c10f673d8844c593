from __future__ import annotations

from pathlib import Path

import pytest

from pemn_datagen.config import Spec, load_spec

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def spec() -> Spec:
    return load_spec(ROOT / "specs" / "level1-6.yaml")


@pytest.fixture(scope="session")
def smoke() -> Spec:
    return load_spec(ROOT / "specs" / "smoke.yaml")


@pytest.fixture(scope="session")
def built(tmp_path_factory) -> Path:
    """The smoke spec built once (with its report): tests read it, or copy it to change it."""
    from pemn_datagen.pipeline.build import build

    root = tmp_path_factory.mktemp("smoke") / "ds"
    build(load_spec(ROOT / "specs" / "smoke.yaml"), root, workers=1)
    return root


def build_rule_only(
    tmp_path_factory, episodes: str, report: bool = True, overrides: list[str] | None = None
) -> Path:
    """The smoke levels driven by rule drivers of both alphas, nothing trained, as ``build
    quick`` makes them (no ``population/``): a few seconds. ``episodes``: per pair and
    split, as the spec writes them (``{train: 4, val: 1, test: 2}``); ``overrides``: more
    ``PATH=VALUE`` settings."""
    from pemn_datagen.pipeline.build import build

    spec = load_spec(
        ROOT / "specs" / "smoke.yaml",
        ["training.algorithms=[]", "generation.rule=true",
         f"generation.episodes_per_pair={episodes}", *(overrides or [])],
    )  # fmt: skip
    root = tmp_path_factory.mktemp("rule-only") / "ds"
    build(spec, root, workers=1, report=report)
    return root


@pytest.fixture(scope="session")
def rule_only(tmp_path_factory) -> Path:
    """A small rule-driver dataset with its report (:func:`build_rule_only`)."""
    return build_rule_only(tmp_path_factory, "{train: 4, val: 1, test: 2}")
