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
    ratio_rate,
    t_interval,
    t_quantile,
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
