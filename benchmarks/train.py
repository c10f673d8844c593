"""End-to-end PPO training throughput on the batched engine, and where the time goes.

    python benchmarks/train.py [--level 1] [--algo pemn] [--seconds 60] [--json PATH]
    python benchmarks/train.py --level 1 --algo pemn --set training.bc_anchor=0   # a variant

Prints one row per algorithm: agent-steps per second (cars that acted; environment +
inference + update) and the share of each part, measured after one warm-up iteration with
the spec's training settings (specs/level1-6.yaml by default). Like the population's jobs, a
spec that warm-starts (training.warm_start: rule_bc) keeps the observation statistics fixed
(here at their initial values: the benchmark does not clone, and normalising costs the same)
and anchors PPO to the starting actor where the spec sets training.bc_anchor for the level;
the policy starts untrained (the population's jobs record their own rate in their curve's
sps column).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import torch

from pemn_datagen.config import load_spec
from pemn_datagen.rl.ppo import Trainer

ROOT = Path(__file__).resolve().parents[1]


def measure(spec, level: int, algo: str, seconds: float) -> dict:
    tr = Trainer(spec, level, algo, alphas=None if algo == "pemn" else (1.0, 1.0), seed=0)
    # as the population runs its jobs: a warm-started job keeps its observation statistics
    tr.update_norm = not frozen_norm(spec)
    if frozen_norm(spec):
        tr.set_anchor()  # training.bc_anchor: a no-op where the level's weight is 0
    tr.train(1)  # warm-up: numba compile, first allocation
    t_env = t_inf = t_upd = 0.0
    steps0 = tr.agent_steps
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for row in tr.train(1):
            t_env += row["time_env"]
            t_inf += row["time_infer"]
            t_upd += row["time_update"]
    wall = time.perf_counter() - t0
    steps = tr.agent_steps - steps0
    parts = t_env + t_inf + t_upd
    return {
        "algo": algo,
        "level": level,
        "num_envs": tr.E,
        "agent_steps": steps,
        "seconds": wall,
        "agent_steps_per_s": steps / wall,
        "share_env": t_env / parts,
        "share_inference": t_inf / parts,
        "share_update": t_upd / parts,
        "share_other": max(0.0, 1 - parts / wall),
    }


def frozen_norm(spec) -> bool:
    return spec.training.warm_start != "none"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--spec", default=str(ROOT / "specs" / "level1-6.yaml"))
    ap.add_argument("--level", type=int, default=1)
    ap.add_argument("--algo", action="append", help="default: pemn and ippo")
    ap.add_argument("--seconds", type=float, default=30.0, help="timed seconds per row")
    ap.add_argument("--json", help="also write the results here")
    ap.add_argument("--set", action="append", default=[], help="spec override FIELD=VALUE")
    args = ap.parse_args()
    spec = load_spec(args.spec, args.set)
    tr = spec.training
    rows = [measure(spec, args.level, a, args.seconds) for a in args.algo or ["pemn", "ippo"]]
    print(
        f"level {args.level}, {tr.num_envs} envs x 2 cars, rollout {tr.ppo.rollout_steps}, "
        f"epochs {tr.ppo.epochs}, minibatch {tr.ppo.minibatch}, hidden {tr.ppo.hidden}, "
        f"observation statistics {'frozen' if frozen_norm(spec) else 'updated'}, "
        f"anchor {tr.anchor_coef(args.level):g}, "
        f"torch threads {torch.get_num_threads()}, {os.cpu_count()} CPUs, {platform.machine()}, "
        f"load average {os.getloadavg()[0]:.2f}"
    )
    print(f"{'algo':6} {'agent-steps/s':>14} {'env':>6} {'infer':>6} {'update':>7} {'other':>6}")
    for r in rows:
        print(
            f"{r['algo']:6} {r['agent_steps_per_s']:14,.0f} {r['share_env']:6.0%} "
            f"{r['share_inference']:6.0%} {r['share_update']:7.0%} {r['share_other']:6.0%}"
        )
    if args.json:
        best = max(rows, key=lambda r: r["agent_steps_per_s"])
        Path(args.json).write_text(
            json.dumps(
                {
                    "agent_steps_per_s": rows[0]["agent_steps_per_s"],
                    "best_agent_steps_per_s": best["agent_steps_per_s"],
                    "rows": rows,
                },
                indent=2,
            )  # fmt: skip
        )


if __name__ == "__main__":
    main()
