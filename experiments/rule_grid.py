"""The rule driver with the spec's personality prior over the whole personality grid, on
validation maps, with RuleConfig fields overridden (the study of the oncoming-speed floor).

    python experiments/rule_grid.py --level 1 [--episodes 200] [--set oncoming_min_mps=8]

Prints the collision rate of the pairs with each alpha (its row and column of the 6x6
table), the diagonal, the two most mixed pairs, the mean episode success, deadlock and
timeout rates and the mean episode length. No learning and no test maps.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

from pemn_datagen.config import load_spec
from pemn_datagen.rl.evaluate import grid_rollouts
from pemn_datagen.sim import codes
from pemn_datagen.sim.rule import prior_config
from pemn_datagen.stats import by_alpha

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--spec", default=str(ROOT / "specs" / "level1-6.yaml"))
    ap.add_argument("--level", type=int, default=1)
    ap.add_argument("--episodes", type=int, default=200, help="validation episodes a pair")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a sim.rule.RuleConfig field (a float)")  # fmt: skip
    args = ap.parse_args()
    spec = load_spec(args.spec)
    over = {k: float(v) for k, v in (kv.split("=", 1) for kv in args.set)}
    cfg = dataclasses.replace(prior_config(spec.training.bc_prior, args.level), **over)
    eps = args.episodes
    t0 = time.perf_counter()
    c, succ, status, present, steps = grid_rollouts(spec, args.level, "rule", eps, rule_config=cfg)
    n = len(c)
    succ = succ.mean()
    dead = ((status == codes.DEADLOCK) & present).any(1).mean()
    timeout = ((status == codes.TIMEOUT) & present).any(1).mean()
    print(f"level {args.level}, rule driver {over or '(the spec)'}, {eps} validation episodes "
          f"a pair ({time.perf_counter() - t0:.0f} s)")  # fmt: skip
    print("collision by alpha: " + " / ".join(f"{v:.3f}" for v in by_alpha(c)))
    print("collision (a, a): " + " ".join(f"{c[i, i]:.3f}" for i in range(n)))
    print(
        f"collision (1, 0) {c[-1, 0]:.3f}, (0, 1) {c[0, -1]:.3f}; episode success {succ:.3f}, "
        f"deadlock {dead:.3f}, timeout {timeout:.3f}, mean length {steps.mean():.0f} steps"
    )


if __name__ == "__main__":
    main()
