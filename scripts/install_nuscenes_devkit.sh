#!/usr/bin/env bash
# Install nuscenes-devkit into the current Python environment for the cross-check test
# and the indexing benchmark (tsfreq itself never imports it).
#
# Why not a plain `pip install nuscenes-devkit`: its release pins numpy<2, which our
# pyarrow refuses. The devkit's table loading works with numpy 2, so we install it with
# --no-deps and add only what `import nuscenes.nuscenes` pulls in, while holding numpy
# at the version already installed.
#
# Idempotent: returns at once when the devkit already imports.
# Usage: scripts/install_nuscenes_devkit.sh            (uses $PYTHON, else .venv/bin/python, else python)
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [[ -n "${PYTHON:-}" ]]; then
    py="$PYTHON"
elif [[ -x "$here/.venv/bin/python" ]]; then
    py="$here/.venv/bin/python"
else
    py="python"
fi

DEVKIT_VERSION="1.2.0"
# The modules that nuscenes.nuscenes imports at load time (checked against devkit 1.2.0):
# matplotlib, scikit-learn (sklearn.metrics), Pillow, pyquaternion, tqdm, cachetools;
# cv2 and numpy are tsfreq dependencies already.
RUNTIME_DEPS=(matplotlib scikit-learn Pillow pyquaternion tqdm cachetools)

if MPLBACKEND=Agg "$py" -c "import nuscenes.nuscenes" >/dev/null 2>&1; then
    echo "nuscenes-devkit already importable ($("$py" -c 'import importlib.metadata as m; print(m.version("nuscenes-devkit"))'))"
    exit 0
fi

constraints="$(mktemp)"
trap 'rm -f "$constraints"' EXIT
"$py" -c 'import numpy; print(f"numpy=={numpy.__version__}")' >"$constraints"

"$py" -m pip install --quiet --disable-pip-version-check -c "$constraints" "${RUNTIME_DEPS[@]}"
"$py" -m pip install --quiet --disable-pip-version-check --no-deps "nuscenes-devkit==${DEVKIT_VERSION}"

MPLBACKEND=Agg "$py" -c "import nuscenes.nuscenes; print('nuscenes-devkit', '${DEVKIT_VERSION}', 'installed')"
