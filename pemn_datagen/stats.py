"""Rates and their uncertainty: the Wilson interval of a proportion, an agent-level rate's
standard error with episodes as the unit, and summaries of an (n, n) personality-pair table
(the mean by alpha, its standard errors, the trend in the pair's mean alpha), and the t
interval of a mean over a few runs (training seeds)."""

from __future__ import annotations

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


def t_quantile(p: float, df: int) -> float:
    """Student's t quantile: the x with P(T <= x) = p for T with ``df`` degrees of freedom
    (0.5 < p < 1), by bisection on the density integrated numerically."""
    if not 0.5 < p < 1 or df < 1:
        raise ValueError(f"t_quantile: need 0.5 < p < 1 and df >= 1, got p={p}, df={df}")
    log_c = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)

    u = np.linspace(0.0, 1.0, 20001)  # t = x / u maps [x, inf) onto (0, 1]; dt = x / u^2 du

    def upper_tail(x: float) -> float:  # P(T > x), x >= 0; the integrand is 0 at u = 0
        t = x / u[1:]
        dens = np.exp(log_c - (df + 1) / 2 * np.log1p(t * t / df)) * x / (u[1:] * u[1:])
        return float(np.trapezoid(np.concatenate([[0.0], dens]), u))

    lo, hi = 0.0, 1.0
    while upper_tail(hi) > 1 - p:
        hi *= 2
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if upper_tail(mid) > 1 - p else (lo, mid)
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
