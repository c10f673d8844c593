#!/usr/bin/env bash
# Set up (idempotent), then the main job: build the dataset of the default spec into
# datasets/level1-6 (train the population, roll it out into Parquet + MCAP shards, write the
# manifest, render datasets/level1-6/report/index.html). Rerunning resumes or is a no-op.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
export NUMBA_NUM_THREADS="${NUMBA_NUM_THREADS:-2}" OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
pemn-datagen build specs/level1-6.yaml
pemn-datagen verify datasets/level1-6
