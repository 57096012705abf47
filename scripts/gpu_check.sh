#!/usr/bin/env bash
# GPU acceptance check (docs/study.md, "GPU readiness"): the four models at their study architectures under
# the study protocol on one CUDA device, determinism, the loader, and torchrun when there are 2+ GPUs.
# At most 8 minutes on one H100-class GPU; nothing is downloaded. One JSON line on stdout.
# Without CUDA it says so and exits 0; --dry-run walks every step on the CPU (tests/test_gpu_check.py).
# Usage: scripts/gpu_check.sh [--dry-run]        (uses $PYTHON, else .venv/bin/python, else python)
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [[ -n "${PYTHON:-}" ]]; then py="$PYTHON"
elif [[ -x "$here/.venv/bin/python" ]]; then py="$here/.venv/bin/python"
else py="python"; fi
export CUBLAS_WORKSPACE_CONFIG="${CUBLAS_WORKSPACE_CONFIG:-:4096:8}"
exec timeout 480 "$py" "$here/scripts/gpu_check.py" "$@"
