"""Constant-velocity forecasts of an Argoverse 2 export, scored per personality.

    pemn-datagen export DATASET --format av2 --out EXPORT
    python examples/av2_baseline.py EXPORT [--split test] [--json PATH]

Each scenario is read with the Argoverse 2 reader (``load_argoverse_scenario_parquet``).
The focal track's velocity at its last observed timestep is extrapolated over the future
timesteps; ADE is the mean displacement from the recorded positions over the future, FDE
the displacement at the last timestep [m]. The export's sidecar (``tracks.parquet``,
joined on scenario and track id) gives the focal car's policy, personality alpha and
whether it gave way (``-``: the episode has no yield); the table has a row for each.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import polars as pl
from av2.datasets.motion_forecasting.scenario_serialization import (
    load_argoverse_scenario_parquet,
)


def constant_velocity_errors(path: Path) -> tuple[str, str, float, float]:
    """(scenario id, focal track id, ADE, FDE) of one scenario file."""
    sc = load_argoverse_scenario_parquet(path)
    (focal,) = [t for t in sc.tracks if t.track_id == sc.focal_track_id]
    states = sorted(focal.object_states, key=lambda s: s.timestep)
    seen = [s for s in states if s.observed]
    future = [s for s in states if not s.observed]
    last = seen[-1]
    dt = (sc.timestamps_ns[1] - sc.timestamps_ns[0]) * 1e-9  # [s]
    k = np.array([s.timestep - last.timestep for s in future], np.float64)
    guess = np.asarray(last.position) + k[:, None] * dt * np.asarray(last.velocity)
    truth = np.array([s.position for s in future])
    err = np.hypot(*(guess - truth).T)
    return sc.scenario_id, sc.focal_track_id, float(err.mean()), float(err[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("export", type=Path, help="an AV2 export (pemn-datagen export --format av2)")
    ap.add_argument("--split", default="test", help="train, val or test [test]")
    ap.add_argument("--json", type=Path, help="also write the table here")
    args = ap.parse_args()
    files = sorted((args.export / args.split).glob("*/scenario_*.parquet"))
    if not files:
        raise SystemExit(f"{args.export / args.split}: no AV2 scenarios")
    rows = []
    for i, p in enumerate(files, 1):
        rows.append(constant_velocity_errors(p))
        if i % 1000 == 0 or i == len(files):  # a line every 1,000 scenarios
            print(f"read {i:,} of {len(files):,} scenarios", file=sys.stderr, flush=True)
    errors = pl.DataFrame(rows, schema=["scenario_id", "track_id", "ade", "fde"], orient="row")
    side = pl.read_parquet(args.export / "tracks.parquet")
    df = errors.join(side, on=["scenario_id", "track_id"], how="left")
    table = (
        df.group_by("policy", "alpha", "yielded")
        .agg(pl.len().alias("scenarios"), pl.col("ade").mean(), pl.col("fde").mean())
        .sort("policy", "alpha", "yielded", nulls_last=True)
    )
    print(f"{len(files)} {args.split} scenarios of {args.export}: constant velocity, focal track")
    print(f"{'policy':<7} {'alpha':>5} {'yielded':>7} {'scenarios':>9} {'ADE m':>6} {'FDE m':>6}")
    for r in table.iter_rows(named=True):
        alpha = "-" if r["alpha"] is None else f"{r['alpha']:.1f}"
        y = "-" if r["yielded"] is None else str(r["yielded"]).lower()
        print(f"{r['policy']:<7} {alpha:>5} {y:>7} {r['scenarios']:>9} {r['ade']:>6.2f} "
              f"{r['fde']:>6.2f}")  # fmt: skip
    print(f"{'all':<7} {'':>5} {'':>7} {len(df):>9} {df['ade'].mean():>6.2f} "
          f"{df['fde'].mean():>6.2f}")  # fmt: skip
    if args.json is not None:
        args.json.write_text(json.dumps(table.to_dicts(), indent=1) + "\n")


if __name__ == "__main__":
    main()
