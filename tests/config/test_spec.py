from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from pemn_datagen.config import EngineSpec, Spec, SpecError, load_spec, parse_spec
from pemn_datagen.config import spec as spec_module
from pemn_datagen.sim.rule import prior_config

ROOT = Path(__file__).resolve().parents[2]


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
         lambda tr: prior_config(tr.bc_prior, 4).oncoming_min_mps == 6.0),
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


# --- bounds, names, collisions and unreadable files: rejected before anything trains ------

_LEVEL = {"level": 1}


def _with(**sections) -> dict:
    """The smallest valid spec (one default level) with some sections replaced."""
    return {"levels": [dict(_LEVEL)], **sections}


@pytest.mark.parametrize(
    "data, path, words",
    [
        # 1. the name is the directory datasets/<name>
        (_with(name="../../escaped"), "name", "not a safe directory name"),
        (_with(name="/tmp/abs"), "name", "not a safe directory name"),
        (_with(name=""), "name", "give the dataset a name"),
        (_with(name="."), "name", "not a safe directory name"),
        (_with(name=".."), "name", "not a safe directory name"),
        (_with(name="a b"), "name", "not a safe directory name"),
        (_with(name="x" * 101), "name", "at most 100 characters"),
        # 2. names that would collide: alphas at one decimal, algorithms, levels
        (_with(personality={"alphas": [0.0, 0.2, 0.2]}), "personality.alphas", "listed twice"),
        (
            _with(personality={"alphas": [0.0, 0.05, 0.1]}),
            "personality.alphas",
            "0.05 (alphas[1]) and 0.1 (alphas[2]) both print as 0.1",
        ),
        (_with(training={"algorithms": ["pemn", "ippo", "pemn"]}), "training.algorithms", "once"),
        ({"levels": [_LEVEL, _LEVEL]}, "levels[1].level", "also defined at levels[0]"),
        # 3. sizes that exhaust memory or time after training
        ({"levels": [{"level": 1, "horizon_steps": 10**9}]}, "levels[0].horizon_steps", "10000"),
        ({"levels": [{"level": 1e30}]}, "levels[0].level", "less than or equal to 1000"),
        ({"levels": [{"level": 10**30}]}, "levels[0].level", "less than or equal to 1000"),
        ({"levels": [{"level": "1e30"}]}, "levels[0].level", "write its digits"),
        ({"levels": [{"level": True}]}, "levels[0].level", "whole number"),
        (
            _with(generation={"episodes_per_pair": {"train": 1e9}}),
            "generation.episodes_per_pair.train",
            "less than or equal to 10000",
        ),
        (
            {"levels": [{"level": 1, "obstacles": {"count": [2, 10**6]}}]},
            "levels[0].obstacles.count[1]",
            "less than or equal to 100",
        ),
        (
            {"levels": [{"level": 1, "road": {"point_spacing_m": 1e-6}}]},
            "levels[0].road.point_spacing_m",
            "centreline points",
        ),
        (
            {"levels": [{"level": 1, "spawn": {"agents_per_end": 100}}]},
            "levels[0].spawn.agents_per_end",
            "less than or equal to 4",
        ),
        (_with(engine={"lidar_rays": 10**6}), "engine.lidar_rays", "720"),
        (
            _with(training={"budget_agent_steps": 10**12}),
            "training.budget_agent_steps",
            "400000000",
        ),
        (
            _with(training={"pair_budget_agent_steps": 10**12}),
            "training.pair_budget_agent_steps",
            "40000000",
        ),
        (
            _with(training={"baseline_budget_agent_steps": 10**12}),
            "training.baseline_budget_agent_steps",
            "400000000",
        ),
        (_with(training={"num_envs": 10**6}), "training.num_envs", "16384"),
        (_with(training={"bc_samples": 10**12}), "training.bc_samples", "40000000"),
        (_with(training={"bc_rounds": 10**6}), "training.bc_rounds", "100"),
        (_with(training={"bc_epochs": 10**6}), "training.bc_epochs", "200"),
        (_with(training={"bc_candidate_episodes": 10**9}), "training.bc_candidate_episodes", ""),
        (_with(training={"bc_candidates": "1e9"}), "training.bc_candidates", "write its digits"),
        (
            _with(training={"bc_samples_conditioned": {1: 10**12}}),
            "training.bc_samples_conditioned.dict[int,constrained-int][1]",
            "40000000",
        ),
        (_with(training={"ppo": {"epochs": 10**6}}), "training.ppo.epochs", "200"),
        (_with(training={"ppo": {"minibatch": 10**9}}), "training.ppo.minibatch", "1048576"),
        (_with(training={"ppo": {"rollout_steps": 10**6}}), "training.ppo.rollout_steps", "4096"),
        (_with(training={"ppo": {"hidden": [10**6]}}), "training.ppo.hidden[0]", "4096"),
        (_with(training={"ppo": {"hidden": []}}), "training.ppo.hidden", "at least 1"),
        (_with(training={"ppo": {"hidden": [64] * 9}}), "training.ppo.hidden", "at most 8"),
        (
            _with(training={"ppo": {"value_warmup_iters": 10**9}}),
            "training.ppo.value_warmup_iters",
            "",
        ),
        (_with(training={"select": {"every_iters": 10**9}}), "training.select.every_iters", ""),
        (_with(training={"select": {"episodes": 10**9}}), "training.select.episodes", ""),
        (_with(training={"select": {"pair_episodes": 10**9}}), "training.select.pair_episodes", ""),
        (
            _with(training={"select": {"pair_max_budget_agent_steps": 10**12}}),
            "training.select.pair_max_budget_agent_steps",
            "40000000",
        ),
        # products of bounded sizes: one array over MEMORY_MAX_BYTES
        (
            _with(training={"num_envs": 16384, "ppo": {"rollout_steps": 4096}}),
            "training.num_envs",
            "GiB, over the limit",
        ),
        (
            _with(engine={"lidar_rays": 720}, training={"bc_samples": 40_000_000}),
            "training.bc_samples",
            "GiB, over the limit",
        ),
        (
            {
                "levels": [{"level": 1, "horizon_steps": 10_000, "spawn": {"agents_per_end": 4}}],
                "engine": {"lidar_rays": 720},
                "generation": {"lidar": True},
            },
            "levels[0].horizon_steps",
            "GiB, over the limit",
        ),
        # seeds that map_seed() rejects after training (24 bits)
        (_with(generation={"seed": 2**24}), "generation.seed", "less than 16777216"),
        (_with(generation={"seed": -1}), "generation.seed", "greater than or equal to 0"),
        (_with(training={"seed": 2**24}), "training.seed", "less than 16777216"),
        (
            _with(training={"seed": 2**23, "bc_candidates": 2}),
            "training.seed",
            "past the largest map-stream seed",
        ),
        # non-finite floats
        (_with(reward={"goal": float("nan")}), "reward.goal", "finite"),
        (
            {"levels": [{"level": 1, "road": {"length_m": [150, float("inf")]}}]},
            "levels[0].road.length_m[1]",
            "finite",
        ),
        # physical sizes past PHYSICAL_MAX (a spawn speed of 1e300 overflowed the engine)
        (
            {"levels": [{"level": 1, "spawn": {"speed_mps": [1e300, 1e300]}}]},
            "levels[0].spawn.speed_mps[1]",
            "less than or equal to 1000000",
        ),
        (
            {"levels": [{"level": 1, "road": {"width_m": [7, 1e30]}}]},
            "levels[0].road.width_m[1]",
            "less than or equal to 1000000",
        ),
        (_with(reward={"goal": -1e300}), "reward.goal", "greater than or equal to -1000000"),
        # 4. a spec that trains or writes nothing
        ({"levels": []}, "levels", "at least one level"),
        (_with(training={"algorithms": []}), "training.algorithms", "nothing to roll out"),
        (
            _with(generation={"episodes_per_pair": {"train": 0, "val": 0, "test": 0}}),
            "generation.episodes_per_pair",
            "no split writes an episode",
        ),
        (_with(generation={"episodes_per_pair": {}}), "generation.episodes_per_pair", "no split"),
    ],
)
def test_bad_spec_names_its_dotted_path(data, path, words):
    probs = _problems(data)
    hits = [msg for p, msg in probs if p == path]
    assert hits, probs
    assert any(words in msg for msg in hits), probs


