"""Throughput and memory of ``TrajectoryWindows`` through a DataLoader, at two dataset sizes.

    python benchmarks/loader.py [--data DIR] [--sizes 1 4] [--seconds 6] [--min-epochs 1]
                                [--workers 2] [--batch 256] [--history 10] [--future 30]
                                [--json PATH]

The base dataset is ``--data`` (a built dataset), else ``specs/smoke.yaml`` with 100 / 10 /
20 episodes per policy pair (train / val / test) built once into ``--work`` (about a minute
on 2 cores). Size x k is the base with every shard copied k times under new episode ids
(``<id>-c<i>``), written with the dataset's own Parquet writer and manifest, so that the
bigger dataset has k times the shards, episodes and windows of real rollouts; x1 is the
base itself.

Each size is measured in a fresh interpreter (as a script of its own, so that the
DataLoader starts its workers the platform's default way: fork on Linux): open the
dataset (sha256 of every file against the manifest, the window index), then
``ds.dataloader(batch, num_workers=workers, persistent_workers=True)`` with its
shard-grouped shuffling sampler, 20 warm-up batches, then batches for ``--seconds`` of
wall time and at least ``--min-epochs`` epochs of the largest size (epochs follow one
another with set_epoch): every size reads the same number of windows and so decodes the
same number of shards, the largest each of its shards once per epoch, and memory compares
like with like (an allocator keeps some freed memory: RSS settles after a few hundred
shard decodes, whatever the dataset's size).
windows/s is windows over wall time; windows/cpu-s is windows over the CPU time of the main
process and its workers together (what the loader costs, whatever else the machine runs).
Peak RSS is each process's VmHWM (main, then the workers summed: forked workers count the
pages they share with the main process too); PSS is the proportional set size of main +
workers at the end (shared pages split between the processes that map them).

The machine's load average is printed with the table: other jobs on the cores lower the
wall-clock rate but not windows/cpu-s.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "specs" / "smoke.yaml"
BASE_OVERRIDES = [
    "generation.episodes_per_pair.train=100",
    "generation.episodes_per_pair.val=10",
    "generation.episodes_per_pair.test=20",
]
FLOOR = 100_000  # windows/s, history 10, future 30, batch 256, 2 workers
WARMUP = 20
RESULT = "RESULT "
TABLES = ("steps", "agents", "episodes", "maps")


# ----------------------------------------------------------------------------- data
def build_base(work: Path) -> Path:
    """The smoke spec with more episodes, built once (no report) into ``work/base``."""
    from pemn_datagen.config import load_spec
    from pemn_datagen.pipeline.build import build

    root = work / "base"
    if not (root / "manifest.json").is_file():
        print(f"building the base dataset into {root} ...", flush=True)
        build(load_spec(SMOKE, BASE_OVERRIDES), root, workers=1, report=False)
    return root


def replicate(base: Path, k: int, work: Path) -> Path:
    """``base`` with every shard copied k times under new episode ids (cached in ``work``)."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from pemn_datagen.data.manifest import write_manifest
    from pemn_datagen.data.tables import write_parquet

    if k == 1:
        return base
    doc = json.loads((base / "manifest.json").read_text())
    root = work / f"{base.name}-x{k}"
    done = root / "manifest.json"
    if done.is_file() and json.loads(done.read_text()).get("extra", {}).get("copies") == k:
        return root
    print(f"writing {root} ({k} copies of every shard) ...", flush=True)
    files = []
    shards = sorted(
        {tuple(e["path"].split("/")[1:]) for e in doc["files"] if e["path"].startswith("steps/")}
    )
    for level_dir, name in shards:
        stem = name[: -len(".parquet")]
        head, chunk = stem.rsplit("-", 1)
        for i in range(k):
            for t in TABLES:
                table = pq.read_table(base / t / level_dir / name)
                ids = pc.binary_join_element_wise(table["episode_id"], f"-c{i}", "")
                table = table.set_column(table.schema.get_field_index("episode_id"),
                                         table.schema.field("episode_id"), ids)  # fmt: skip
                out = root / t / level_dir / f"{head}-{int(chunk) + 1000 * i:03d}.parquet"
                out.parent.mkdir(parents=True, exist_ok=True)
                write_parquet(table, out, durable=False)
                files.append(out)
    counts = {k2: v * k for k2, v in doc["counts"].items() if isinstance(v, int)}
    write_manifest(root, doc["spec"], doc["spec_hash"], files, counts, {},
                   {"copies": k, "base": str(base)})  # fmt: skip
    return root


