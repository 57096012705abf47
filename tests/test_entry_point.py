"""The console script (``tsfreq.cli:run``, also ``python -m tsfreq``) in a fresh interpreter.

It skips the interpreter's teardown and keeps pyarrow from importing pandas (see
``tsfreq.cli.run``): neither may change what a command prints, its exit status, or the
``atexit`` handlers that run.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# records at exit whether pandas was imported; argv[1:] are the command's arguments
HARNESS = (
    "import atexit, os, sys\n"
    "atexit.register(lambda: open(os.environ['TSFREQ_TEST_MARK'], 'w').write(repr('pandas' in sys.modules)))\n"
    "sys.argv = ['tsfreq', *sys.argv[1:]]\n"
    "from tsfreq.cli import run\n"
    "run()\n"
)


def _env(mark: Path) -> dict[str, str]:
    """The child's environment, with Python's own stdout buffering (CI often sets PYTHONUNBUFFERED)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    env["TSFREQ_TEST_MARK"] = str(mark)
    return env


def _run(tmp_path: Path, *args: str) -> tuple[subprocess.CompletedProcess[str], str | None]:
    mark = tmp_path / "atexit.txt"
    done = subprocess.run([sys.executable, "-c", HARNESS, *args], capture_output=True, text=True, cwd=REPO,
                          env=_env(mark), timeout=600)
    return done, mark.read_text() if mark.is_file() else None


def test_a_command_prints_all_its_output_runs_atexit_and_never_imports_pandas(tmp_path: Path) -> None:
    from tsfreq.sample_data import bundled_root

    out = tmp_path / "out"
    done, mark = _run(tmp_path, "index", "--dataset", "nuscenes", "--root", str(bundled_root("nuscenes")),
                      "--out", str(out), "--json")
    assert done.returncode == 0, done.stderr
    record = json.loads(done.stdout)  # the whole JSON document reached the pipe before the fast exit
    assert record["frames"] > 0
    assert (out / "timeline" / "dataset=nuscenes" / "index.json").is_file()
    assert mark is not None, "atexit handlers did not run"
    if importlib.util.find_spec("pandas") is not None:
        assert mark == "False", "pyarrow imported pandas during the command"


def test_a_failing_command_keeps_its_exit_status_and_message(tmp_path: Path) -> None:
    done, mark = _run(tmp_path, "index", "--dataset", "nuscenes", "--root", str(tmp_path / "absent"),
                      "--out", str(tmp_path / "out"))
    assert done.returncode == 2
    assert "dataset root not found" in done.stderr and "Traceback" not in done.stderr
    assert mark is not None


def test_pandas_stays_importable_after_the_check() -> None:
    code = ("import sys\nfrom tsfreq.cli import pyarrow_without_pandas\npyarrow_without_pandas()\n"
            "import numpy, pyarrow\npyarrow.array(numpy.arange(3))\nprint('pandas' in sys.modules)\n"
            "try:\n    import pandas\nexcept ImportError:\n    print('absent')\nelse:\n    print('importable')\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert done.returncode == 0, done.stderr
    imported, state = done.stdout.split()
    assert imported == "False"
    assert state == ("importable" if importlib.util.find_spec("pandas") is not None else "absent")


def test_python_dash_m_and_the_console_script_use_the_fast_entry() -> None:
    assert (REPO / "tsfreq" / "__main__.py").read_text().strip().endswith("run()")
    assert 'tsfreq = "tsfreq.cli:run"' in (REPO / "pyproject.toml").read_text()


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_output_that_cannot_be_written_is_an_error(tmp_path: Path) -> None:
    """`tsfreq ... --json > file` on a full disk must not exit 0 with the output lost."""
    from tsfreq.sample_data import bundled_root

    mark = tmp_path / "atexit.txt"
    with open("/dev/full", "w") as full:
        done = subprocess.run([sys.executable, "-c", HARNESS, "index", "--dataset", "nuscenes", "--root",
                               str(bundled_root("nuscenes")), "--out", str(tmp_path / "out"), "--json"],
                              stdout=full, stderr=subprocess.PIPE, text=True, cwd=REPO, env=_env(mark), timeout=600)
    assert done.returncode != 0
    assert "could not write" in done.stderr


@pytest.mark.parametrize(("code", "status"), [(None, 0), (0, 0), (2, 2), (256 + 3, 3), (-1, 255), ("bad", 1),
                                               (2.5, 1), ([1], 1)])
def test_exit_status_is_pythons(code: object, status: int) -> None:
    from tsfreq.cli import _exit_status

    assert _exit_status(code) == status


def test_pyarrow_takes_pandas_objects_for_plain_sequences_after_the_check() -> None:
    """What hiding pandas from pyarrow changes, pinned (no tsfreq command hands pyarrow pandas objects)."""
    pytest.importorskip("pandas")
    code = ("from tsfreq.cli import pyarrow_without_pandas\npyarrow_without_pandas()\n"
            "import pandas, pyarrow, math\n"
            "a = pyarrow.array(pandas.Series([1.0, float('nan')]))\n"
            "t = pyarrow.Table.from_pandas(pandas.DataFrame({'x': [1, 2]}))\n"
            "print(a.null_count, math.isnan(a[1].as_py()), t.num_rows, len(t.to_pandas()))\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["0", "True", "2", "2"]


def test_the_entry_point_needs_no_click_of_its_own(tmp_path: Path) -> None:
    """typer >= 0.2x vendors click and no longer installs it: tsfreq must not import click itself
    (a fresh set-up had no click and every command failed to start)."""
    code = ("import sys\nsys.modules['click'] = None\nfrom tsfreq.cli import run\n"
            "sys.argv = ['tsfreq', *sys.argv[1:]]\nrun()\n")
    missing = tmp_path / "no-such-out"
    done = subprocess.run([sys.executable, "-c", code, "verify", str(missing)], capture_output=True, text=True,
                          timeout=120, cwd=tmp_path)
    assert done.returncode == 2, done.stdout + done.stderr
    assert "Traceback" not in done.stderr and str(missing) in done.stderr
    help_ = subprocess.run([sys.executable, "-c", code, "--help"], capture_output=True, text=True, timeout=120,
                           cwd=tmp_path)
    assert help_.returncode == 0 and "build-manifest" in help_.stdout, help_.stderr