def test_the_smallest_spec_and_real_sizes_well_under_the_bounds_validate():
    """The default spec (one default level) is valid; so is level1-6 with its sizes raised
    ten-fold: the bounds leave real use room."""
    parse_spec(_with())
    parse_spec(_with(name="a.b_c-1", generation={"episodes_per_pair": {"train": 0, "val": 1}}))
    # every optional count may be given as null explicitly (as a dumped spec has it)
    nulls = {
        "baseline_budget_agent_steps": None,
        "bc_samples_conditioned": None,
        "select": {"pair_max_budget_agent_steps": None},
    }
    assert parse_spec(_with(training=nulls)).training.baseline_budget_agent_steps is None
    # a dumped spec (every default written out) validates back (build.run_shard does this)
    full = parse_spec(_with(training={"select": {}}))
    assert Spec.model_validate(full.model_dump(mode="json")) == full
    ten_fold = [
        *[
            f"levels[{i}].horizon_steps={h}"
            for i, h in enumerate([5000, 6000, 6000, 7000, 8000, 9000])
        ],
        "training.budget_agent_steps=40000000",
        "training.pair_budget_agent_steps=2000000",
        "training.baseline_budget_agent_steps=15000000",
        "training.num_envs=5120",
        "training.bc_samples=20000000",
        "training.bc_samples_conditioned={1: 40000000, 3: 40000000, 5: 40000000, 6: 40000000}",
        "training.bc_candidates={1: 16}",
        "training.bc_epochs=120",
        "training.ppo.rollout_steps=640",
        "training.ppo.minibatch=163840",
        "training.ppo.hidden=[640, 640]",
        "generation.episodes_per_pair={train: 2000, val: 200, test: 200}",
        "personality.alphas=[0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]",
        "generation.lidar=true",
    ]
    s = load_spec(ROOT / "specs" / "level1-6.yaml", ten_fold)
    assert s.levels[5].horizon_steps == 9000


