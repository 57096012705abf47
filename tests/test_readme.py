"""The README's shell and Python snippets run as written, in order, on the bundled samples.

Every fenced ``bash`` and ``python`` block of README.md runs (see
``scripts/readme_blocks.py``), except one preceded by ``<!-- not-run: REASON -->`` (the
set-up commands themselves, which would recurse). Shell blocks run one after another in a
fresh folder (``set -euo pipefail``), with this interpreter's ``bin`` folder first on the
PATH, as for a user who activated the venv; the Python blocks then run in the same folder,
so they see what the shell blocks built. A failing snippet is shown with its output.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("readme_blocks", REPO / "scripts" / "readme_blocks.py")
assert _spec is not None and _spec.loader is not None
readme = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(readme)


def test_readme_blocks_are_found_and_the_not_run_marker_is_honoured() -> None:
    sample = ("## Set-up\n<!-- not-run: set-up -->\n```bash\nscripts/demo.sh\n```\n## Use\n```bash\ntsfreq --help\n```\n"
              "```python\nprint(1)\n```\n```text\nnot code\n```\n")
    assert readme.readme_blocks(sample) == [("bash", "tsfreq --help\n", 8, "Use"), ("python", "print(1)\n", 11, "Use")]
    real = readme.readme_blocks((REPO / "README.md").read_text())
    assert {lang for lang, *_ in real} == {"bash", "python"}
    assert not any("scripts/test.sh" in code for _, code, *_ in real)


def test_readme_snippets_run_as_written(tmp_path: Path) -> None:
    blocks = readme.readme_blocks((REPO / "README.md").read_text())
    work = tmp_path / "work"
    work.mkdir()
    shutil.copytree(REPO / "configs", work / "configs", ignore=shutil.ignore_patterns("runs"))
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["MPLBACKEND"] = "Agg"
    ordered = [b for b in blocks if b[0] == "bash"] + [b for b in blocks if b[0] == "python"]
    for language, code, line, _ in ordered:
        command = ["bash", "-c", "set -euo pipefail\n" + code] if language == "bash" else [sys.executable, "-c", code]
        done = subprocess.run(command, cwd=work, env=env, capture_output=True, text=True, timeout=1200)
        assert done.returncode == 0, (
            f"README.md line {line} ({language}) failed with exit {done.returncode}:\n{code}\n"
            f"--- stdout ---\n{done.stdout[-4000:]}\n--- stderr ---\n{done.stderr[-4000:]}"
        )