# ----------------------------------------------------------------------------- measuring
def _proc_status(pid: int) -> dict[str, int]:
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(("VmHWM:", "VmRSS:")):
                key, val = line.split(":")
                out[key] = int(val.split()[0])  # kB
    return out


def _pss_kb(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    out = []
    for tid in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{tid}/children") as f:
            out += [int(c) for c in f.read().split()]
    return out


def _child(root: str, args: dict) -> dict:
    """One size, measured in this (fresh) process."""
    import torch

    torch.set_num_threads(1)
    from pemn_datagen.data.loaders import TrajectoryWindows

    me = os.getpid()
    t0 = time.perf_counter()
    ds = TrajectoryWindows(root, history=args["history"], future=args["future"])
    open_s = time.perf_counter() - t0
    rss_open = _proc_status(me)["VmRSS"]
    loader = ds.dataloader(batch_size=args["batch"], num_workers=args["workers"],
                           persistent_workers=args["workers"] > 0, seed=0)  # fmt: skip
    n = batches = epoch = 0
    t_start = cpu_start = 0.0
    workers: list[int] = []
    done = False
    while not done:
        loader.batch_sampler.set_epoch(epoch)
        for b in loader:
            batches += 1
            if batches == WARMUP:
                workers = _children(me)
                t_start = time.perf_counter()
                cpu_start = time.process_time() + sum(_cpu_s(w) for w in workers)
            elif batches > WARMUP:
                n += b.batch_size
                enough = n >= args["min_epochs"] * len(ds)
                if enough and time.perf_counter() - t_start >= args["seconds"]:
                    done = True
                    break
        epoch += 1
    wall = time.perf_counter() - t_start
    cpu = time.process_time() + sum(_cpu_s(w) for w in workers) - cpu_start
    mem = {w: _proc_status(w) for w in workers}
    res = {
        "episodes": ds.selection.num_episodes,
        "shards": ds.num_shards,
        "windows": len(ds),
        "open_s": open_s,
        "windows_measured": n,
        "epochs": n / max(len(ds), 1),
        "seconds": wall,
        "windows_per_s": n / wall,
        "windows_per_cpu_s": n / cpu if cpu > 0 else None,
        "cpu_per_s": cpu / wall,
        "rss_after_open_mib": rss_open / 1024,
        "peak_rss_main_mib": _proc_status(me)["VmHWM"] / 1024,
        "peak_rss_workers_mib": sum(m["VmHWM"] for m in mem.values()) / 1024,
        "pss_total_mib": (_pss_kb(me) + sum(_pss_kb(w) for w in workers)) / 1024,
        "index_kib": sum(
            a.nbytes for a in (ds._run_shard, ds._run_e, ds._run_a, ds._run_t0, ds._cum)
        )
        / 1024,  # fmt: skip
    }
    res["peak_rss_total_mib"] = res["peak_rss_main_mib"] + res["peak_rss_workers_mib"]
    del loader
    return res


def measure(root: Path, args: dict) -> dict:
    """Run one size in a fresh interpreter (``--child``), started as a user's script would
    be (so that its DataLoader workers start the platform's default way: fork on Linux)."""
    cmd = [sys.executable, __file__, "--child", str(root), json.dumps(args)]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(RESULT)]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"{root}: measuring failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(lines[-1][len(RESULT) :])


