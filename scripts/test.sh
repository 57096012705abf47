#!/usr/bin/env bash
# The whole test suite, with its own set-up: venv, package with extras, linters, pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh train,plot,test,vla,scale
if [ -x scripts/install_nuscenes_devkit.sh ]; then
  scripts/install_nuscenes_devkit.sh
fi
.venv/bin/ruff check tsfreq tests benchmarks
.venv/bin/mypy
.venv/bin/python -m pytest -q -m "" "$@"
