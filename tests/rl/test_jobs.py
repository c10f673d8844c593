"""The population's job keys: each setting keys exactly the jobs (and levels) it changes."""

from __future__ import annotations

from pemn_datagen.config import SelectSpec
from pemn_datagen.rl.jobs import plan
from pemn_datagen.sim.rule import prior_config


def test_the_conditioned_clone_settings_key_pemn_jobs_only(spec):
    """Changing ``training.bc_prior`` or ``training.bc_samples_conditioned`` retrains the PeMN
    jobs of the levels it changes, not the baselines; unset, the count is bc_samples and the
    key is the one from before the setting existed."""
    from pemn_datagen.rl.jobs import baseline_job, job_key

    tr = spec.training
    n = tr.bc_samples
    prior = tr.bc_prior.model_copy(update={"strength": 0.0})

    def with_(**change):
        return spec.model_copy(update={"training": tr.model_copy(update=change)})

    def base_key(s, level):
        return job_key(s, plan(s, [level], algos=["pemn"])[0], None)

    unset, every, level3 = with_(bc_samples_conditioned=None), with_(
        bc_samples_conditioned=n + 1), with_(bc_samples_conditioned={3: n + 1})  # fmt: skip
    for other in (with_(bc_prior=prior), every, level3):
        for algo in ("ippo", "mappo", "mfpo"):
            job = baseline_job(spec, 3, algo)
            assert job_key(unset, job, None) == job_key(other, job, None)
        assert base_key(unset, 3) != base_key(other, 3)
    # a per-level count keys its own level only, as the same count for every level does
    assert base_key(level3, 3) == base_key(every, 3)
    assert base_key(level3, 1) == base_key(unset, 1) == base_key(with_(bc_samples_conditioned=n), 1)
    assert unset.training.clone_samples(True, 3) == unset.training.clone_samples(False, 3) == n
    assert level3.training.clone_samples(True, 3) == n + 1
    assert level3.training.clone_samples(True, 1) == level3.training.clone_samples(False, 3) == n


def test_checkpoint_selection_keys_pemn_jobs_only_and_only_when_set(spec):
    from pemn_datagen.rl.jobs import baseline_job, job_key

    sel = spec.model_copy(update={"training": spec.training.model_copy(
        update={"select": SelectSpec()})})  # fmt: skip
    off = spec.model_copy(update={"training": spec.training.model_copy(update={"select": None})})
    for algo in ("ippo", "mappo", "mfpo"):
        job = baseline_job(spec, 1, algo)
        assert job_key(sel, job, None) == job_key(off, job, None)
    base, pair = plan(spec, [1], algos=["pemn"])[:2]
    assert job_key(sel, base, None) != job_key(off, base, None)
    # a pair-only setting retrains the pairs, not the base
    longer = spec.model_copy(update={"training": spec.training.model_copy(
        update={"select": SelectSpec(pair_max_budget_agent_steps=10**6)})})  # fmt: skip
    assert job_key(longer, base, None) == job_key(sel, base, None)
    assert job_key(longer, pair, "k") != job_key(sel, pair, "k")


def test_over_accel_weight_keys_the_clones_and_jobs_of_its_levels_only(spec, tmp_path):
    """``training.bc_over_accel_weight`` {1: w} retrains level 1's clones and jobs (PeMN and
    baselines) and nothing on other levels; a weight of 1 is the key from before it existed."""
    from pemn_datagen.rl.clone import clone_dir
    from pemn_datagen.rl.jobs import baseline_job, job_key
    from pemn_datagen.rl.ppo import Policy

    def with_(weight):
        return spec.model_copy(update={"training": spec.training.model_copy(
            update={"bc_over_accel_weight": weight})})  # fmt: skip

    unset, one, level1 = with_(1.0), with_({1: 1.0}), with_({1: 10.0})
    assert level1.training.over_accel_weight(1) == 10.0
    assert level1.training.over_accel_weight(3) == 1.0 == unset.training.over_accel_weight(1)
    for level, changed in ((1, True), (3, False)):
        jobs = plan(spec, [level], algos=["pemn"])[:1] + [
            baseline_job(spec, level, a) for a in ("ippo", "mappo", "mfpo")]  # fmt: skip
        for job in jobs:
            assert job_key(one, job, None) == job_key(unset, job, None)
            assert (job_key(level1, job, None) != job_key(unset, job, None)) is changed
        for cond in (True, False):
            pol = Policy("pemn" if cond else "ippo", 8, 2, [16], cond, -0.5)
            same = clone_dir(unset, level, pol, tmp_path)
            assert clone_dir(one, level, pol, tmp_path) == same
            assert (clone_dir(level1, level, pol, tmp_path) != same) is changed


