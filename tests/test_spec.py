from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from pemn_datagen.spec import SpecError, load_spec, parse_spec

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_specs_validate():
    for name in ("level1-6.yaml", "smoke.yaml"):
        s = load_spec(ROOT / "specs" / name)
        assert s.levels
        assert len(s.spec_hash()) == 16


def test_level_spec_has_six_levels_and_the_grid(spec):
    assert [lv.level for lv in spec.levels] == [1, 2, 3, 4, 5, 6]
    assert spec.personality.alphas == [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    geoms = {g for lv in spec.levels for g in lv.road.geometry}
    assert geoms == {"straight", "arc", "s_bend"}
    assert any(lv.road.bottleneck_depth_m[1] > 0 for lv in spec.levels)


def _problems(data) -> list[tuple[str, str]]:
    with pytest.raises(SpecError) as err:
        parse_spec(data, "test.yaml")
    return err.value.problems


def test_every_problem_reported_with_dotted_path():
    probs = _problems(
        {
            "levels": [
                {"level": 1, "road": {"width_m": [8, 7], "foo": 1}},
                {"level": 2, "obstacles": {"count": [9, 9]}},
            ],
            "engine": {"lidar_rays": 2},
            "bogus": True,
        }
    )
    paths = [p for p, _ in probs]
    assert "levels[0].road.width_m" in paths
    assert "levels[0].road.foo" in paths
    assert "levels[1].obstacles.count" in paths
    assert "engine.lidar_rays" in paths
    assert "bogus" in paths


def test_semantic_checks_name_the_field():
    base = {"level": 1, "road": {"width_m": [7.0, 7.5]}}
    probs = _problems({"levels": [{**base, "obstacles": {"free_width_m": [3.2, 4.5]}}]})
    assert probs[0][0] == "levels[0].obstacles.free_width_m"
    assert "pass beside" in probs[0][1] or "centre line" in probs[0][1]
    probs = _problems({"levels": [base, dict(base)]})
    assert probs == [("levels[1].level", "level 1 is also defined at levels[0]")]
    probs = _problems(
        {"levels": [{**base, "road": {"geometry": ["straight"], "turn_deg": [5, 9]}}]}
    )
    assert probs[0][0] == "levels[0].road.turn_deg"


def test_personality_outside_unit_interval_rejected():
    probs = _problems({"levels": [{"level": 1}], "personality": {"alphas": [0.0, 1.5]}})
    assert probs[0][0] == "personality.alphas[1]"


def test_yaml_errors_and_missing_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("levels: [\n")
    with pytest.raises(SpecError, match="not valid YAML"):
        load_spec(bad)
    with pytest.raises(SpecError, match="no such spec file"):
        load_spec(tmp_path / "missing.yaml")
    bad.write_text(yaml.safe_dump(["a", "list"]))
    with pytest.raises(SpecError, match="mapping"):
        load_spec(bad)


def test_unknown_level_names_the_argument(spec):
    with pytest.raises(ValueError, match="level: unknown level 9"):
        spec.level(9)


def test_overrides_set_values_by_dotted_path():
    s = load_spec(
        ROOT / "specs" / "level1-6.yaml",
        ["training.ppo.gamma=0.9", "engine.deadlock_time_s=null", "levels[0].horizon_steps=300"],
    )
    assert s.training.ppo.gamma == 0.9
    assert s.engine.deadlock_time_s is None
    assert s.levels[0].horizon_steps == 300
    with pytest.raises(SpecError) as err:
        load_spec(ROOT / "specs" / "level1-6.yaml", ["levels[9].x=1", "bad"])
    assert [p for p, _ in err.value.problems] == ["levels[9].x", "--set"]
    with pytest.raises(SpecError) as err:
        load_spec(ROOT / "specs" / "level1-6.yaml", ["training.ppo.gama=0.9"])
    assert err.value.problems[0][0] == "training.ppo.gama"


def test_a_per_level_clone_count_names_an_unknown_level():
    with pytest.raises(SpecError, match=r"training.bc_samples_conditioned: level 9 is not one"):
        load_spec(ROOT / "specs" / "level1-6.yaml", ["training.bc_samples_conditioned={9: 10}"])
    spec = load_spec(ROOT / "specs" / "level1-6.yaml", ["training.bc_samples_conditioned={6: 10}"])
    assert spec.training.clone_samples(True, 6) == 10


@pytest.mark.parametrize(
    "field, unknown_level, bad, good, holds",
    [
        ("bc_prior.oncoming_min_mps", "{9: 8.0}", "0.1", "6.0",
         lambda tr: tr.bc_prior.rule_config(4).oncoming_min_mps == 6.0),
        ("bc_anchor", "{7: 3.0}", "-1", "2.5",
         lambda tr: tr.anchor_coef(1) == tr.anchor_coef(6) == 2.5),
        ("bc_candidates", "{9: 3}", "0", "{2: 4}",
         lambda tr: tr.clone_candidates(2) == 4 and tr.clone_candidates(1) == 1),
    ],
)  # fmt: skip
def test_a_per_level_setting_names_an_unknown_level_and_a_bad_value(
    field, unknown_level, bad, good, holds
):
    """The prior's oncoming-speed floor, the PPO anchor and the clone candidates: a level the
    spec lacks and an out-of-range value are named by their dotted path."""
    spec_path = ROOT / "specs" / "level1-6.yaml"
    level = unknown_level.strip("{}").split(":")[0]
    with pytest.raises(SpecError, match=rf"training.{field}: level {level} is not"):
        load_spec(spec_path, [f"training.{field}={unknown_level}"])
    with pytest.raises(SpecError) as err:
        load_spec(spec_path, [f"training.{field}={bad}"])
    assert err.value.problems[0][0].startswith(f"training.{field}")
    assert holds(load_spec(spec_path, [f"training.{field}={good}"]).training)
