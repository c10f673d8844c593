"""Export speed and size: scenarios per second and bytes per scenario for each format.

    python benchmarks/export.py [--data DIR ...] [--work DIR] [--json PATH]

Without ``--data`` it measures two datasets, built once into ``--work`` (reused when
there): ``smoke`` (``specs/smoke.yaml`` with 50 train episodes per policy pair: briefly
trained policies, short episodes that mostly end in a collision, about 40 s on 2 cores)
and ``rule-L1`` (level 1 of ``specs/level1-6.yaml`` driven by the rule drivers over the
36-pair personality grid, 20 / 2 / 4 episodes per pair: long episodes in which one car
gives way, about 20 s).

Each dataset is exported whole in each format into a fresh directory: AV2 with the
default window (5 s observed + 6 s to predict, back to back), AV2 with a 1 + 2 s window
every 1.5 s, and ScenarioNet (one scenario per episode); then the same export is run
again, which finds every scenario done (the resume column). Wall-clock times: other jobs
on the machine slow them down.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATASETS = {
    "smoke": ("smoke.yaml", ["generation.episodes_per_pair.train=50"], None),
    "rule-L1": (
        "level1-6.yaml",
        [
            "training.algorithms=[]",
            "generation.rule=true",
            "generation.episodes_per_pair.train=20",
            "generation.episodes_per_pair.val=2",
            "generation.episodes_per_pair.test=4",
        ],
        [1],
    ),  # fmt: skip
}


def build(name: str, work: Path) -> Path:
    from pemn_datagen.config import load_spec
    from pemn_datagen.pipeline.build import build as build_dataset

    root = work / name
    if not (root / "manifest.json").is_file():
        spec, overrides, levels = DATASETS[name]
        t0 = time.perf_counter()
        build_dataset(load_spec(ROOT / "specs" / spec, overrides), root, workers=1,
                      report=False, levels=levels)  # fmt: skip
        print(f"built {root} in {time.perf_counter() - t0:.0f} s")
    return root


def measure(root: Path, fmt: str, window, scratch: Path) -> dict:
    from pemn_datagen.export import export_dataset

    out = scratch / f"{root.name}-{fmt}"
    shutil.rmtree(out, ignore_errors=True)
    first = export_dataset(root, fmt, out, window=window)
    again = export_dataset(root, fmt, out, window=window)
    shutil.rmtree(out)
    n = max(first.scenarios, 1)
    return {
        "dataset": root.name,
        "format": fmt
        if window is None
        else f"{fmt} {window.history}+{window.future}/{window.step}",
        "episodes": first.episodes,
        "scenarios": first.scenarios,
        "seconds": first.seconds,
        "scenarios_per_s": first.scenarios / first.seconds,
        "bytes_per_scenario": first.bytes_total / n,
        "bytes_per_episode": first.bytes_total / max(first.episodes, 1),
        "resume_s": again.seconds,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, action="append", help="a built dataset (repeatable)")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "pemn-bench-export")
    ap.add_argument("--json", type=Path, help="also write the rows here")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from pemn_datagen.export import Window

    roots = args.data or [build(name, args.work) for name in DATASETS]
    windows = [("av2", Window()), ("av2", Window(10, 20, 15)), ("scenarionet", None)]
    scratch = Path(tempfile.mkdtemp(prefix="pemn-export-"))
    rows = [measure(r, f, w, scratch) for r in roots for f, w in windows]
    shutil.rmtree(scratch, ignore_errors=True)
    head = (f"{'dataset':<10} {'format':<17} {'episodes':>8} {'scenarios':>9} {'s':>6} "
            f"{'scen/s':>7} {'kB/scen':>8} {'kB/episode':>10} {'resume s':>8}")  # fmt: skip
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['dataset']:<10} {r['format']:<17} {r['episodes']:>8} {r['scenarios']:>9} "
              f"{r['seconds']:>6.1f} {r['scenarios_per_s']:>7.0f} "
              f"{r['bytes_per_scenario'] / 1e3:>8.1f} {r['bytes_per_episode'] / 1e3:>10.1f} "
              f"{r['resume_s']:>8.2f}")  # fmt: skip
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