def test_oncoming_min_keys_the_conditioned_clone_and_pemn_jobs_of_its_levels_only(spec, tmp_path):
    """``training.bc_prior.oncoming_min_mps`` {1: v} changes the rule driver that level 1's
    conditioned clone imitates: it retrains that clone and level 1's PeMN jobs, not the
    baselines (their clone has no prior) and nothing on other levels; 0.5 is the key from
    before the setting existed."""
    from pemn_datagen.rl.clone import clone_dir
    from pemn_datagen.rl.jobs import baseline_job, job_key
    from pemn_datagen.rl.ppo import Policy

    def with_(value):
        prior = spec.training.bc_prior.model_copy(update={"oncoming_min_mps": value})
        return spec.model_copy(update={"training": spec.training.model_copy(
            update={"bc_prior": prior})})  # fmt: skip

    unset, default, level1 = with_(0.5), with_({1: 0.5}), with_({1: 8.0})
    assert prior_config(level1.training.bc_prior, 1).oncoming_min_mps == 8.0
    assert prior_config(level1.training.bc_prior, 3).oncoming_min_mps == 0.5
    for level in (1, 3):
        pemn = plan(spec, [level], algos=["pemn"])[:1]
        base = [baseline_job(spec, level, a) for a in ("ippo", "mappo", "mfpo")]
        for job in pemn + base:
            assert job_key(default, job, None) == job_key(unset, job, None)
            changed = level == 1 and job.algo == "pemn"
            assert (job_key(level1, job, None) != job_key(unset, job, None)) is changed
        for cond in (True, False):
            pol = Policy("pemn" if cond else "ippo", 8, 2, [16], cond, -0.5)
            same = clone_dir(unset, level, pol, tmp_path)
            assert clone_dir(default, level, pol, tmp_path) == same
            assert (clone_dir(level1, level, pol, tmp_path) != same) is (level == 1 and cond)


def test_bc_anchor_keys_every_job_of_its_levels_only(spec, tmp_path):
    """``training.bc_anchor`` {1: w} retrains level 1's jobs (PeMN and baselines: the anchor
    is part of the PPO core), not its clones (they are fitted before PPO) and nothing on
    other levels; 0 is the key from before the setting existed."""
    from pemn_datagen.rl.clone import clone_dir
    from pemn_datagen.rl.jobs import baseline_job, job_key
    from pemn_datagen.rl.ppo import Policy

    def with_(weight):
        return spec.model_copy(update={"training": spec.training.model_copy(
            update={"bc_anchor": weight})})  # fmt: skip

    unset, zero, level1 = with_(0.0), with_({1: 0.0}), with_({1: 10.0})
    assert level1.training.anchor_coef(1) == 10.0
    assert level1.training.anchor_coef(3) == 0.0 == unset.training.anchor_coef(1)
    for level, changed in ((1, True), (3, False)):
        jobs = plan(spec, [level], algos=["pemn"])[:2] + [
            baseline_job(spec, level, a) for a in ("ippo", "mappo", "mfpo")]  # fmt: skip
        for job in jobs:
            assert job_key(zero, job, None) == job_key(unset, job, None)
            assert (job_key(level1, job, None) != job_key(unset, job, None)) is changed
        for cond in (True, False):
            pol = Policy("pemn" if cond else "ippo", 8, 2, [16], cond, -0.5)
            assert clone_dir(level1, level, pol, tmp_path) == clone_dir(unset, level, pol, tmp_path)
    # from scratch a base or a baseline has no warm start to hold: the weight does nothing
    scratch = {"warm_start": "none"}
    unset_s, level1_s = (sp.model_copy(update={"training": sp.training.model_copy(
        update=scratch)}) for sp in (unset, level1))  # fmt: skip
    base, pair = plan(spec, [1], algos=["pemn"])[:2]
    assert job_key(level1_s, base, None) == job_key(unset_s, base, None)
    assert job_key(level1_s, pair, "parent") != job_key(unset_s, pair, "parent")
    # a decaying anchor is another job where there is an anchor, the same where there is none
    decay = level1.model_copy(update={"training": level1.training.model_copy(
        update={"bc_anchor_decay_agent_steps": 1_000_000})})  # fmt: skip
    for level, changed in ((1, True), (3, False)):
        for job in plan(spec, [level], algos=["pemn"])[:2]:
            assert (job_key(decay, job, None) != job_key(level1, job, None)) is changed


def test_bc_candidates_key_the_pemn_jobs_of_its_levels_only(spec, tmp_path):
    """``training.bc_candidates`` {1: k} retrains level 1's PeMN base (a pair through its
    parent's key), not the baselines (their clone is fitted once), not the clones themselves
    (each candidate is cached as the clone of its own seed) and nothing on other levels; 1 is
    the key from before the setting existed."""
    from pemn_datagen.rl.clone import clone_dir
    from pemn_datagen.rl.jobs import baseline_job, job_key
    from pemn_datagen.rl.ppo import Policy

    def with_(k, episodes=100):
        return spec.model_copy(update={"training": spec.training.model_copy(
            update={"bc_candidates": k, "bc_candidate_episodes": episodes})})  # fmt: skip

    unset, one, level1 = with_(1), with_({1: 1}, 50), with_({1: 3})
    assert level1.training.clone_candidates(1) == 3
    assert level1.training.clone_candidates(3) == 1 == unset.training.clone_candidates(1)
    for level, changed in ((1, True), (3, False)):
        base, pair = plan(spec, [level], algos=["pemn"])[:2]
        assert job_key(one, base, None) == job_key(unset, base, None)
        assert (job_key(level1, base, None) != job_key(unset, base, None)) is changed
        assert job_key(level1, pair, "parent") == job_key(unset, pair, "parent")
        for job in [baseline_job(spec, level, a) for a in ("ippo", "mappo", "mfpo")]:
            assert job_key(level1, job, None) == job_key(unset, job, None)
        if changed:  # the number of validation episodes is part of the choice
            assert job_key(with_({1: 3}, 50), base, None) != job_key(level1, base, None)
        for cond in (True, False):
            pol = Policy("pemn" if cond else "ippo", 8, 2, [16], cond, -0.5)
            assert clone_dir(level1, level, pol, tmp_path) == clone_dir(unset, level, pol, tmp_path)
