"""Example windows for the report: a few test windows chosen by a fixed rule, each with its
scene (in the focal car's frame) and every fitted model's forecast, as JSON-able dicts.

The rule: the reference model is the MLP (seed 0, or the lowest seed fitted) of the lowest
mean K = 6 minFDE over the test windows (without an MLP, the model of the most modes). Its
spread on a window is the probability-weighted RMS distance of its modes' end points from
their weighted mean [m]. In turn, for each kind of :data:`KINDS`, the window of the largest
spread among those of that kind, from an episode not yet shown where there is one:

- ``give-way fork``: the current step within :data:`~.task.GIVE_WAY_S` of the episode's
  yield step, and another car within ``within_m`` (any fork window when none is near one);
- ``free road``: no other car within ``within_m``, away from a fork;
- ``interacting, away from a fork``: another car within ``within_m``, away from a fork.

A kind without a window is skipped; past the kinds (``n`` > 3, or a kind skipped), the
windows of the largest spread left. Ties go to the window first in the test order.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .metrics import forecast_metrics
from .models import Windows
from .task import at_fork, interacting

__all__ = ["KINDS", "example_windows"]

KINDS = ("give-way fork", "free road", "interacting, away from a fork")
CHUNK = 4096  # windows per predict call while scoring the reference model


def _first_seeds(fitted: dict[tuple[str, int], Any]) -> dict[tuple[str, int], Any]:
    """Each model once: at its lowest fitted seed, in the order first fitted."""
    low: dict[str, int] = {}
    for name, seed in fitted:
        low[name] = min(seed, low.get(name, seed))
    return {(name, seed): fitted[(name, seed)] for name, seed in low.items()}


def _predict(model: Any, w: Windows) -> tuple[np.ndarray, np.ndarray]:
    parts = [model.predict(w.take(np.arange(s, min(s + CHUNK, len(w)))))
             for s in range(0, len(w), CHUNK)]  # fmt: skip
    return np.concatenate([p for p, _ in parts]), np.concatenate([q for _, q in parts])


def _spread(pred: np.ndarray, prob: np.ndarray) -> np.ndarray:
    """(B,) the probability-weighted RMS distance of the K end points from their weighted
    mean [m]; ``pred`` (B, K, F, 2), ``prob`` (B, K)."""
    p = prob / prob.sum(axis=1, keepdims=True)
    end = pred[:, :, -1]  # (B, K, 2)
    mean = (p[:, :, None] * end).sum(axis=1, keepdims=True)
    return np.sqrt((p * ((end - mean) ** 2).sum(-1)).sum(axis=1))


def _reference(test: Windows, models: dict[tuple[str, int], Any]):
    """The reference model's key and its spread on every test window."""
    mlps = [key for key in models if key[0].startswith("mlp")]
    if mlps:
        best, spread, fde = None, None, np.inf
        for key in mlps:
            pred, prob = _predict(models[key], test)
            got = float(forecast_metrics(pred, prob, test.future, 6)["min_fde"].mean())
            if got < fde:
                best, spread, fde = key, _spread(pred, prob), got
        return best, spread
    key = max(models, key=lambda k: getattr(models[k], "modes", 1))  # first of the most
    return key, _spread(*_predict(models[key], test))


def _num(v: float, digits: int = 6) -> float | None:
    return None if v != v else round(float(v), digits)


def _xy(points: np.ndarray) -> list[list[float]]:
    """(P, 2) positions as a list of [x, y] rounded to cm."""
    return np.round(points.astype(np.float64), 2).tolist()


def _scene(test: Windows, i: int) -> dict[str, Any]:
    """What window ``i`` holds, in the focal car's frame: valid points only."""
    nb = []
    for j in range(test.neighbours.shape[1]):
        ok = test.neighbours_valid[i, j]
        if ok.any():
            nb.append({"alpha": _num(test.neighbours_alpha[i, j]),
                       "history": _xy(test.neighbours[i, j, ok, :2])})  # fmt: skip
    pieces = [_xy(test.map_polylines[i, m, ok])
              for m, ok in enumerate(test.map_polylines_valid[i]) if ok.sum() >= 2]  # fmt: skip
    boxes = [_xy(test.obstacles[i, o]) for o in np.flatnonzero(test.obstacles_valid[i])]
    return {"history": _xy(test.history[i, test.history_valid[i], :2]),
            "future": _xy(test.future[i]), "neighbours": nb, "map_polylines": pieces,
            "obstacles": boxes}  # fmt: skip


def example_windows(
    test: Windows, fitted: dict[tuple[str, int], Any], n: int = 3, within_m: float = 20.0
) -> list[dict[str, Any]]:
    """``n`` test windows chosen by the module's rule, each as a dict: its index in
    ``test`` (``window``), episode id, step, the episode's yield step and the step's time
    from it [s], level, the focal car's alpha and the nearest other car's, the kind it was
    chosen as, whether it is at a give-way fork and interacting, the reference model and
    its spread [m]; the history, the recorded future, the valid neighbours' histories, map
    pieces and obstacle boxes (positions [m] in the focal car's frame, to the cm); and for
    every fitted model at its first seed (``fitted``: (name, seed) -> model) its K
    forecasts (K x F x 2, to the cm) and probabilities (``forecasts``). Empty without test
    windows or models."""
    models = _first_seeds(fitted)
    if not len(test) or not models or n <= 0:
        return []
    ref, spread = _reference(test, models)
    near = interacting(test, within_m)
    fork = at_fork(test)
    wants = {KINDS[0]: [fork & near, fork], KINDS[1]: [~near & ~fork],
             KINDS[2]: [near & ~fork]}  # fmt: skip
    chosen: list[tuple[int, str]] = []

    def pick(mask: np.ndarray) -> int | None:
        free = mask.copy()
        free[[i for i, _ in chosen]] = False
        fresh = free & ~np.isin(test.episode, [test.episode[i] for i, _ in chosen])
        for cand in (fresh, free):
            if cand.any():
                return int(np.flatnonzero(cand)[np.argmax(spread[cand])])
        return None

    for kind in KINDS:
        for mask in wants[kind]:
            if len(chosen) < n and (i := pick(mask)) is not None:
                chosen.append((i, kind))
                break
    while len(chosen) < n and (i := pick(np.ones(len(test), bool))) is not None:
        chosen.append((i, "largest spread"))
    idx = np.array([i for i, _ in chosen])
    sub = test.take(idx)
    forecasts = []
    for (name, seed), model in models.items():
        pred, prob = model.predict(sub)
        forecasts.append([{"model": name, "seed": seed, "modes": np.round(pred[b], 2).tolist(),
                           "prob": np.round(prob[b], 4).tolist()}
                          for b in range(len(idx))])  # fmt: skip
    out = []
    for b, (i, kind) in enumerate(chosen):
        out.append({
            "window": i, "episode_id": test.episode_ids[test.episode[i]],
            "step": int(test.step[i]), "yield_step": _num(test.yield_step[i]),
            "from_yield_s": _num((test.step[i] - test.yield_step[i]) * test.dt, 3),
            "level": int(test.level[i]), "alpha": _num(test.alpha[i]),
            "other_alpha": _num(test.neighbours_alpha[i, 0]), "chosen_as": kind,
            "fork": bool(fork[i]), "interacting": bool(near[i]),
            "reference": {"model": ref[0], "seed": ref[1]}, "spread_m": _num(spread[i], 3),
            **_scene(test, i), "forecasts": [f[b] for f in forecasts],
        })  # fmt: skip
    return out
