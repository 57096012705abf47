"""One error policy at the entry point, and output-side OS errors named everywhere.

A named error is one line and exit 2 (input, options, output) or 1 (a failed check); any
other exception is one line naming the command and "internal error", with the traceback in
a log file, and exit 70; output-side OS errors (EROFS, ENOSPC, ENAMETOOLONG, EISDIR,
ENOTDIR) are named OutputErrors; temporary names never exceed the file system's limit.
"""

from __future__ import annotations

import errno
import os
import subprocess
import sys
from pathlib import Path

import pytest
import typer
from hypothesis import given, settings
from hypothesis import strategies as st

from tsfreq.commands.process import INTERNAL_ERROR_EXIT
from tsfreq.commands.shell import run_guarded
from tsfreq.errors import InputError, VerifyError
from tsfreq.io import atomic_write_bytes, name_max, temp_prefix

REPO = Path(__file__).resolve().parents[1]


def run_script(code: str, tmp_path: Path, *argv: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "TSFREQ_LOG_DIR": str(tmp_path / "logs")}
    return subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, env=env,
                          cwd=tmp_path, timeout=300)


def tsfreq(tmp_path: Path, *argv: str) -> subprocess.CompletedProcess[str]:
    return run_script("import sys\nfrom tsfreq.cli import run\nsys.argv[0] = 'tsfreq'\nrun()\n", tmp_path, *argv)


def test_an_unexpected_exception_is_one_line_a_log_file_and_exit_70(tmp_path: Path) -> None:
    code = ("import sys\nimport tsfreq.manifests.release_bundle as rb\n"
            "def broken(*a, **k):\n    raise KeyError('deep inside')\n"
            "rb.verify_release = broken\nfrom tsfreq.cli import run\nsys.argv[0] = 'tsfreq'\nrun()\n")
    (tmp_path / "out").mkdir()
    result = run_script(code, tmp_path, "verify", str(tmp_path / "out"))
    assert result.returncode == INTERNAL_ERROR_EXIT == 70
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert "tsfreq verify: internal error (KeyError" in lines[0] and "Traceback" not in result.stderr
    logs = list((tmp_path / "logs").glob("tsfreq-internal-error-*.log"))
    assert len(logs) == 1 and str(logs[0]) in lines[0]
    body = logs[0].read_text()
    assert "Traceback (most recent call last)" in body and "deep inside" in body and "broken" in body


def test_an_unexpected_exception_outside_a_command_guard_is_still_one_line(tmp_path: Path) -> None:
    code = ("import sys\nimport tsfreq.commands.shell as shell\n"
            "def broken(*a, **k):\n    raise ZeroDivisionError('in the renderer')\n"
            "shell.emit_json = broken\nimport tsfreq.cli as cli\ncli.emit_json = broken\n"
            "sys.argv[0] = 'tsfreq'\ncli.run()\n")
    result = run_script(code, tmp_path, "contracts", "--json")
    assert result.returncode == 70, result.stderr
    assert "internal error (ZeroDivisionError" in " ".join(result.stderr.split())
    assert "Traceback" not in result.stderr