def test_every_shipped_spec_still_validates():
    """Trained checkpoints are keyed by the spec hash: the bounds added no field and changed
    no default, and every spec under specs/ still validates (the hashes before and after the
    bounds are compared by hand: spec_hash() is not pinned here)."""
    paths = sorted((ROOT / "specs").glob("*.yaml"))
    assert paths
    for path in paths:
        s = load_spec(path)
        assert len(s.spec_hash()) == 16
        # the dump validates back to the same spec (what build.run_shard and replay do)
        assert Spec.model_validate(s.model_dump(mode="json")).spec_hash() == s.spec_hash()


def test_an_unset_optional_setting_leaves_the_hash_as_it_was(spec):
    """The settings of ``UNSET_UNHASHED`` count in the hash only when set: a manifest's spec
    that does not name one (written before it existed) and one that names it unset hash
    alike, and setting it makes another spec."""
    from pemn_datagen.config.spec import UNSET_UNHASHED, spec_dict_hash

    d = spec.model_dump(mode="json")
    for section, name in UNSET_UNHASHED:
        assert d[section][name] is None
        without = {k: ({kk: vv for kk, vv in v.items() if kk != name} if k == section else v)
                   for k, v in d.items()}  # fmt: skip
        assert spec_dict_hash(without) == spec_dict_hash(d) == spec.spec_hash()
        assert d[section][name] is None  # the caller's dict is left whole
    decayed = load_spec(ROOT / "specs" / "level1-6.yaml",
                        ["training.bc_anchor_decay_agent_steps=1000"])  # fmt: skip
    assert decayed.spec_hash() != spec.spec_hash()
    with pytest.raises(SpecError, match="training.bc_anchor_decay_agent_steps: decays an anchor"):
        load_spec(ROOT / "specs" / "level1-6.yaml", ["training.bc_anchor=0",
                  "training.bc_anchor_decay_agent_steps=1000"])  # fmt: skip


