"""Motion-forecasting metrics in the Argoverse 2 convention, and intervals clustered by episode.

A forecast of one window is K trajectories ``(K, F, 2)`` with probabilities ``(K,)``. For
K = k the k most probable modes are kept and their probabilities renormalised; the mode
scored is the one of the lowest final displacement (FDE) among them, and every metric is
that mode's (av2's ``eval.metrics``):

- minADE: its mean displacement over the F future steps [m];
- minFDE: its displacement at the last future step [m];
- miss: its FDE above :data:`MISS_M` (2.0 m);
- brier-minFDE: minFDE + (1 - its probability)^2.

Windows of one episode are not independent (neighbouring current steps of one car share
most of their future), so a mean's interval treats each episode as one cluster:
:func:`clustered_mean`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..stats import t_quantile

__all__ = ["MISS_M", "Interval", "clustered_mean", "forecast_metrics"]

MISS_M = 2.0  # [m] the final displacement above which a forecast misses (Argoverse 2)
METRICS = ("min_ade", "min_fde", "miss_rate", "brier_min_fde")


def forecast_metrics(
    pred: np.ndarray, prob: np.ndarray, truth: np.ndarray, k: int
) -> dict[str, np.ndarray]:
    """Per-window metrics of the top-``k`` modes.

    Args:
        pred: (B, K, F, 2) forecast positions [m], K >= k.
        prob: (B, K) the modes' probabilities (or any non-negative scores).
        truth: (B, F, 2) the recorded positions [m].
        k: modes kept, the most probable first (ties: the lower mode index).

    Returns:
        ``{metric: (B,) float64}`` for each of :data:`METRICS` (``miss_rate`` as 0 / 1).
    """
    pred, prob, truth = np.asarray(pred, float), np.asarray(prob, float), np.asarray(truth, float)
    if pred.ndim != 4 or pred.shape[1] < k or k < 1:
        raise ValueError(f"pred of shape {pred.shape} has fewer than k = {k} modes")
    top = np.argsort(-prob, axis=1, kind="stable")[:, :k]  # (B, k)
    rows = np.arange(len(pred))[:, None]
    modes, p = pred[rows, top], prob[rows, top]  # (B, k, F, 2), (B, k)
    total = p.sum(axis=1, keepdims=True)
    p = np.divide(p, total, out=np.full_like(p, 1.0 / k), where=total > 0)
    err = np.linalg.norm(modes - truth[:, None], axis=-1)  # (B, k, F)
    fde = err[:, :, -1]
    best = np.argmin(fde, axis=1)  # the lowest FDE; the first such mode on ties
    b = np.arange(len(pred))
    min_fde = fde[b, best]
    return {
        "min_ade": err[b, best].mean(axis=1),
        "min_fde": min_fde,
        "miss_rate": (min_fde > MISS_M).astype(float),
        "brier_min_fde": min_fde + (1.0 - p[b, best]) ** 2,
    }


class Interval(NamedTuple):
    """A mean with its 95% interval and standard error, and the clusters behind it."""

    mean: float
    lo: float
    hi: float
    se: float
    clusters: int
    n: int


def clustered_mean(values: np.ndarray, clusters: np.ndarray, level: float = 0.95) -> Interval:
    """The mean of ``values`` (B,) with a cluster-robust standard error, each distinct value
    of ``clusters`` (B,) (the episode) one cluster: the variance of the clusters' sums
    about their share of the mean, with G / (G - 1) for G clusters, and a t interval on
    G - 1 degrees of freedom. NaN values are dropped; (nan ...) when fewer than 2 clusters."""
    v, c = np.asarray(values, float), np.asarray(clusters)
    keep = ~np.isnan(v)
    v, c = v[keep], c[keep]
    n = len(v)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, math.nan, 0, 0)
    _, idx = np.unique(c, return_inverse=True)
    g = int(idx.max()) + 1
    mean = float(v.mean())
    if g < 2:
        return Interval(mean, math.nan, math.nan, math.nan, g, n)
    resid = np.bincount(idx, weights=v - mean, minlength=g)  # each cluster's sum about the mean
    se = math.sqrt(g / (g - 1) * float((resid**2).sum())) / n
    half = t_quantile(0.5 + level / 2, g - 1) * se
    return Interval(mean, mean - half, mean + half, se, g, n)
