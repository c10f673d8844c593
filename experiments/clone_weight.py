"""The conditioned clone alone, fitted with an over-acceleration weight, over the personality
grid on validation maps (level 1).

    python experiments/clone_weight.py --level 1 --weight 10 [--episodes 100]
    python experiments/clone_weight.py --level 1 --rule        # the rule driver it imitates
    python experiments/clone_weight.py --level 1 --weight 10 --seed 1   # another seed
    python experiments/clone_weight.py --spec specs/smoke.yaml --episodes 2   # a quick try

Fits (or loads, from ``--clones``) the level's personality-conditioned clone with the
population's warm start itself (``rl.clone.warm_start``: the spec's samples, passes, DAgger
rounds and step-size schedule ``training.bc_lr_schedule``, with ``training.bc_candidates`` k
the best of k clones; ``--weight`` sets ``training.bc_over_accel_weight``, by default the
spec's, and ``--set`` any other spec field), then drives both cars with it over every (left,
right) pair of the grid on the same validation maps and prints the collision rate of the
pairs with each alpha (its row and column of the 6x6 table), the mean episode success and a
few corners. Test maps are not used. The clones are cached as the population caches them:
``base_seeds.py`` with the same ``--clones`` and settings starts from the same clone.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from pemn_datagen.config import load_spec
from pemn_datagen.rl.clone import warm_start
from pemn_datagen.rl.evaluate import grid_rollouts
from pemn_datagen.rl.ppo import Policy
from pemn_datagen.sim.engine import NarrowRoadEngine
from pemn_datagen.stats import by_alpha

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--spec", default=str(ROOT / "specs" / "level1-6.yaml"))
    ap.add_argument("--level", type=int, default=1)
    ap.add_argument("--weight", type=float, default=None,
                    help="training.bc_over_accel_weight (default: the spec's)")  # fmt: skip
    ap.add_argument("--rule", action="store_true", help="the rule driver instead of a clone")
    ap.add_argument("--episodes", type=int, default=100, help="validation episodes a pair")
    ap.add_argument("--seed", type=int, default=None, help="training.seed (default: the spec's)")
    ap.add_argument("--set", action="append", default=[], metavar="PATH=VALUE",
                    help="a spec override (as pemn-datagen's --set)")  # fmt: skip
    ap.add_argument("--clones", default=str(ROOT / "datasets" / "experiments"),
                    help="where the clones are cached (population/level=L/bc-*)")  # fmt: skip
    args = ap.parse_args()
    over = [] if args.seed is None else [f"training.seed={args.seed}"]
    if args.weight is not None:
        over.append(f"training.bc_over_accel_weight={args.weight}")
    spec = load_spec(args.spec, [*over, *args.set])
    tr = spec.training
    torch.set_num_threads(tr.threads)
    lv = args.level
    driver = "rule"
    if not args.rule:
        eng = NarrowRoadEngine(spec, lv, 1, seed=tr.seed)
        driver = Policy("pemn", eng.obs_dim, eng.num_agents, tr.ppo.hidden, True,
                        tr.ppo.init_log_std)  # fmt: skip
        t0 = time.perf_counter()
        _, chosen = warm_start(spec, lv, driver, Path(args.clones))
        for c in (chosen or {}).get("candidates", []):  # training.bc_candidates
            mark = "kept" if c["clone"] == chosen["chosen"] else "    "
            print(f"clone candidate {c['seed']} {mark}: success {c['success']:.3f}")
        print(f"clone ready in {time.perf_counter() - t0:.0f} s "
              f"({tr.bc_lr_schedule} step size)")  # fmt: skip
    eps = args.episodes
    c, succ = grid_rollouts(spec, lv, driver, eps)[:2]
    who = "rule driver" if args.rule else f"clone, weight {tr.over_accel_weight(lv):g}"
    print(f"level {lv}, {who}, {eps} validation episodes a pair")
    print("collision by alpha: " + " / ".join(f"{v:.3f}" for v in by_alpha(c)))
    print(f"mean episode success {succ.mean():.3f}; collision (0, 0) {c[0, 0]:.2f}, "
          f"(1, 1) {c[-1, -1]:.2f}, (0, 1) {c[0, -1]:.2f}, (1, 0) {c[-1, 0]:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
