"""Rates and their uncertainty: the Wilson interval of a proportion, an agent-level rate's
standard error with episodes as the unit, and summaries of an (n, n) personality-pair table
(the mean by alpha, its standard errors, the trend in the pair's mean alpha); over a few
runs (training seeds): the t interval of a mean, the paired t test with Holm's correction,
the seeds a paired comparison needs (its power), and the robust aggregates of Agarwal et al.
2021 ("Deep RL at the edge of the statistical precipice", the ``rliable`` package): the
interquartile mean, stratified bootstrap intervals and the probability of improvement."""

from __future__ import annotations

import functools
import math

import numpy as np

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval (95 % by default) of a binomial proportion k / n; (nan, nan)
    for n = 0. The bounds never exclude k / n (rounding could at k = 0 or k = n)."""
    if n <= 0:
        return math.nan, math.nan
    if not 0 <= k <= n:
        raise ValueError(f"wilson: need 0 <= k <= n, got k={k}, n={n}")
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, min(centre - half, p)), min(1.0, max(centre + half, p))


def ratio_rate(hits: np.ndarray, present: np.ndarray) -> tuple[float, float]:
    """The agent-level rate sum(hits) / sum(present) over episodes (rows) and its standard
    error with episodes as the unit (the cars of one episode are not independent: a collision
    usually takes two), by the ratio estimator's linearisation."""
    h, m = hits.sum(1).astype(float), present.sum(1).astype(float)
    rate = h.sum() / max(m.sum(), 1.0)
    e = len(h)
    if e < 2:
        return float(rate), float("nan")
    resid = (h - rate * m) / max(m.mean(), 1e-12)
    return float(rate), float(np.sqrt((resid**2).sum() / (e * (e - 1))))


def by_alpha(table: np.ndarray) -> list[float]:
    """For each alpha of the grid, the mean of an (n, n) pair table over the pairs that
    include it: its row and its column, the pair of two such cars counted in both."""
    n = len(table)
    return [(table[i].sum() + table[:, i].sum()) / (2 * n) for i in range(n)]


def by_alpha_se(se: np.ndarray) -> list[float]:
    """Standard errors of ``by_alpha`` for an (n, n) table of independent cells' errors: alpha
    i's mean weighs its row and column 1 / 2n each and the pair (i, i) 2 / 2n, so that cell's
    variance counts 4 times: once in the row sum, once in the column sum, twice more here."""
    v = np.asarray(se, float) ** 2
    return (np.sqrt(v.sum(1) + v.sum(0) + 2 * np.diag(v)) / (2 * len(v))).tolist()


def alpha_trend(alphas, table: np.ndarray, se: np.ndarray) -> tuple[float, float]:
    """Least-squares slope of an (n, n) pair table on the pair's mean alpha, over its n x n
    cells, and the slope's standard error from the cells' (treated as independent)."""
    a = np.asarray(alphas, float)
    x = ((a[:, None] + a[None, :]) / 2).ravel()
    dx = x - x.mean()
    w = dx / (dx**2).sum()
    return float((w * table.ravel()).sum()), float(np.sqrt((w**2 * se.ravel() ** 2).sum()))