@pytest.mark.parametrize(("code", "words"), [
    (errno.EROFS, "read-only"), (errno.ENOSPC, "no space left"), (errno.ENAMETOOLONG, "longer than"),
    (errno.EISDIR, "is a folder"), (errno.ENOTDIR, "a file, not a folder"), (errno.EDQUOT, "quota"),
])
def test_output_side_os_errors_are_named_output_errors(code: int, words: str, capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    def work() -> None:
        raise OSError(code, os.strerror(code), "/some/out/file.png")

    with pytest.raises(typer.Exit) as caught:
        run_guarded(work)
    assert caught.value.exit_code == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "/some/out/file.png" in err and words in err


def test_named_errors_keep_their_exit_codes(capsys: pytest.CaptureFixture[str]) -> None:
    for error, status in ((InputError("f.json: field x: expected ..."), 2), (VerifyError("mismatch"), 1)):
        def work(error: Exception = error) -> None:
            raise error

        with pytest.raises(typer.Exit) as caught:
            run_guarded(work)
        assert caught.value.exit_code == status
    assert "Traceback" not in capsys.readouterr().err


def test_other_os_errors_are_internal_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TSFREQ_LOG_DIR", str(tmp_path))

    def work() -> None:
        raise OSError(errno.EIO, "I/O error")

    with pytest.raises(typer.Exit) as caught:
        run_guarded(work)
    assert caught.value.exit_code == 70
    assert "internal error" in capsys.readouterr().err


def test_sample_data_into_a_file_or_a_too_long_name_is_one_named_line(tmp_path: Path) -> None:
    (tmp_path / "a-file").write_text("x")
    for target in (tmp_path / "a-file" / "sub", tmp_path / ("n" * 300)):
        result = tsfreq(tmp_path, "sample-data", "-d", "pave", "--out", str(target))
        assert result.returncode == 2, result.stderr
        assert "error:" in result.stderr and "Traceback" not in result.stderr
        assert "internal error" not in result.stderr
    assert (tmp_path / "a-file").read_text() == "x"


def test_release_to_a_legal_240_character_name_works(tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert tsfreq(tmp_path, "build-manifest", "-d", "pave", "--hz", "10", "-m", "e2edriver", "--out", str(out),
                  "--quiet").returncode == 0
    to = tmp_path / ("r" * 233 + ".tar.gz")
    assert len(to.name) == 240
    result = tsfreq(tmp_path, "release", str(out), "--to", str(to))
    assert result.returncode == 0, result.stderr
    assert to.is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


@settings(max_examples=300, deadline=None)
@given(st.text(min_size=1, max_size=255).filter(lambda s: "/" not in s and "\0" not in s),
       st.sampled_from(["", ".tmp", ".part", "1234567.abcdef12.part"]))
def test_temporary_names_never_exceed_the_limit(name: str, suffix: str) -> None:
    prefix = temp_prefix("/tmp", name, suffix)
    assert len(prefix.encode()) + 8 + len(suffix.encode()) <= name_max("/tmp")
    assert prefix.startswith(".") and "/" not in prefix


def test_a_long_final_name_writes_through_a_short_enough_temporary(tmp_path: Path) -> None:
    name = "é" * 120 + ".json"  # 245 bytes: legal, and the temporary name must still be
    atomic_write_bytes(tmp_path / name, b"{}")
    assert (tmp_path / name).read_bytes() == b"{}"
    assert [p.name for p in tmp_path.iterdir()] == [name]


def test_verify_of_an_unusable_url_is_a_named_storage_error(tmp_path: Path) -> None:
    result = tsfreq(tmp_path, "verify", "dir:///x")
    assert result.returncode == 2, result.stderr
    assert "cannot open the storage" in " ".join(result.stderr.split())


def _can_mount() -> bool:
    import shutil

    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    probe = tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"tsfreq-mount-probe-ep-{os.getpid()}"
    tmp.mkdir(exist_ok=True)
    try:
        ok = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(probe)],
                            capture_output=True).returncode == 0
        if ok:
            subprocess.run(["umount", str(probe)], check=True)
        return ok
    finally:
        probe.rmdir()


@pytest.mark.skipif(not _can_mount(), reason="needs root and tmpfs mounts")
@pytest.mark.parametrize("options", ["size=64k", "ro,size=1m"])
def test_index_and_sample_data_on_a_full_or_read_only_disk_are_one_named_line(tmp_path: Path, options: str) -> None:
    mount = tmp_path / "fs"
    mount.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(mount)], check=True)
    try:
        for argv in (["index", "-d", "pave", "--out", str(mount / "out"), "--quiet"],
                     ["sample-data", "-d", "pave", "--out", str(mount / "sample")]):
            result = tsfreq(tmp_path, *argv)
            assert result.returncode == 2, result.stderr
            text = " ".join(result.stderr.split())
            assert ("no space left" in text or "read-only" in text), text
            assert "Traceback" not in result.stderr and "internal error" not in text
        assert not [p for p in mount.rglob("*") if p.is_file() and not p.name.startswith(".tsfreq")]
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=True)
