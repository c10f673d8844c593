#!/usr/bin/env bash
# Create .venv and install the package with its test tools. The CPU build of torch goes in
# first (pip finds it on this disk); the project's torch range then installs nothing more.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
. .venv/bin/activate
python -m pip install --quiet --upgrade pip
python -c "import torch" 2>/dev/null || python -m pip install --quiet torch==2.13.0
python -m pip install --quiet -e ".[test]"
