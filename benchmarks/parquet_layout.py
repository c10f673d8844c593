"""Size and speed of Parquet layouts of the steps table: codec and level, encodings, row groups.

    python benchmarks/parquet_layout.py [--data DIR] [--episodes 200] [--level 1]
                                        [--repeats 5] [--json PATH]

The table is one steps shard: the first train shard of ``--level`` of ``specs/quick.yaml``
(rule drivers, nothing trained) with ``--episodes`` episodes (200: a shard of the default
spec's train split), rolled out once into a temporary directory; or, with ``--data``, the
largest steps file of a built dataset. Each layout (``pemn_datagen.data.tables
.ParquetLayout``) writes it with the dataset's own writer (``write_parquet``) and reads it
back; the times are the best of ``--repeats`` runs on one thread:

- write s: ``write_parquet`` (not durable: no fsync);
- read s: the whole table (``pq.read_table``);
- loader s: what a loader decodes of a shard, the columns of ``TrajectoryWindows``
  (episode_id, step, agent_id, valid and the state features) through a dataset fragment;
- 1/8 s: the same columns of one episode in eight (a filter on episode_id, pushed down to
  the row groups' statistics).

bytes/row is the file's size over its rows (a row is a step of a present car: the valid
agent-steps and the steps before a car enters or after it has left). The first row is the
layout in use (``LAYOUT``), the second the layout before it; every file is checked to read
back equal to the table. The rows marked * reorder the rows by car (episode, agent, step),
which the table's contract (episode, step, agent) does not allow: they show what that
order would save. Results: docs/results.md "Disk".
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
QUICK = ROOT / "specs" / "quick.yaml"


def layouts() -> dict[str, object]:
    from pemn_datagen.data.tables import LAYOUT, ParquetLayout

    base = ParquetLayout()  # zstd 3, dictionary strings, plain floats, 128 Ki rows a group
    out = {"in use": LAYOUT, "zstd-3 (before)": base}
    for lv in (1, 6, 9, 12, 15):
        out[f"zstd-{lv}"] = replace(base, level=lv)
    out["lz4"] = replace(base, compression="lz4", level=None)
    out["snappy"] = replace(base, compression="snappy", level=None)
    out["zstd-3 no dictionary"] = replace(base, dictionary=False)
    out["zstd-3 delta ints"] = replace(base, delta_ints=True)
    out["zstd-3 bss floats"] = bss = replace(base, byte_stream_split=True)
    out["zstd-3 bss + delta"] = replace(base, byte_stream_split=True, delta_ints=True)
    out["zstd-3 bss, no dictionary"] = replace(base, byte_stream_split=True, dictionary=False)
    for lv in (1, 6, 9, 12):
        out[f"zstd-{lv} bss"] = replace(base, level=lv, byte_stream_split=True)
    for rows in (32 * 1024, 512 * 1024, 1024 * 1024):
        out[f"zstd-3 bss, {rows // 1024} Ki rows"] = replace(
            base, byte_stream_split=True, row_group_rows=rows
        )
    for name, layout in [("zstd-3, rows e-a-t *", base), ("zstd-3 bss, rows e-a-t *", bss)]:
        out[name] = layout
    return out


# rows ordered by episode, agent, step: not the table's order (episode, step, agent), shown for
# what a car's trajectory in consecutive rows would save
BY_CAR = ("zstd-3, rows e-a-t *", "zstd-3 bss, rows e-a-t *")


def shard_table(args: argparse.Namespace):
    """The steps table to lay out, and where it came from."""
    import pyarrow.parquet as pq

    if args.data:
        files = sorted(Path(args.data).glob("steps/*/*.parquet"), key=lambda p: p.stat().st_size)
        if not files:
            raise SystemExit(f"{args.data}: no steps/*/*.parquet")
        return pq.read_table(files[-1]), str(files[-1])
    from pemn_datagen.config import load_spec
    from pemn_datagen.pipeline.build import plan_shards, run_shard

    spec = load_spec(QUICK, [f"generation.episodes_per_pair.train={args.episodes}"])
    shard = next(s for s in plan_shards(spec, [args.level]) if s.split == "train")
    with tempfile.TemporaryDirectory() as tmp:
        print(f"rolling out {shard.stem} of quick, level {args.level} ...", flush=True)
        run_shard(spec.model_dump(mode="json"), tmp, shard)
        table = pq.read_table(shard.files(Path(tmp))["steps"])
    return table, f"quick level {args.level} {shard.stem} ({shard.count} episodes)"


def best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def measure(table, layout, path: Path, repeats: int) -> dict:
    import pyarrow.compute as pc
    import pyarrow.dataset as pads
    import pyarrow.parquet as pq

    from pemn_datagen.data.loaders import STATE_FEATURES
    from pemn_datagen.data.tables import write_parquet

    write_s = best(lambda: write_parquet(table, path, durable=False, layout=layout), repeats)
    back = pq.read_table(path)
    if not back.equals(table):
        raise AssertionError(f"{layout}: the file does not read back as the table")
    cols = ["episode_id", "step", "agent_id", "valid", *STATE_FEATURES]
    ids = pc.unique(table["episode_id"])
    some = ids[: max(1, len(ids) // 8)]
    pred = pc.field("episode_id").isin(some)

    def loader(predicate=None):
        frag = pads.dataset(path, format="parquet", partitioning=None)
        return frag.to_table(columns=cols, filter=predicate, use_threads=False)

    return {
        "bytes": path.stat().st_size,
        "write_s": write_s,
        "read_s": best(lambda: pq.read_table(path, use_threads=False), repeats),
        "loader_s": best(loader, repeats),
        "eighth_s": best(lambda: loader(pred), repeats),
        "row_groups": pq.ParquetFile(path).metadata.num_row_groups,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="a built dataset: lay out its largest steps file")
    ap.add_argument("--episodes", type=int, default=200, help="episodes of the rolled-out shard")
    ap.add_argument("--level", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", help="also write the rows here")
    args = ap.parse_args(argv)
    table, source = shard_table(args)
    n = table.num_rows
    print(f"{source}: {n:,} rows, {table.nbytes / n:.1f} bytes a row in memory")
    head = (f"{'layout':<26} {'bytes/row':>9} {'MiB':>7} {'groups':>6} "
            f"{'write s':>8} {'read s':>7} {'loader s':>8} {'1/8 s':>7}")  # fmt: skip
    print(head)
    print("-" * len(head))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        by_car = table.sort_by([("episode_id", "ascending"), ("agent_id", "ascending"),
                                ("step", "ascending")])  # fmt: skip
        for name, layout in layouts().items():
            rows_of = by_car if name in BY_CAR else table
            r = measure(rows_of, layout, Path(tmp) / "steps.parquet", args.repeats)
            rows.append({"layout": name, **asdict(layout), **r, "rows": n})
            print(
                f"{name:<26} {r['bytes'] / n:>9.2f} {r['bytes'] / 2**20:>7.2f} "
                f"{r['row_groups']:>6} {r['write_s']:>8.3f} {r['read_s']:>7.3f} "
                f"{r['loader_s']:>8.3f} {r['eighth_s']:>7.3f}",
                flush=True,
            )
    print("* rows ordered episode, agent, step: not the steps table's order (episode, step, "
          "agent); for scale only")  # fmt: skip
    if args.json:
        Path(args.json).write_text(json.dumps({"source": source, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
