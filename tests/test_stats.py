"""Rates and intervals (``pemn_datagen.stats``): the Wilson interval, agent-level rates with
episode-level standard errors, and the collision trend in alpha."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pemn_datagen.stats import (
    alpha_trend,
    by_alpha,
    by_alpha_se,
    detectable_difference,
    holm,
    iqm,
    iqm_batch,
    paired_t_pvalue,
    probability_of_improvement,
    probability_of_improvement_batch,
    ratio_rate,
    seeds_needed,
    stratified_bootstrap,
    t_interval,
    t_quantile,
    t_sf,
    wilson,
)


def test_ratio_rate_with_equal_cars_per_episode_is_the_mean_and_its_standard_error():
    rng = np.random.default_rng(0)
    hits = rng.random((50, 2)) < 0.3
    present = np.ones((50, 2), bool)
    rate, se = ratio_rate(hits, present)
    frac = hits.mean(1)
    assert rate == pytest.approx(frac.mean())
    assert se == pytest.approx(frac.std(ddof=1) / np.sqrt(50))


def test_ratio_rate_standard_error_matches_the_spread_of_repeated_draws():
    # two cars an episode that collide together (as they do): the car count overstates the
    # information, the episode count does not
    rng = np.random.default_rng(1)
    rates, ses = [], []
    for _ in range(2000):
        both = rng.random(200) < 0.05
        one = rng.random(200) < 0.02
        hits = np.stack([both | one, both], 1)
        present = np.ones_like(hits)
        present[rng.random(200) < 0.1, 1] = False  # some single-car episodes
        hits &= present
        r, s = ratio_rate(hits, present)
        rates.append(r)
        ses.append(s)
    assert np.mean(ses) == pytest.approx(np.std(rates), rel=0.05)
    naive = np.sqrt(np.mean(rates) * (1 - np.mean(rates)) / 380)  # cars as independent
    assert np.std(rates) > 1.2 * naive


def test_ratio_rate_of_one_episode_has_no_standard_error():
    rate, se = ratio_rate(np.array([[True, False]]), np.ones((1, 2), bool))
    assert rate == 0.5 and np.isnan(se)


def test_alpha_trend_recovers_the_slope_of_a_table_linear_in_the_pairs_mean_alpha():
    a = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    x = (np.add.outer(a, a)) / 2
    slope, se = alpha_trend(a, 0.01 + 0.03 * x, np.full((6, 6), 0.002))
    assert slope == pytest.approx(0.03)
    dx = x.ravel() - x.mean()
    assert se == pytest.approx(0.002 / np.sqrt((dx**2).sum()))
    # only the left car's alpha matters: over the grid the two alphas are uncorrelated, so the
    # slope is the left car's (raising both alphas by one raises the table by 0.02)
    left = np.repeat(np.array(a)[:, None], 6, 1)
    assert alpha_trend(a, 0.02 * left, np.zeros((6, 6)))[0] == pytest.approx(0.02)
    assert alpha_trend(a, np.full((6, 6), 0.05), np.zeros((6, 6)))[0] == pytest.approx(0.0)


def test_by_alpha_se_matches_the_spread_of_by_alpha_over_noisy_tables():
    rng = np.random.default_rng(2)
    se = rng.uniform(0.001, 0.01, (6, 6))
    draws = np.array([by_alpha(0.05 + se * rng.standard_normal((6, 6))) for _ in range(4000)])
    assert np.allclose(by_alpha_se(se), draws.std(0), rtol=0.06)


def test_wilson_textbook_values_and_edges():
    assert wilson(3, 10) == pytest.approx((0.10779, 0.60322), abs=1e-4)
    assert wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson(0, 5)[0] == 0.0 and wilson(5, 5)[1] == 1.0
    assert all(math.isnan(v) for v in wilson(0, 0))
    with pytest.raises(ValueError, match="0 <= k <= n"):
        wilson(5, 4)


def test_wilson_bounds_never_exclude_the_rate():
    """At k = 0 and k = n rounding used to put a bound past p (a negative error bar that
    matplotlib refused, which stopped a build before its manifest)."""
    for n in (1, 3, 7, 40, 41, 97, 200, 1000):
        for k in range(n + 1):
            lo, hi = wilson(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0, (k, n, lo, hi)


@pytest.mark.parametrize(
    ("df", "want"),
    [(1, 12.7062), (2, 4.3027), (3, 3.1824), (5, 2.5706), (10, 2.2281), (30, 2.0423)],
)
def test_t_quantile_matches_the_tables(df, want):
    assert t_quantile(0.975, df) == pytest.approx(want, rel=1e-4)


def test_t_interval_over_seeds():
    lo, hi = t_interval([0.8, 0.9, 0.85])
    half = 4.3027 * 0.05 / math.sqrt(3)  # t(2) x sd / sqrt(n)
    assert (lo, hi) == pytest.approx((0.85 - half, 0.85 + half), abs=1e-4)
    assert t_interval([0.98, 1.0, 1.0])[1] == 1.0  # a rate's interval stays in [0, 1]
    assert all(math.isnan(x) for x in t_interval([0.9]))  # one seed: no spread to show
    lo, hi = t_interval([-0.05, 0.0, -0.1], bounds=(-1.0, 1.0))  # differences of rates
    assert (lo, hi) == pytest.approx((-0.05 - half, -0.05 + half), abs=1e-4)
    with pytest.raises(ValueError, match="t_quantile"):
        t_quantile(0.4, 3)


# ------------------------------------------------------------------ comparisons over seeds
def test_seeds_needed_for_a_hand_worked_case():
    # per-seed differences of sd 0.05, a difference of 0.05 sought (alpha 0.05, power 0.8):
    # n >= ((t_{0.975, n-1} + t_{0.8, n-1}) * 0.05 / 0.05)^2, from tables of Student's t:
    #   n = 8 (the normal start: (1.960 + 0.842)^2 = 7.85): (2.365 + 0.896)^2 = 10.63 > 8
    #   n = 9:  (2.306 + 0.889)^2 = 10.21 > 9
    #   n = 10: (2.262 + 0.883)^2 = 9.89 <= 10, so 10 seeds
    assert seeds_needed(0.05, 0.05) == 10
    assert detectable_difference(0.05, 10) == pytest.approx(3.145 * 0.05 / np.sqrt(10), abs=2e-4)
    assert detectable_difference(0.05, 9) > 0.05 >= detectable_difference(0.05, 10)
    # twice the spread: four times the normal start ((2.802 * 2)^2 = 31.4, so 32); t adds two
    assert seeds_needed(0.10, 0.05) == 34
    assert seeds_needed(0.0, 0.05) == 2
    with pytest.raises(ValueError, match="delta > 0"):
        seeds_needed(0.05, 0.0)


def test_paired_t_pvalue_and_t_sf():
    # d = (0.1, 0.2, 0.15): mean 0.15, sd 0.05, t = 0.15 / (0.05 / sqrt 3) = 5.196 on 2 df;
    # P(|T| > 5.196) for 2 df = 1 - t / sqrt(2 + t^2) = 0.0351
    t = 0.15 / (0.05 / np.sqrt(3))
    assert paired_t_pvalue([0.1, 0.2, 0.15]) == pytest.approx(1 - t / np.sqrt(2 + t * t), rel=1e-5)
    assert t_sf(t_quantile(0.975, 4), 4) == pytest.approx(0.025, abs=1e-9)
    assert t_sf(-1.0, 3) == pytest.approx(1 - t_sf(1.0, 3))
    assert paired_t_pvalue([0.0, 0.0]) == 1.0 and paired_t_pvalue([0.1, 0.1]) == 0.0
    assert math.isnan(paired_t_pvalue([0.1])) and math.isnan(paired_t_pvalue([0.1, math.nan]))
    # closed forms at every size of t: 1 df is Cauchy, P(T > x) = 1/2 - atan(x) / pi; 2 df,
    # 1/2 - x / (2 sqrt(2 + x^2)); a mean difference of (float) zero is no evidence at all
    for x in (1e-16, 1e-5, 1e-3, 0.5, 1.0, 3.0, 40.0):
        assert t_sf(x, 1) == pytest.approx(0.5 - math.atan(x) / math.pi, rel=1e-9)
        assert t_sf(x, 2) == pytest.approx(0.5 - x / (2 * math.sqrt(2 + x * x)), rel=1e-9)
    assert paired_t_pvalue([0.03, -0.02, -0.01]) > 0.99


def test_holm_adjusts_step_down():
    # sorted 0.01, 0.03, 0.04 of m = 3: 3 x 0.01 = 0.03, 2 x 0.03 = 0.06, max(0.06, 1 x 0.04)
    got = holm([0.04, 0.01, math.nan, 0.03])
    assert got[:2] == pytest.approx([0.06, 0.03]) and got[3] == pytest.approx(0.06)
    assert math.isnan(got[2])
    assert holm([0.5, 0.9]) == [1.0, 1.0]


def test_iqm_and_probability_of_improvement():
    assert iqm([1, 2, 3, 4, 5, 6, 7, 100]) == 4.5  # 2 cut at each end of 8
    assert iqm(np.arange(10.0)) == pytest.approx(np.mean(np.arange(2, 8)))
    assert math.isnan(iqm([1, 2, 3, math.nan, 5, 6, 7, 8]))  # a failed score is not cut away
    x = np.array([[0.9, 0.5], [0.8, 0.5]])  # (runs, tasks)
    y = np.array([[0.7, 0.5], [0.85, 0.4]])
    # task 0: x > y in 3 of 4 run pairs; task 1: x = y twice, x > y twice: (1 + 1) / 4 + 2 / 4
    assert probability_of_improvement(x, y) == pytest.approx((0.75 + 0.75) / 2)
    assert probability_of_improvement(x, x) == 0.5


def test_stratified_bootstrap_resamples_runs_within_tasks():
    rng = np.random.default_rng(3)
    x = rng.normal(0.6, 0.05, (20, 4))
    v, lo, hi = stratified_bootstrap(iqm_batch, x, reps=500)
    assert v == pytest.approx(iqm(x)) and lo < v < hi and hi - lo < 0.1
    # the spread of the resampled IQMs is the IQM's sampling spread (20 runs of 4 tasks)
    draws = [iqm(rng.normal(0.6, 0.05, (20, 4))) for _ in range(300)]
    assert hi - lo == pytest.approx(2 * 1.96 * np.std(draws), rel=0.35)
    # paired: the same runs drawn for both, so a constant shift stays exactly that
    diff = lambda a, b: (a - b).mean((1, 2))  # noqa: E731
    d, dlo, dhi = stratified_bootstrap(diff, x + 0.1, x, reps=200)
    assert d == pytest.approx(0.1) and dlo == pytest.approx(0.1) and dhi == pytest.approx(0.1)
    _, ulo, uhi = stratified_bootstrap(diff, x + 0.1, x, reps=200, paired=False)
    assert ulo < 0.1 - 1e-3 and uhi > 0.1 + 1e-3
    p, plo, phi = stratified_bootstrap(probability_of_improvement_batch, x + 0.01, x, reps=200)
    assert p == pytest.approx(probability_of_improvement(x + 0.01, x)) and plo < phi
    one = stratified_bootstrap(iqm_batch, x[:1])
    assert one[0] == one[1] == one[2]
