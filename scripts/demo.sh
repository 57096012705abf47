#!/usr/bin/env bash
# The main job on the bundled sample: build the PAVE frequency sweep and verify it.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
out="${1:-manifests-demo}"
.venv/bin/tsfreq build-manifest --dataset pave --hz 2,4,...,20 --out "$out"
.venv/bin/tsfreq verify "$out"
cat <<MSG

Built and verified the PAVE sweep in ./$out.
tsfreq is installed in .venv: run it as .venv/bin/tsfreq, or put it on your PATH with
  source .venv/bin/activate
then, for example:
  tsfreq stats $out
  tsfreq query $out "select model, hz, count(*) as anchors from manifests group by all order by all"
MSG
