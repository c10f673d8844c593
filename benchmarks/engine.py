"""Throughput of the batched engine against the highway-env reference, side by side.

    python benchmarks/engine.py [--seconds S] [--json PATH] [--threads N]

Every row is measured in a fresh process (multiprocessing, spawn), one after the other, on the
same scenario: level 1 of ``specs/level1-6.yaml``, 2 cars, the engine's observation, random
actions in [-1, 1] with a forward bias (accel ~ U(-0.2, 1), steer ~ U(-0.15, 0.15)), episodes
reset automatically when they end. Rows:

- highway-env: ``pemn_datagen.envs.highway`` (the reference: highway-env vehicles, obstacles and
  collisions, observation by ``reference.observe``), reset on terminated / truncated;
- engine: ``NarrowRoadEngine`` at 1, 64, 512 and 2048 envs (masked auto-reset on new maps);
- pettingzoo: ``narrow_road_v0.parallel_env`` (one engine env), if that module imports.

agent-steps/s = env steps x 2 cars per second of wall time, after a warm-up (numba compiles
or loads its cache on the first call). Peak RSS is the process's ru_maxrss at the end (the
fresh process makes it per row); "base" is the RSS after the imports, before the env exists.
A first, unrecorded engine run fills numba's on-disk cache so that no row pays for compiling.

The machine's load average is printed with the table: with numba's OpenMP layer and
OMP_WAIT_POLICY unset, a busy core makes small batches much slower at --threads 2 (the
workers spin, then wait for a time slice at every parallel region); the rows' processes
inherit the environment, so ``OMP_WAIT_POLICY=passive python benchmarks/engine.py`` compares.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import resource
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SPEC_PATH = ROOT / "specs" / "level1-6.yaml"
LEVEL = 1
BATCHES = (1, 64, 512, 2048)
BANK = 16  # pre-drawn action batches, cycled (drawing them is not what is measured)


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _actions(num_envs: int, num_agents: int, seed: int = 0):
    import numpy as np

    rng = np.random.default_rng(seed)
    acc = rng.uniform(-0.2, 1.0, (BANK, num_envs, num_agents))
    steer = rng.uniform(-0.15, 0.15, (BANK, num_envs, num_agents))
    return np.stack([acc, steer], axis=-1).astype(np.float32)


def _timed(step, seconds: float) -> tuple[int, float]:
    """Call step(i) until ``seconds`` have passed; returns (calls, elapsed)."""
    n = 0
    t0 = time.perf_counter()
    while True:
        for _ in range(8):
            step(n)
            n += 1
        elapsed = time.perf_counter() - t0
        if elapsed >= seconds:
            return n, elapsed


def _run_highway(seconds: float, threads: int) -> dict:
    from pemn_datagen.config import load_spec
    from pemn_datagen.envs.highway import make_highway_env

    spec = load_spec(SPEC_PATH)
    base = _rss_mib()
    env = make_highway_env(spec, LEVEL, seed=0)
    env.reset(seed=0)
    bank = _actions(1, env.num_agents)
    episodes = [0]

    def step(i):
        _, _, terminated, truncated, _ = env.step(bank[i % BANK, 0])
        if terminated or truncated:
            env.reset()
            episodes[0] += 1

    _timed(step, 1.0)  # warm-up
    episodes[0] = 0
    n, elapsed = _timed(step, seconds)
    return dict(
        envs=1,
        agents=env.num_agents,
        steps=n,
        seconds=elapsed,
        episodes=episodes[0],
        base_rss_mib=base,
    )


def _run_engine(seconds: float, threads: int, num_envs: int) -> dict:
    from pemn_datagen.config import load_spec
    from pemn_datagen.sim.engine import NarrowRoadEngine

    spec = load_spec(SPEC_PATH)
    base = _rss_mib()
    eng = NarrowRoadEngine(spec, LEVEL, num_envs=num_envs, seed=0, threads=threads)
    eng.reset()
    bank = _actions(num_envs, eng.num_agents)
    episodes = [0]

    def step(i):
        out = eng.step(bank[i % BANK])
        episodes[0] += int(out.env_done.sum())

    _timed(step, 1.0)  # warm-up: numba compiles (or loads its cache) on the first calls
    episodes[0] = 0
    n, elapsed = _timed(step, seconds)
    return dict(
        envs=num_envs,
        agents=eng.num_agents,
        steps=n * num_envs,
        seconds=elapsed,
        episodes=episodes[0],
        base_rss_mib=base,
    )


def _run_pettingzoo(seconds: float, threads: int) -> dict:
    from pemn_datagen.envs import narrow_road_v0

    base = _rss_mib()
    env = narrow_road_v0.parallel_env(level=LEVEL, alphas=(0.5, 0.5), spec=str(SPEC_PATH))
    env.reset(seed=0)
    names = list(env.possible_agents)
    bank = _actions(1, len(names))
    episodes = [0]

    def step(i):
        act = bank[i % BANK, 0]
        env.step({n: act[k] for k, n in enumerate(names) if n in env.agents})
        if not env.agents:
            env.reset()
            episodes[0] += 1

    _timed(step, 1.0)
    episodes[0] = 0
    n, elapsed = _timed(step, seconds)
    return dict(
        envs=1, agents=len(names), steps=n, seconds=elapsed, episodes=episodes[0], base_rss_mib=base
    )


def _child(kind: str, num_envs: int, seconds: float, threads: int, queue) -> None:
    try:
        if kind == "highway-env":
            res = _run_highway(seconds, threads)
        elif kind == "engine":
            res = _run_engine(seconds, threads, num_envs)
        else:
            res = _run_pettingzoo(seconds, threads)
        res["peak_rss_mib"] = _rss_mib()
        queue.put(("ok", res))
    except Exception as err:  # reported as a skipped row
        queue.put(("error", f"{type(err).__name__}: {err}\n{traceback.format_exc(limit=3)}"))


def measure(kind: str, num_envs: int, seconds: float, threads: int) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(kind, num_envs, seconds, threads, queue))
    proc.start()
    status, res = queue.get()
    proc.join()
    row = {"config": kind, "envs": num_envs}
    if status != "ok":
        return {**row, "skipped": res.strip().splitlines()[0]}
    row.update(res)
    row["agent_steps_per_s"] = res["steps"] * res["agents"] / res["seconds"]
    return row


def pettingzoo_available() -> str | None:
    """None if ``narrow_road_v0`` imports, else why not."""
    if not (ROOT / "pemn_datagen" / "envs" / "narrow_road_v0.py").is_file():
        return "pemn_datagen/envs/narrow_road_v0.py does not exist"
    try:
        import importlib

        importlib.import_module("pemn_datagen.envs.narrow_road_v0")
    except Exception as err:
        return f"narrow_road_v0 does not import: {type(err).__name__}: {err}"
    return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=8.0, help="timed seconds per row (8)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument(
        "--threads",
        type=int,
        default=None,
        help="numba threads for the engine (default: the spec's engine.threads)",
    )
    args = ap.parse_args(argv)
    if args.threads is None:
        from pemn_datagen.config import load_spec

        args.threads = load_spec(SPEC_PATH).engine.threads
    # the child processes inherit this: numba's pool sized to --threads
    os.environ.setdefault("NUMBA_NUM_THREADS", str(max(args.threads, 1)))

    load = os.getloadavg()[0]
    measure("engine", 1, 0.1, args.threads)  # fills numba's cache; not recorded
    plan = [("highway-env", 1)] + [("engine", e) for e in BATCHES] + [("pettingzoo", 1)]
    rows = []
    for kind, envs in plan:
        if kind == "pettingzoo":
            why = pettingzoo_available()
            if why:
                rows.append({"config": kind, "envs": envs, "skipped": why})
                continue
        print(f"measuring {kind} x{envs} ...", file=sys.stderr, flush=True)
        rows.append(measure(kind, envs, args.seconds, args.threads))

    ref = next((r.get("agent_steps_per_s") for r in rows if r["config"] == "highway-env"), None)
    for r in rows:
        if ref and "agent_steps_per_s" in r:
            r["speedup"] = r["agent_steps_per_s"] / ref
    engine_rates = [
        r["agent_steps_per_s"] for r in rows if r["config"] == "engine" and "agent_steps_per_s" in r
    ]
    best = max(engine_rates) if engine_rates else None

    names = {
        "highway-env": "highway-env (reference)",
        "engine": "engine",
        "pettingzoo": "pettingzoo narrow_road_v0",
    }
    head = (
        f"{'config':<26} {'envs':>5} {'agent-steps/s':>14} {'vs highway':>11} "
        f"{'episodes':>9} {'peak RSS MiB':>13} {'base MiB':>9}"
    )
    print(
        f"level {LEVEL}, 2 cars, {args.seconds:g} s per row, numba threads {args.threads}, "
        f"{os.cpu_count()} CPUs, {platform.processor() or platform.machine()}, load average "
        f"{load:.2f} at start, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        name = names[r["config"]]
        if "skipped" in r:
            print(f"{name:<26} {r['envs']:>5}   skipped: {r['skipped']}")
            continue
        print(
            f"{name:<26} {r['envs']:>5} {r['agent_steps_per_s']:>14,.0f} "
            f"{r.get('speedup', float('nan')):>10.1f}x {r['episodes']:>9} "
            f"{r['peak_rss_mib']:>13.0f} {r['base_rss_mib']:>9.0f}"
        )
    if ref and best:
        print(f"best engine / highway-env: {best / ref:,.0f}x")

    if args.json:
        out = {
            "reference_agent_steps_per_s": ref,
            "best_agent_steps_per_s": best,
            "speedup": (best / ref) if ref and best else None,
            "level": LEVEL,
            "seconds_per_row": args.seconds,
            "threads": args.threads,
            "cpu_count": os.cpu_count(),
            "load_average_at_start": load,
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
            "rows": rows,
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
