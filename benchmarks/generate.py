"""Generation throughput: roll trained population policies out and write both formats
(four Parquet tables + MCAP), as ``pemn-datagen build`` does, with the highway-env reference
stepping the same scenario in the same run.

    python benchmarks/generate.py [--root datasets/level1-6] [--level 1] [--shards 4 16]
                                  [--workers 2] [--json PATH]

Needs a trained population under ``--root`` (``pemn-datagen build`` or ``train`` writes it);
``--rule`` records the rule driver's shards instead (the spec with ``training.algorithms: []``
and ``generation.rule: true``), which needs none.
Each row runs in a fresh process: the first shards of the level's train split (all policy
pairs in plan order, ``generation.episodes_per_pair.train`` episodes each), written to a
temporary directory on the local executor. agent-steps = rows on which a car was driving
(``EpisodeBatch.agent_steps``); wall time covers map sampling, policy inference, the engine,
labels, Parquet and MCAP writing and the process pool. Peak RSS is the largest of the
driver's and of any worker's ru_maxrss (each worker is one process; the pool's total is at
most workers x that). Two shard counts show whether memory grows with the dataset size.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import resource
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))


RULE_ONLY = ["training.algorithms=[]", "generation.rule=true"]


def _generate(root: str, spec_path: str, level: int, n_shards: int, workers: int,
              rule: bool = False) -> dict:  # fmt: skip
    from pemn_datagen.config import load_spec
    from pemn_datagen.pipeline.build import plan_shards, run_local

    spec = load_spec(spec_path, RULE_ONLY if rule else None)
    # both formats, as the docstring says: train shards get MCAP here whatever
    # generation.mcap says (the default spec writes it for test only)
    train = [s for s in plan_shards(spec, [level]) if s.split == "train"][:n_shards]
    shards = [dataclasses.replace(s, mcap=True) for s in train]
    results = []
    with tempfile.TemporaryDirectory(dir=Path(root).parent if not rule else None) as tmp:
        if not rule:
            os.symlink(Path(root).resolve() / "population", Path(tmp) / "population")
        # warm-up outside the clock: numba's cache, torch, the checkpoints
        run_local(spec, Path(tmp), shards[:1], 1, lambda r: None)
        for p in shards[0].files(Path(tmp)).values():
            p.unlink()
        t0 = time.perf_counter()
        run_local(spec, Path(tmp), shards, workers, results.append)
        wall = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in Path(tmp).rglob("*") if p.is_file())
    steps = sum(r.agent_steps for r in results)
    parts: dict[str, float] = {}
    for r in results:
        for k, v in r.seconds.items():
            parts[k] = parts.get(k, 0.0) + v
    rss = max(
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
        resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss,
    )
    return {
        "config": f"generate{' rule' if rule else ''} x{workers}",
        "shards": len(results),
        "episodes": sum(r.episodes for r in results),
        "agent_steps": steps,
        "seconds": wall,
        "agent_steps_per_s": steps / wall,
        "bytes_per_agent_step": size / max(steps, 1),
        "peak_rss_bytes": rss * 1024,
        "parts": parts,
    }


def _highway(seconds: float) -> dict:
    from engine import _run_highway  # the engine benchmark's reference row

    row = _run_highway(seconds, 1)
    return {
        "config": "highway-env step only",
        "agent_steps_per_s": row["steps"] * row["agents"] / row["seconds"],
        "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
    }


def _in_fresh_process(fn, *args) -> dict:
    # not a multiprocessing.Pool: its daemonic workers may not start the build's own pool
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=str(ROOT / "datasets" / "level1-6"))
    ap.add_argument("--spec", default=str(ROOT / "specs" / "level1-6.yaml"))
    ap.add_argument("--level", type=int, default=1)
    ap.add_argument("--shards", type=int, nargs="+", default=[4, 16])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--highway-seconds", type=float, default=10.0)
    ap.add_argument("--json", type=Path)
    ap.add_argument(
        "--rule",
        action="store_true",
        help="the rule driver's shards (its personality grid), no population needed",
    )
    a = ap.parse_args()
    if not a.rule and not (Path(a.root) / "population" / f"level={a.level}").is_dir():
        sys.exit(f"{a.root}: no trained population for level {a.level}; run "
                 f"`pemn-datagen build {a.spec}` (or `train --level {a.level}`) first")  # fmt: skip
    rows = [_in_fresh_process(_highway, a.highway_seconds)]
    for n in a.shards:
        rows.append(_in_fresh_process(_generate, a.root, a.spec, a.level, n, a.workers, a.rule))
    ref = rows[0]["agent_steps_per_s"]
    print(f"level {a.level}, {a.workers} workers, load average {os.getloadavg()[0]:.2f}")
    print(f"{'config':24} {'shards':>6} {'episodes':>8} {'agent-steps':>11} {'agent-steps/s':>13}"
          f" {'vs highway':>10} {'B/agent-step':>12} {'peak RSS MiB':>12}")  # fmt: skip
    for r in rows:
        print(
            f"{r['config']:24} {r.get('shards', ''):>6} {r.get('episodes', ''):>8} "
            f"{r.get('agent_steps', ''):>11} {r['agent_steps_per_s']:>13,.0f} "
            f"{r['agent_steps_per_s'] / ref:>9.1f}x {r.get('bytes_per_agent_step', 0):>12.1f} "
            f"{r['peak_rss_bytes'] / 2**20:>12.0f}"
        )
    for r in rows[1:]:
        tot = sum(r["parts"].values())
        share = "  ".join(f"{k} {v / tot:.0%}" for k, v in r["parts"].items())
        print(f"{r['config']} ({r['shards']} shards), worker time: {share}")
    best = max(rows[1:], key=lambda r: r["agent_steps_per_s"])
    summary = {
        "agent_steps_per_s": best["agent_steps_per_s"],
        "peak_rss_bytes": max(r["peak_rss_bytes"] for r in rows[1:]),
        "reference_agent_steps_per_s": ref,
        "rows": rows,
    }
    if a.json:
        a.json.write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
