"""The layer order (pyproject.toml, [tool.importlinter]) holds, and the check really catches a bad import."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _lint_imports() -> str:
    found = Path(sys.executable).with_name("lint-imports")
    if found.is_file():
        return str(found)
    which = shutil.which("lint-imports")
    if which is None:
        pytest.skip("import-linter (lint-imports) is not installed")
    return which


def _run(cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(cwd)}
    return subprocess.run(
        [_lint_imports(), str(cwd / "pyproject.toml"), "--no-cache"],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=300,
    )


def test_the_layer_contract_is_kept() -> None:
    result = _run(REPO)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "2 kept, 0 broken" in result.stdout


@pytest.mark.parametrize(
    ("module", "bad_import", "message"),
    [
        ("timeline.py", "import tsfreq.adapters", "tsfreq.timeline is not allowed to import tsfreq.adapters"),
        ("adapters/pave.py", "import tsfreq.manifests.builder", "tsfreq.adapters is not allowed to import tsfreq.manifests"),
        ("tfrecord.py", "import tsfreq.training.data.frames", "tsfreq.tfrecord is not allowed to import tsfreq.training"),
        # the training tiers: the data path never imports the harness, the harness never a model family
        ("training/data/samples.py", "import tsfreq.training.harness.loop",
         "tsfreq.training.data is not allowed to import tsfreq.training.harness"),
        ("training/harness/sweep.py", "import tsfreq.training.models.e2edriver",
         "tsfreq.training.harness is not allowed to import tsfreq.training.models"),
        ("training/toy/study.py", "import tsfreq.training.autovla.codebook",
         "tsfreq.training.toy is not allowed to import tsfreq.training.autovla"),
    ],
)
def test_a_deliberately_wrong_import_breaks_the_contract(
    tmp_path: Path, module: str, bad_import: str, message: str
) -> None:
    shutil.copytree(REPO / "tsfreq", tmp_path / "tsfreq", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / "tsfreq" / module
    target.write_text(target.read_text() + f"\n{bad_import}  # deliberately against the layers\n")
    result = _run(tmp_path)
    assert result.returncode != 0
    assert message in result.stdout, result.stdout
