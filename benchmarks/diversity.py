"""Speed of the diversity report's per-car features (``car_features``) on a built dataset.

    python benchmarks/diversity.py DATA [--level L ...] [--workers N] [--repeats 1]
                                   [--json PATH]

Times ``pemn_datagen.data.diversity.car_features`` (the steps files of the train and test
splits, one at a time in each of ``--workers`` processes, by default as the report reads
them: their cars' features and the test split's per-step histograms), per level and over
them all, and prints a table: the steps files (each is opened; those of the
labelled cars of the train and test splits are read), their step rows (valid or not, from
the files' metadata), the cars featured, seconds (the best of ``--repeats``) and step rows
per second.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import pyarrow.parquet as pq

from pemn_datagen.data.dataset import Dataset
from pemn_datagen.data.diversity import car_features
from pemn_datagen.layout import level_of_data_folder


def measure(root: Path, levels: list[int] | None, workers: int | None, repeats: int) -> dict:
    """One row of the table: ``car_features`` of ``levels`` (all when None)."""
    best, cars = float("inf"), 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        out, _ = car_features(root, levels=levels, workers=workers)
        best, cars = min(best, time.perf_counter() - t0), len(out)
    files = Dataset(root, schema=False).files("steps", levels)
    rows = sum(pq.ParquetFile(f).metadata.num_rows for f in files)
    return {"levels": levels or "all", "files": len(files), "rows": rows, "cars": cars,
            "seconds": best, "rows_per_s": rows / best}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--level", type=int, nargs="*", default=None)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    steps = Dataset(args.data, schema=False).files("steps", args.level)
    levels = sorted({level_of_data_folder(f.parent.name) for f in steps} - {None})
    runs = [[lv] for lv in levels] + ([args.level or None] if len(levels) > 1 else [])
    rows = [measure(args.data, lv, args.workers, args.repeats) for lv in runs]
    print(f"{'levels':>8} {'files':>6} {'step rows':>11} {'cars':>7} {'seconds':>8} {'rows/s':>10}")
    for r in rows:
        lv = r["levels"] if r["levels"] == "all" else ",".join(map(str, r["levels"]))
        print(f"{lv:>8} {r['files']:>6} {r['rows']:>11,} {r['cars']:>7,} {r['seconds']:>8.2f} "
              f"{r['rows_per_s']:>10,.0f}")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