def _betacf(a: float, b: float, x: float) -> float:
    """The continued fraction of the regularized incomplete beta function (modified Lentz),
    converging fast for x < (a + 1) / (a + b + 2)."""
    tiny, eps = 1e-300, 1e-15
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 400):
        m2 = 2 * m
        for num in (m * (b - m) * x / ((qam + m2) * (a + m2)),
                    -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))):  # fmt: skip
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < eps:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """The regularized incomplete beta function I_x(a, b) (0 <= x <= 1, a, b > 0), by its
    continued fraction (Numerical Recipes 6.4) on the side where it converges."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
                     + a * math.log(x) + b * math.log1p(-x))  # fmt: skip
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _betacf(a, b, x) / a
    return 1.0 - front * _betacf(b, a, 1.0 - x) / b


def t_sf(x: float, df: int) -> float:
    """Student's t upper tail P(T > x) for T with ``df`` degrees of freedom:
    0.5 I_{df / (df + x^2)}(df / 2, 1 / 2) for x >= 0 (and 1 minus that below 0), exact to
    about 1e-14 at every x."""
    if df < 1:
        raise ValueError(f"t_sf: need df >= 1, got {df}")
    if math.isnan(x):
        return math.nan
    tail = 0.5 * betainc(df / 2.0, 0.5, df / (df + x * x))
    return tail if x >= 0 else 1.0 - tail


@functools.cache
def t_quantile(p: float, df: int) -> float:
    """Student's t quantile: the x with P(T <= x) = p for T with ``df`` degrees of freedom
    (0.5 < p < 1), by bisection on :func:`t_sf` (kept per (p, df): a table asks for the
    same few many times)."""
    if not 0.5 < p < 1 or df < 1:
        raise ValueError(f"t_quantile: need 0.5 < p < 1 and df >= 1, got p={p}, df={df}")
    lo, hi = 0.0, 1.0
    while t_sf(hi, df) > 1 - p:
        hi *= 2
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if t_sf(mid, df) > 1 - p else (lo, mid)
    return (lo + hi) / 2


def t_interval(
    values, level: float = 0.95, bounds: tuple[float, float] = (0.0, 1.0)
) -> tuple[float, float]:
    """The ``level`` t interval of the mean of ``values`` (independent runs, e.g. one rate per
    training seed), clipped to ``bounds`` (default [0, 1]: the values are rates; (-1, 1) for
    differences of rates); (nan, nan) for fewer than 2."""
    v = np.asarray(values, float)
    if len(v) < 2:
        return math.nan, math.nan
    half = t_quantile(0.5 + level / 2, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v))
    return max(bounds[0], float(v.mean() - half)), min(bounds[1], float(v.mean() + half))


# ---------------------------------------------------------------------------- comparisons
def paired_t_pvalue(differences) -> float:
    """Two-sided p-value of the paired t test that the mean of ``differences`` (one per
    pair, e.g. per training seed: method A's rate minus B's on the same seed and maps) is 0;
    nan for fewer than 2 or any nan, 1.0 when every difference is 0, 0.0 when they all equal
    one non-zero value."""
    d = np.asarray(differences, float)
    if len(d) < 2 or np.isnan(d).any():
        return math.nan
    sd = d.std(ddof=1)
    if sd == 0:
        return 1.0 if d.mean() == 0 else 0.0
    return min(1.0, 2.0 * t_sf(abs(d.mean()) / (sd / math.sqrt(len(d))), len(d) - 1))


def holm(pvalues) -> list[float]:
    """Holm's step-down adjustment of ``pvalues`` for the family of their comparisons: the
    i-th smallest p (i = 1..m) becomes max over j <= i of min(1, (m - j + 1) p_(j)); reject
    where the adjusted p is below the level (the family-wise error rate is then at most
    that level). nan p-values are left out of the family and stay nan."""
    p = np.asarray(pvalues, float)
    out = np.full(len(p), math.nan)
    ok = np.flatnonzero(~np.isnan(p))
    m = len(ok)
    running = 0.0
    for rank, i in enumerate(ok[np.argsort(p[ok], kind="stable")]):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out.tolist()


def detectable_difference(sd: float, n: int, alpha: float = 0.05, power: float = 0.8) -> float:
    """The smallest mean difference that a paired two-sided t test over ``n`` pairs (seeds)
    detects with probability ``power`` at level ``alpha`` when the paired differences have
    standard deviation ``sd``: delta = (t_{1-alpha/2, n-1} + t_{power, n-1}) sd / sqrt(n)
    (the usual approximation of the noncentral t by a shifted central t)."""
    if n < 2:
        return math.nan
    q = t_quantile(1 - alpha / 2, n - 1) + t_quantile(power, n - 1)
    return q * sd / math.sqrt(n)


def seeds_needed(
    sd: float, delta: float = 0.05, alpha: float = 0.05, power: float = 0.8, most: int = 10000
) -> int:
    """Seeds (pairs) a paired two-sided t test needs to detect a mean difference ``delta``
    at level ``alpha`` with probability ``power``, the per-seed differences having standard
    deviation ``sd`` (measured; for two independent rows of spread s each, sd = sqrt(2) s):
    the smallest n >= 2 with

        n >= ((t_{1-alpha/2, n-1} + t_{power, n-1}) sd / delta)^2,

    i.e. :func:`detectable_difference` (sd, n) <= delta. The normal version
    n = ((z_{1-alpha/2} + z_{power}) sd / delta)^2 is the lower bound the search starts
    from (t quantiles exceed z's). ``sd`` 0: 2 seeds; ``most``: the search's cap (returned
    when even that many would not do)."""
    if not sd >= 0 or not delta > 0:
        raise ValueError(f"seeds_needed: need sd >= 0 and delta > 0, got sd={sd}, delta={delta}")
    if sd == 0:
        return 2
    z = _z(1 - alpha / 2) + _z(power)
    n = max(2, math.ceil((z * sd / delta) ** 2))
    while n < most and detectable_difference(sd, n, alpha, power) > delta:
        n += 1
    return n


def _z(p: float) -> float:
    """The standard normal's p quantile (0.5 < p < 1), by bisection on erfc."""
    lo, hi = 0.0, 10.0
    for _ in range(80):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if 0.5 * math.erfc(mid / math.sqrt(2)) > 1 - p else (lo, mid)
    return (lo + hi) / 2


# ---------------------------------------------------------------------------- robust aggregates
def iqm(scores) -> float:
    """The interquartile mean of ``scores`` (any shape, all values pooled): the mean of the
    middle 50 %, floor(n / 4) values cut at each end of the sorted values (as
    ``scipy.stats.trim_mean(x, 0.25)`` and ``rliable.metrics.aggregate_iqm``); robust to a
    run that failed outright, less noisy than the median."""
    x = np.asarray(scores, float).ravel()
    return float(iqm_batch(x[None])[0]) if len(x) else math.nan


def iqm_batch(scores: np.ndarray) -> np.ndarray:
    """:func:`iqm` of each ``scores[b]``, (B, ...) -> (B,); nan where a score is nan."""
    x = np.sort(scores.reshape(len(scores), -1), axis=1)
    cut = int(0.25 * x.shape[1])
    out = x[:, cut : x.shape[1] - cut].mean(1)
    return np.where(np.isnan(x).any(1), np.nan, out)


def probability_of_improvement(x, y) -> float:
    """P(X > Y) of Agarwal et al. 2021: for score arrays ``x`` and ``y`` (runs, tasks), the
    mean over tasks of the Mann-Whitney statistic P(x_i > y_j) + 0.5 P(x_i = y_j) over
    every pair of their runs on that task; 0.5: neither is better."""
    x, y = np.atleast_2d(np.asarray(x, float)), np.atleast_2d(np.asarray(y, float))
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"probability_of_improvement: tasks differ, {x.shape} vs {y.shape}")
    return float(probability_of_improvement_batch(x[None], y[None])[0])