def test_the_memory_estimates_match_the_code_they_restate():
    from pemn_datagen.data import record
    from pemn_datagen.pipeline import build
    from pemn_datagen.sim import kernels

    for engine in (EngineSpec(), EngineSpec(lidar_rays=720, route_points=32, nearest_cars=8)):
        want = kernels.obs_size(
            engine.lidar_rays, engine.route_points, engine.nearest_cars, engine.route_zones
        )
        assert spec_module._observation_floats(engine) == want
    assert spec_module._SHARD_EPISODES == build.SHARD_EPISODES
    assert spec_module._RECORD_BYTES == 4 * len(record.FLOAT_COLUMNS) + len(record.BOOL_COLUMNS)


def test_an_override_that_is_not_yaml_names_its_path():
    with pytest.raises(SpecError) as err:
        load_spec(ROOT / "specs" / "smoke.yaml", ["name='unclosed"])
    assert err.value.problems[0][0] == "name"
    assert "not a valid YAML value" in err.value.problems[0][1]


@pytest.mark.parametrize(
    "content, words",
    [
        (b"\xff\xfe name: x\n", "not UTF-8 text: byte 0xff at offset 0"),
        (b"- a\n- b\n", "a spec is a mapping of sections, got a list"),
        (b"just text\n", "a spec is a mapping of sections, got a str"),
        (b"", "a spec is a mapping of sections, got an empty document"),
        (b"levels: [\n", "not valid YAML"),
        (b"levels:\n  - level: 1e30\n", "levels[0].level: expected a whole number"),
        (b"name: x\nseed: " + b"[" * 5000 + b"]" * 5000 + b"\n", "(file): nested too deeply"),
        (None, "no such spec file"),
        ("dir", "is a directory, not a spec file"),
    ],
)
def test_validate_cli_says_what_is_wrong_with_the_file_in_one_line(tmp_path, content, words):
    from typer.testing import CliRunner

    from pemn_datagen.cli import app

    path = tmp_path / "spec.yaml"
    if content == "dir":
        path.mkdir()
    elif content is not None:
        path.write_bytes(content)
    r = CliRunner().invoke(app, ["validate", str(path)])
    assert r.exit_code == 2, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), r.exception
    assert "Traceback" not in r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith(f"{path}: ") and words in lines[0], lines[0]


def test_an_override_nested_too_deeply_names_its_path():
    with pytest.raises(SpecError) as err:
        load_spec("smoke", ["seed=" + "[" * 3000])
    assert err.value.problems[0][0] == "seed"
    assert "nested too deeply" in err.value.problems[0][1]


def test_a_spawn_speed_past_the_bound_never_reaches_the_engine():
    """The spawn speed that overflowed the numba kernel (a SystemError after training
    started) is refused by validation, naming the field."""
    with pytest.raises(SpecError, match=r"levels\[0\]\.spawn\.speed_mps\[0\]"):
        load_spec("smoke", ["levels.0.spawn.speed_mps=[1e300, 1e300]"])


def test_a_key_given_twice_is_a_problem_naming_its_line(tmp_path):
    """YAML keeps the last of a repeated key silently; a spec names it instead, in the file
    and in a spec it extends."""
    p = tmp_path / "dup.yaml"
    p.write_text("extends: smoke\nseed: 1\ntraining:\n  threads: 1\n  threads: 2\n")
    with pytest.raises(SpecError, match=r"line 5: not valid YAML: key 'threads' given twice"):
        load_spec(p)
    (tmp_path / "base.yaml").write_text("name: base\nseed: 1\nseed: 2\n")
    child = tmp_path / "child.yaml"
    child.write_text("extends: base.yaml\n")
    with pytest.raises(SpecError, match="extends.*given twice"):
        load_spec(child)
