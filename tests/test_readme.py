"""The README's shell and Python snippets run as written, in order, on the bundled samples.

Every fenced ``bash`` and ``python`` block of README.md runs, except one preceded by an
``<!-- not-run: REASON -->`` line (the set-up commands themselves, which would recurse).
Shell blocks run one after another in a fresh folder (``set -euo pipefail``), with this
interpreter's ``bin`` folder first on the PATH, as a user who activated the venv has it; the
Python blocks then run in the same folder, so they see what the shell blocks built. A
snippet that fails prints its own text and output.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FENCE = re.compile(r"^```(\w+)\s*$")
SKIP = re.compile(r"^<!--\s*not-run:.*-->\s*$")


def readme_blocks(text: str) -> list[tuple[str, str, int]]:
    """(language, code, first line number) of each runnable fenced block, in order."""
    blocks: list[tuple[str, str, int]] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        match = FENCE.match(lines[i])
        if not match:
            i += 1
            continue
        language, start = match.group(1), i + 1
        end = start
        while end < len(lines) and lines[end].strip() != "```":
            end += 1
        previous = next((lines[j] for j in range(i - 1, -1, -1) if lines[j].strip()), "")
        if language in ("bash", "python") and not SKIP.match(previous.strip()):
            blocks.append((language, "\n".join(lines[start:end]) + "\n", start + 1))
        i = end + 1
    return blocks


def test_readme_blocks_are_found() -> None:
    """The parser sees the README's snippets and honours the not-run marker."""
    sample = "text\n<!-- not-run: set-up -->\n```bash\nscripts/demo.sh\n```\n```bash\ntsfreq --help\n```\n" \
             "```python\nprint(1)\n```\n```text\nnot code\n```\n"
    assert readme_blocks(sample) == [("bash", "tsfreq --help\n", 7), ("python", "print(1)\n", 10)]
    real = readme_blocks((REPO / "README.md").read_text())
    assert any(lang == "python" for lang, _, _ in real) and any(lang == "bash" for lang, _, _ in real)


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_readme_snippets_run_as_written(tmp_path: Path) -> None:
    blocks = readme_blocks((REPO / "README.md").read_text())
    work = tmp_path / "work"
    work.mkdir()
    shutil.copytree(REPO / "configs", work / "configs", ignore=shutil.ignore_patterns("runs"))
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.setdefault("MPLBACKEND", "Agg")
    env["COLUMNS"] = "100"
    ordered = [b for b in blocks if b[0] == "bash"] + [b for b in blocks if b[0] == "python"]
    for language, code, line in ordered:
        if language == "bash":
            command = ["bash", "-c", "set -euo pipefail\n" + code]
        else:
            command = [sys.executable, "-c", code]
        done = subprocess.run(command, cwd=work, env=env, capture_output=True, text=True, timeout=900)
        assert done.returncode == 0, (
            f"README.md line {line} ({language}) failed with exit {done.returncode}:\n{code}\n"
            f"--- stdout ---\n{done.stdout[-4000:]}\n--- stderr ---\n{done.stderr[-4000:]}"
        )