def probability_of_improvement_batch(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """:func:`probability_of_improvement` of each (``x[b]``, ``y[b]``), (B, runs, tasks)."""
    a, b = x[:, :, None, :], y[:, None, :, :]
    return ((a > b).mean((1, 2)) + 0.5 * (a == b).mean((1, 2))).mean(1)


def stratified_bootstrap(
    stat,
    *scores,
    reps: int = 2000,
    level: float = 0.95,
    seed: int = 0,
    paired: bool = True,
) -> tuple[float, float, float]:
    """``stat`` of ``scores`` and its percentile bootstrap interval, each array (runs, tasks)
    resampled by the stratified bootstrap of Agarwal et al. 2021: runs drawn with
    replacement within each task (column) separately. ``stat`` takes the arrays with a
    leading axis of B resamples, (B, runs, tasks), and returns (B,) values
    (:func:`iqm_batch`, :func:`probability_of_improvement_batch`). ``paired``: every array
    draws the same run indices (their runs are paired, e.g. by training seed and evaluation
    maps), else each its own. Returns (value, lo, hi); lo = hi = value for a single run."""
    arrs = [np.atleast_2d(np.asarray(s, float)) for s in scores]
    value = float(stat(*(a[None] for a in arrs))[0])
    runs = {a.shape[0] for a in arrs}
    if max(runs) < 2:
        return value, value, value
    if paired and len(runs) > 1:
        raise ValueError(f"stratified_bootstrap: paired arrays need as many runs, got {runs}")
    rng = np.random.default_rng(seed)
    drawn, idx = [], None
    for a in arrs:
        n, t = a.shape
        if not paired or idx is None:
            idx = rng.integers(n, size=(reps, n, t))
        drawn.append(np.take_along_axis(np.broadcast_to(a, (reps, n, t)), idx, 1))
    out = stat(*drawn)
    tail = (1 - level) / 2 * 100
    lo, hi = np.percentile(out, [tail, 100 - tail])
    return value, float(lo), float(hi)
