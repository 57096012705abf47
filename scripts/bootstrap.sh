#!/usr/bin/env bash
# Create .venv (once) and install tsfreq with the given extras into it.
# Usage: scripts/bootstrap.sh [extras]   e.g. scripts/bootstrap.sh train,test
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
extras="${1:-}"
spec="."
if [ -n "$extras" ]; then spec=".[${extras}]"; fi
# The train extra asks for torch>=2.4; constraints/ci.txt pins the exact CPU build (2.13.0)
# that is already on this machine's install path, so set-up never downloads another torch.
.venv/bin/python -m pip install --quiet --disable-pip-version-check -c constraints/ci.txt -e "$spec"
