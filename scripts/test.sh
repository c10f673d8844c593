#!/usr/bin/env bash
# Set up (idempotent) and run lint + the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
bash scripts/install_chromium.sh  # the report test screenshots the page in headless Chromium
. .venv/bin/activate
# two cores: one numba thread pool sized to them, torch single-threaded per process, and
# OpenMP workers that wait passively (the tests import the package, which sets neither)
export NUMBA_NUM_THREADS="${NUMBA_NUM_THREADS:-2}" OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
export OMP_WAIT_POLICY=PASSIVE
ruff check pemn_datagen tests benchmarks experiments examples scripts
ruff format --check pemn_datagen tests benchmarks experiments examples scripts
python -m pytest -q
