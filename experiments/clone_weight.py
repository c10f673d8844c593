"""The conditioned clone alone, fitted with an over-acceleration weight, over the personality
grid on validation maps (level 1).

    python experiments/clone_weight.py --level 1 --weight 10 [--episodes 100]
    python experiments/clone_weight.py --level 1 --rule        # the rule driver it imitates
    python experiments/clone_weight.py --level 1 --weight 10 --seed 1   # another seed

Fits the level's personality-conditioned clone as the population's warm start does (the
spec's samples, passes and DAgger rounds; ``--weight`` is ``training.bc_over_accel_weight``),
then drives both cars with it over every (left, right) pair of the grid on the same
validation maps and prints the collision rate of the pairs with each alpha (its row and
column of the 6x6 table), the mean episode success and a few corners. Test maps are not used.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from pemn_datagen.config import load_spec
from pemn_datagen.rl.evaluate import grid_rollouts
from pemn_datagen.rl.ppo import Policy, behaviour_clone
from pemn_datagen.sim.engine import NarrowRoadEngine
from pemn_datagen.stats import by_alpha

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--spec", default=str(ROOT / "specs" / "level1-6.yaml"))
    ap.add_argument("--level", type=int, default=1)
    ap.add_argument("--weight", type=float, default=1.0)
    ap.add_argument("--rule", action="store_true", help="the rule driver instead of a clone")
    ap.add_argument("--episodes", type=int, default=100, help="validation episodes a pair")
    ap.add_argument("--seed", type=int, default=None, help="training.seed (default: the spec's)")
    args = ap.parse_args()
    spec = load_spec(args.spec, None if args.seed is None else [f"training.seed={args.seed}"])
    tr = spec.training
    torch.set_num_threads(tr.threads)
    driver = "rule"
    if not args.rule:
        torch.manual_seed(tr.seed)
        eng = NarrowRoadEngine(spec, args.level, 1, seed=tr.seed)
        driver = Policy("pemn", eng.obs_dim, eng.num_agents, tr.ppo.hidden, True,
                        tr.ppo.init_log_std)  # fmt: skip
        t0 = time.perf_counter()
        behaviour_clone(
            spec, args.level, driver, tr.clone_samples(True, args.level), tr.bc_epochs,
            seed=tr.seed, num_envs=min(tr.num_envs, 256), rounds=tr.bc_rounds,
            over_accel_weight=args.weight,
        )  # fmt: skip
        print(f"clone fitted in {time.perf_counter() - t0:.0f} s")
    eps = args.episodes
    c, succ = grid_rollouts(spec, args.level, driver, eps)[:2]
    who = "rule driver" if args.rule else f"clone, weight {args.weight:g}"
    print(f"level {args.level}, {who}, {eps} validation episodes a pair")
    print("collision by alpha: " + " / ".join(f"{v:.3f}" for v in by_alpha(c)))
    print(f"mean episode success {succ.mean():.3f}; collision (0, 0) {c[0, 0]:.2f}, "
          f"(1, 1) {c[-1, -1]:.2f}, (0, 1) {c[0, -1]:.2f}, (1, 0) {c[-1, 0]:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
