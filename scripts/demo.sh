#!/usr/bin/env bash
# The main job on the bundled sample: build the PAVE frequency sweep and verify it.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
out="${1:-manifests-demo}"
.venv/bin/tsfreq build-manifest --dataset pave --hz 2,4,...,20 --out "$out"
.venv/bin/tsfreq verify "$out"
