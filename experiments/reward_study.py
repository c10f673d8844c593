"""Does the personality reward make styles on its own? The level's PeMN base trained with
the personality prior off (the clone and its teacher personality-blind), against the
default recipe (prior on), each built as a small dataset and measured by ``diversity``.

    python experiments/reward_study.py --levels 3 6 --seeds 0 1 \\
        --arms recipe@4000000 reward@4000000 reward@16000000 [--out datasets/reward-study]

An arm is ``<recipe>@<base agent-steps>``:

- ``recipe``: the default spec's recipe (prior on, anchor 3 to the conditioned rule driver);
- ``reward``: prior off (``training.bc_prior.strength=0``) and no anchor
  (``training.bc_anchor=0``): the personality-blind clone, then PPO under the paper's
  personality reward alone;
- ``reward-anchor``: prior off, the anchor kept (3, now to the personality-blind driver);
- ``reward-decay``: prior off, the anchor to the personality-blind driver falling from 3 to
  0 over the first half of the budget (``training.bc_anchor_decay_agent_steps``), so that
  PPO starts near the safe clone and spends the second half under the reward alone.

Every arm builds ``specs/level1-6.yaml`` for one level and ``training.seed``, with PeMN
only, no pair fine-tune (``training.pair_budget_agent_steps=0``: every pair drives the
base), the rule driver over the grid beside it, 24 train and 8 test episodes a pair and 8
counterfactual scenes, on the same maps for every arm (``generation.seed`` 0). The arms of
one prior share a directory, so a longer budget reuses the clone. ``diversity --json``
and ``grid`` (50 held-out test maps a pair) measure each; this script prints, per arm: the
grid's mean episode success, its collision rate by alpha and trend (``pemn-datagen grid``),
recoverability of alpha from all features and from interaction features alone (chance
1/6), how far a learned car is from a rule-driver car of its alpha (balanced accuracy,
interaction features), and the paired change in giving way when one car's alpha goes from
0 to 1 (counterfactual scenes). Results go to ``<out>/results.json``; a rerun reuses every
finished measurement, named by the resolved spec, the grid's size and the measuring code
(``data.diversity``, ``data.paired``, ``data.record``, ``pipeline.checks``,
``rl.evaluate``): with other measuring code an arm is built again from its cached
population jobs (the generation only) and measured again.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

import pemn_datagen.data.diversity as diversity_measure
import pemn_datagen.data.paired as paired_measure
import pemn_datagen.data.record as record_measure
import pemn_datagen.pipeline.checks as grid_measure
import pemn_datagen.rl.evaluate as grid_rollouts
from pemn_datagen.config import load_spec
from pemn_datagen.io import content_key, sha256_file

ROOT = Path(__file__).resolve().parents[1]
SPEC = ROOT / "specs" / "level1-6.yaml"
COMMON = [
    "training.algorithms=[pemn]",
    "training.pair_budget_agent_steps=0",
    "generation.rule=true",
    "generation.episodes_per_pair={train: 24, val: 0, test: 8}",
    "generation.counterfactual={scenes: 8, split: test}",
    "generation.mcap=none",
]
RECIPES = {
    "recipe": [],
    "reward": ["training.bc_prior.strength=0", "training.bc_anchor=0"],
    "reward-anchor": ["training.bc_prior.strength=0"],
    "reward-decay": ["training.bc_prior.strength=0", "training.bc_anchor_decay_agent_steps={half}"],
}
# the modules of the two measurements (diversity's and grid's), by their sha256 in the key
MEASURING = tuple(m.__file__ for m in (diversity_measure, paired_measure, record_measure,
                                       grid_measure, grid_rollouts))  # fmt: skip
PRIOR = {"recipe": "prior", "reward": "blind", "reward-anchor": "blind", "reward-decay": "blind"}


def build(spec: Path, out: Path, level: int, seed: int, recipe: str, budget: int,
          grid_episodes: int = 50) -> dict:  # fmt: skip
    """Build the arm (or reuse its build) and measure it; returns the diversity report."""
    d = out / f"L{level}-seed{seed}-{PRIOR[recipe]}"
    arm = [x.format(half=budget // 2) for x in RECIPES[recipe]]
    sets = [*COMMON, *arm, f"training.seed={seed}",
            f"training.budget_agent_steps={budget}"]  # fmt: skip
    # the measurement's name holds what it measured: the resolved spec, the grid's size and
    # the measuring code (a measurement of other code is made again, from the cached jobs)
    key = content_key({"spec": load_spec(spec, sets).spec_hash(), "grid": grid_episodes,
                       "code": [sha256_file(m) for m in MEASURING]})  # fmt: skip
    report = out / f"L{level}-seed{seed}-{recipe}@{budget}-{key}.json"
    if report.is_file():
        return json.loads(report.read_text())
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "pemn_datagen.cli", "build", str(spec), "--level", str(level),
           "--out", str(d), "--overwrite", "--jobs", "1", "--workers", "1",
           *[a for s in sets for a in ("--set", s)]]  # fmt: skip
    log = out / f"{report.stem}.log"
    with open(log, "w") as f:
        r = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed: see {log}")
    tmp = report.with_suffix(".tmp")
    cmd = [sys.executable, "-m", "pemn_datagen.cli", "diversity", str(d), "--level", str(level),
           "--json", str(tmp)]  # fmt: skip
    with open(log, "a") as f:
        r = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed: see {log}")
    doc = json.loads(tmp.read_text())
    cmd = [sys.executable, "-m", "pemn_datagen.cli", "grid", str(spec), "--out", str(d),
           "--level", str(level), "--episodes", str(grid_episodes), "--json", str(tmp),
           *[a for s in sets for a in ("--set", s)]]  # fmt: skip
    with open(log, "a") as f:
        r = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed: see {log}")
    doc["grid"] = json.loads(tmp.read_text())["levels"][str(level)]
    doc["seconds"] = _timings(d)
    tmp.write_text(json.dumps(doc))
    os.replace(tmp, report)  # whole or not at all: a killed run measures the arm again
    return doc


def _timings(d: Path) -> dict:
    m = json.loads((d / "manifest.json").read_text())
    return {k: v for k, v in m.get("timings", {}).items() if isinstance(v, (int, float))}


def slope(rates: dict) -> tuple[float, float]:
    """Weighted least-squares slope of the collision rate over alpha, and its SE."""
    a = np.array([float(k) for k in rates])
    p = np.array([r["collision"] for r in rates.values()])
    n = np.array([r["cars"] for r in rates.values()], dtype=float)
    var = np.maximum(p * (1 - p), 1.0 / n) / n  # a floor for rates of 0 or 1
    w = 1.0 / var
    x = np.column_stack([np.ones_like(a), a])
    cov = np.linalg.inv(x.T @ (w[:, None] * x))
    beta = cov @ (x.T @ (w * p))
    return float(beta[1]), float(np.sqrt(cov[1, 1]))


def summary(doc: dict, level: int) -> dict:
    lv = doc["levels"][str(level)]["pemn"]
    rates = lv["rates"]
    cars = sum(r["cars"] for r in rates.values())
    goal = sum(r["goal"] * r["cars"] for r in rates.values()) / cars
    s, se = slope(rates)
    vs = doc.get("learned_vs_rule", {}).get(str(level), {})
    g = doc["grid"]
    out = {
        "success": float(np.mean(g["success"])),
        "grid_collision_by_alpha": g["collision_by_alpha"],
        "grid_slope": g["collision_slope"],
        "grid_slope_se": g["collision_slope_se"],
        "goal": goal,
        "collision_by_alpha": [rates[k]["collision"] for k in rates],
        "slope": s,
        "slope_se": se,
        "recoverability": lv["recoverability"].get("accuracy"),
        "recoverability_interaction": lv["recoverability_interaction"].get("accuracy"),
        "learned_vs_rule_interaction": vs.get("interaction", {}).get("balanced_accuracy"),
        "seconds": doc.get("seconds", {}),
    }
    paired = doc.get("paired", {}).get("levels", {}).get(str(level), {}).get("pemn", {})
    for ch in paired.get("changes", []):
        if ch["from"] == min(float(k) for k in rates) and ch["to"] == max(float(k) for k in rates):
            iv = ch["paired"].get("d_gives_way", {})
            out["d_gives_way_0_to_1"] = iv.get("mean")
            out["d_gives_way_0_to_1_ci"] = [iv.get("lo"), iv.get("hi")]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--spec", type=Path, default=SPEC)
    ap.add_argument("--levels", type=int, nargs="+", default=[3, 6])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--arms", nargs="+", default=["recipe@4000000", "reward@4000000",
                                                  "reward@16000000"])  # fmt: skip
    ap.add_argument("--out", type=Path, default=ROOT / "datasets" / "reward-study")
    ap.add_argument("--parallel", type=int, default=2, help="builds side by side (a core each)")
    ap.add_argument("--grid-episodes", type=int, default=50,
                    help="held-out test maps a pair, for success and the trend")  # fmt: skip
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    arms = []
    for a in args.arms:
        recipe, _, budget = a.partition("@")
        if recipe not in RECIPES or not budget.isdigit():
            raise SystemExit(f"--arms: {a!r} is not <{'|'.join(RECIPES)}>@<agent-steps>")
        arms.append((recipe, int(budget)))
    # one chain of arms per (level, seed, prior): its builds share a directory, one at a time
    chains: dict[tuple, list] = {}
    for lv in args.levels:
        for s in args.seeds:
            for recipe, budget in sorted(arms, key=lambda x: x[1]):
                chains.setdefault((lv, s, PRIOR[recipe]), []).append((recipe, budget))

    def run(key):
        lv, s, _ = key
        return [
            (lv, s, r, b, build(args.spec, args.out, lv, s, r, b, args.grid_episodes))
            for r, b in chains[key]
        ]

    results = []
    with ThreadPoolExecutor(args.parallel) as pool:
        for done in pool.map(run, chains):
            results += done
    order = sorted(results, key=lambda x: (x[0], x[2], x[3], x[1]))  # level, arm, seed
    table = [{"level": lv, "seed": s, "arm": f"{r}@{b}", **summary(doc, lv)}
             for lv, s, r, b, doc in order]  # fmt: skip
    (args.out / "results.json").write_text(json.dumps(table, indent=1))
    print(
        "| level | arm | seed | success | collision by alpha (grid) | slope (SE) | "
        "recov. all | recov. interaction | learned vs rule (interaction) | "
        "paired d gives way 0->1 |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    for r in table:
        print(
            f"| {r['level']} | {r['arm']} | {r['seed']} | {r['success']:.3f} | "
            f"{' / '.join(f'{c:.3f}' for c in r['grid_collision_by_alpha'])} | "
            f"{r['grid_slope']:+.3f} ({r['grid_slope_se']:.3f}) | {fmt(r['recoverability'])} | "
            f"{fmt(r['recoverability_interaction'])} | "
            f"{fmt(r['learned_vs_rule_interaction'])} | {fmt(r.get('d_gives_way_0_to_1'))} "
            f"[{', '.join(fmt(v) for v in r.get('d_gives_way_0_to_1_ci', [None, None]))}] |"
        )


if __name__ == "__main__":
    main()
