"""The level's personality-conditioned PeMN base by seed: its clone, then PPO with the
spec's base budget, each scored over the personality grid on validation maps.

    python experiments/base_seeds.py --level 1 --seeds 0 1 2 [--set training.ppo.lr=1e-4]
    python experiments/base_seeds.py --level 1 --clone-set training.bc_samples_conditioned=4000000

Each seed fits (or loads, from ``--clones``) the conditioned clone of the spec with
``training.seed`` = that seed, exactly as the population's warm start does (with
``training.bc_candidates`` k: the best of the clones of seeds k x seed + 0 ... k - 1), then
trains the base as ``pemn-datagen train`` does (observation statistics frozen), with the ``--set``
overrides applied to the PPO stage only: the clone is the same with and without them
(``--clone-set`` overrides apply to both, the clone's fit included). Prints
the collision rate of the pairs with each alpha (its row and column of the 6x6 table) and
the mean episode success, before and after PPO. Test maps are not used.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from pemn_datagen.config import load_spec
from pemn_datagen.rl.clone import warm_start
from pemn_datagen.rl.evaluate import grid_rollouts
from pemn_datagen.rl.ppo import Trainer
from pemn_datagen.sim import codes
from pemn_datagen.stats import alpha_trend, by_alpha

ROOT = Path(__file__).resolve().parents[1]


def grid_scores(spec, level, policy, episodes) -> tuple[list[float], float, str]:
    """(collision by alpha, mean episode success, the trend: slope +- SE and steps up) on
    validation maps (the seed's own)."""
    g = grid_rollouts(spec, level, policy, episodes, spec.training.seed)
    n = len(spec.personality.alphas)
    # each pair's agent collision rate per episode, for the cells' standard errors
    hit = ((g.status == codes.COLLISION) & g.present).sum(1) / np.maximum(g.present.sum(1), 1)
    se = hit.reshape(n, n, episodes).std(2) / np.sqrt(episodes)
    slope, slope_se = alpha_trend(spec.personality.alphas, g.collision, se)
    by = by_alpha(g.collision)
    up = sum(b > a for a, b in zip(by, by[1:], strict=False))
    trend = (
        f"slope {slope:+.3f} +- {slope_se:.3f} ({slope / max(slope_se, 1e-9):.1f} SE), "
        f"{up}/{len(by) - 1} up"
    )
    return by, float(g.success.mean()), trend


def fmt(by_alpha) -> str:
    return " / ".join(f"{v:.3f}" for v in by_alpha)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--spec", default=str(ROOT / "specs" / "level1-6.yaml"))
    ap.add_argument("--level", type=int, default=1)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--set", action="append", default=[], help="PPO-stage override")
    ap.add_argument("--clone-set", action="append", default=[], help="override for both stages")
    ap.add_argument("--episodes", type=int, default=100, help="validation episodes a pair")
    ap.add_argument("--clones", default=str(ROOT / "datasets" / "experiments"),
                    help="where the clones are cached (population/level=L/bc-*)")  # fmt: skip
    ap.add_argument("--no-clone-score", action="store_true")
    args = ap.parse_args()
    lv = args.level
    for seed in args.seeds:
        clone_spec = load_spec(args.spec, [f"training.seed={seed}", *args.clone_set])
        spec = load_spec(args.spec, [f"training.seed={seed}", *args.clone_set, *args.set])
        tr = spec.training
        t0 = time.perf_counter()
        trainer = Trainer(spec, lv, "pemn", alphas=None, seed=seed)
        _, chosen = warm_start(clone_spec, lv, trainer.policy, Path(args.clones))
        for c in (chosen or {}).get("candidates", []):  # training.bc_candidates
            mark = "kept" if c["clone"] == chosen["chosen"] else "    "
            print(
                f"seed {seed} clone candidate {c['seed']} {mark}: collision by alpha "
                f"{fmt(c['collision_by_alpha'])}; success {c['success']:.3f}",
                flush=True,
            )
        trainer.update_norm = False
        trainer.set_anchor()
        t1 = time.perf_counter()
        if not args.no_clone_score:
            by, succ, trend = grid_scores(spec, lv, trainer.policy, args.episodes)
            print(f"seed {seed} clone ({t1 - t0:.0f} s): collision by alpha {fmt(by)}; "
                  f"success {succ:.3f}; {trend}", flush=True)  # fmt: skip
        t2 = time.perf_counter()
        rows = trainer.train(tr.budget_agent_steps)
        t3 = time.perf_counter()
        by, succ, trend = grid_scores(spec, lv, trainer.policy, args.episodes)
        last = rows[-1]
        tail = np.mean([r["collision"] for r in rows[-10:]])
        print(f"seed {seed} base ({t3 - t2:.0f} s, {trainer.agent_steps} steps; training "
              f"collision, last 10 iterations: {tail:.3f}): collision by alpha {fmt(by)}; "
              f"success {succ:.3f}; {trend}; log_std {last['log_std']:.2f}",
              flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