# ----------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        print(RESULT + json.dumps(_child(argv[1], json.loads(argv[2]))), flush=True)
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=None, help="base dataset (default: build one)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/pemn-loader-bench"),
                    help="where built and replicated datasets go")  # fmt: skip
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 4], help="copies of the base")
    ap.add_argument("--seconds", type=float, default=6.0, help="timed seconds per size (6)")
    ap.add_argument(
        "--min-epochs", type=float, default=1.0, help="and at least this many epochs (1)"
    )
    ap.add_argument("--workers", type=int, default=2, help="DataLoader workers (2)")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--history", type=int, default=10)
    ap.add_argument("--future", type=int, default=30)
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args(argv)
    if args.workers > 2:
        print("note: more than 2 workers on a 2-core machine only adds contention")
    args.work.mkdir(parents=True, exist_ok=True)
    base = args.data if args.data is not None else build_base(args.work)
    roots = {k: replicate(base, k, args.work) for k in sorted(set(args.sizes))}
    keys = ("seconds", "min_epochs", "workers", "batch", "history", "future")
    cfg = {k: getattr(args, k) for k in keys}
    load0 = os.getloadavg()
    rows = []
    largest = max(roots)
    for k, root in roots.items():
        # the same windows at every size (k copies: k times the windows of x1), so that
        # each decodes as many shards and memory compares like with like
        res = measure(root, cfg | {"min_epochs": args.min_epochs * largest / k})
        rows.append({"size": f"x{k}", "root": str(root), **res})
    load1 = os.getloadavg()

    cols = [
        ("size", "size", "{}"),
        ("episodes", "episodes", "{:,}"),
        ("shards", "shards", "{:,}"),
        ("windows", "windows", "{:,}"),
        ("open_s", "open s", "{:.2f}"),
        ("windows_per_s", "windows/s", "{:,.0f}"),
        ("windows_per_cpu_s", "windows/cpu-s", "{:,.0f}"),
        ("cpu_per_s", "cores used", "{:.2f}"),
        ("peak_rss_main_mib", "peak RSS main MiB", "{:.0f}"),
        ("peak_rss_workers_mib", "peak RSS workers MiB", "{:.0f}"),
        ("pss_total_mib", "PSS total MiB", "{:.0f}"),
        ("index_kib", "index KiB", "{:.0f}"),
    ]
    cells = [[fmt.format(r[key]) for key, _, fmt in cols] for r in rows]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, (_, h, _) in enumerate(cols)]
    print(f"\nTrajectoryWindows through a DataLoader: {args.workers} workers, batch {args.batch}, "
          f"history {args.history}, future {args.future}; {platform.processor() or 'cpu'}, "
          f"{os.cpu_count()} cores, load average {load0[0]:.2f} -> {load1[0]:.2f}")  # fmt: skip
    print("  ".join(h.rjust(w) for (_, h, _), w in zip(cols, widths, strict=True)))
    for c in cells:
        print("  ".join(v.rjust(w) for v, w in zip(c, widths, strict=True)))
    rate = min(r["windows_per_s"] for r in rows)
    grow = rows[-1]["peak_rss_total_mib"] - rows[0]["peak_rss_total_mib"]
    print(f"floor {FLOOR:,} windows/s: {'met' if rate >= FLOOR else 'NOT met'} "
          f"(slowest size {rate:,.0f}); peak RSS x{sorted(roots)[-1]} - x{sorted(roots)[0]}: "
          f"{grow:+.0f} MiB")  # fmt: skip
    if args.json:
        out = {
            "windows_per_s": rate,
            "floor_windows_per_s": FLOOR,
            "config": cfg,
            "load_average": [load0[0], load1[0]],
            "cpu_count": os.cpu_count(),
            "python": sys.version.split()[0],
            "rows": rows,
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
