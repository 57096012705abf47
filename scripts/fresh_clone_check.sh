#!/usr/bin/env bash
# A new user's first steps, as the README gives them, in a fresh clone in a new folder:
# scripts/demo.sh, then the README's "A first hour" commands with the tsfreq it installed.
# Usage: scripts/fresh_clone_check.sh   (clones the committed HEAD of this checkout)
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
git clone --quiet "$here" "$work/tsfreq"
cd "$work/tsfreq"
scripts/demo.sh
mkdir "$work/user" && cd "$work/user"
python3 "$work/tsfreq/scripts/readme_blocks.py" --section "A first hour, on the bundled samples" > first-hour.sh
test -s first-hour.sh
PATH="$work/tsfreq/.venv/bin:$PATH" bash -euo pipefail first-hour.sh
echo "fresh clone: scripts/demo.sh and the README's first-hour commands ran as written"
