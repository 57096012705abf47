"""A command whose optional extra is absent says which extra to install, in one line, exit 2.

The absent import is simulated by a ``None`` entry in ``sys.modules`` (what Python does
for a module that cannot be imported), in a fresh interpreter running the real entry point.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def run_without(modules: list[str], *args: str) -> subprocess.CompletedProcess[str]:
    code = ("import sys\n"
            f"for name in {modules!r}:\n    sys.modules[name] = None\n"
            f"sys.argv = ['tsfreq', *{list(args)!r}]\n"
            "from tsfreq.cli import main\nmain()\n")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=300)


def test_the_cli_starts_and_lists_every_command_without_torch() -> None:
    done = run_without(["torch"], "--help")
    assert done.returncode == 0, done.stderr
    for command in ("build-manifest", "verify", "models", "sweep", "report", "toy", "codebook"):
        assert command in done.stdout


@pytest.mark.parametrize("args", [["models"], ["sweep", "configs/quick.toml"], ["toy", "--quick"]])
def test_a_torch_command_without_torch_names_the_train_extra(args: list[str]) -> None:
    done = run_without(["torch"], *args)
    assert done.returncode == 2, done.stdout + done.stderr
    assert "'train' extra" in done.stderr and "pip install" in done.stderr
    assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1


def test_plot_without_matplotlib_names_the_plot_extra(tmp_path: Path) -> None:
    out = tmp_path / "m"
    built = run_without([], "build-manifest", "--dataset", "pave", "--hz", "2,10", "--model", "e2edriver",
                        "--out", str(out), "--json")
    assert built.returncode == 0, built.stderr
    done = run_without(["matplotlib"], "plot", str(out), "--to", str(tmp_path / "plots"))
    assert done.returncode == 2, done.stdout + done.stderr
    assert "'plot' extra" in done.stderr and "Traceback" not in done.stderr


def test_version_flag() -> None:
    from tsfreq import __version__

    done = run_without([], "--version")
    assert done.returncode == 0 and done.stdout.strip() == __version__
