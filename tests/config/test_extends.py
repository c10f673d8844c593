"""A spec that extends another: mappings merge key by key, lists replace, errors name the
key ``extends``."""

from __future__ import annotations

import pytest

from pemn_datagen.config import SpecError, load_spec


def test_quick_is_level1_6_with_rule_drivers_only():
    quick, full = load_spec("quick"), load_spec("level1-6")
    assert quick.name == "quick"
    assert quick.training.algorithms == [] and quick.generation.rule
    assert quick.levels == full.levels  # the list, inherited whole
    assert quick.personality == full.personality
    assert quick.training.bc_prior == full.training.bc_prior  # the rule's personality
    assert quick.generation.episodes_per_pair != full.generation.episodes_per_pair
    assert quick.spec_hash() != full.spec_hash()


def test_merge_and_chain(tmp_path):
    (tmp_path / "a.yaml").write_text("extends: smoke\nname: a\ngeneration: {rule: true}\n")
    (tmp_path / "b.yaml").write_text(
        "extends: a.yaml\nname: b\npersonality: {alphas: [0.0, 0.5, 1.0]}\n"
        "levels:\n  - level: 2\n    horizon_steps: 300\n"
        "    road: {geometry: [straight], length_m: [115, 125], width_m: [7.0, 7.2]}\n"
        "    obstacles: {count: [2, 2], length_m: [4.5, 5.0], free_width_m: [3.2, 3.4],"
        " gap_m: [42, 44]}\n"
    )
    smoke, b = load_spec("smoke"), load_spec(tmp_path / "b.yaml")
    assert b.name == "b" and b.generation.rule  # from a
    assert b.generation.episodes_per_pair == smoke.generation.episodes_per_pair  # from smoke
    assert b.training.num_envs == smoke.training.num_envs
    assert [lv.level for lv in b.levels] == [2]  # a list replaces
    assert b.personality.alphas == [0.0, 0.5, 1.0]


@pytest.mark.parametrize(
    "text, message",
    [
        ("extends: nosuchspec\n", "no such spec"),
        ("extends: 3\n", "name a spec"),
        ("extends: loop.yaml\n", "loop"),
    ],
)
def test_bad_extends(tmp_path, text, message):
    path = tmp_path / "loop.yaml"
    path.write_text(text)
    with pytest.raises(SpecError, match=message) as err:
        load_spec(path)
    assert "extends" in str(err.value)


def test_a_long_extends_chain_is_one_problem_not_a_recursion(tmp_path):
    """1,500 specs each extending the one before: refused naming the chain's bound (the
    interpreter's recursion limit is never reached)."""
    (tmp_path / "c0.yaml").write_text("extends: smoke\n")
    for i in range(1, 1500):
        (tmp_path / f"c{i}.yaml").write_text(f"extends: c{i - 1}.yaml\n")
    with pytest.raises(SpecError, match=r"extends: more than 32 specs extend one another"):
        load_spec(tmp_path / "c1499.yaml")
    assert load_spec(tmp_path / "c30.yaml").name == "smoke"  # 32 specs: within the bound


def test_rule_or_an_algorithm_needed():
    with pytest.raises(SpecError, match="training.algorithms: nothing to roll out"):
        load_spec("smoke", ["training.algorithms=[]"])
    assert load_spec("smoke", ["training.algorithms=[]", "generation.rule=true"])
