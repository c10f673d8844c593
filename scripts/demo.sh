#!/usr/bin/env bash
# Set up, then the main job on the default spec. Until `build` exists this validates
# specs/level1-6.yaml, draws one map per level and runs a short rule-driver rollout demo.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
export NUMBA_NUM_THREADS="${NUMBA_NUM_THREADS:-2}" OMP_NUM_THREADS=1
pemn-datagen validate specs/level1-6.yaml
pemn-datagen maps specs/level1-6.yaml --out datasets/maps.png
pemn-datagen demo specs/level1-6.yaml --maps 100
