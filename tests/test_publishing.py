"""Publishing into a manifest folder: nothing lost, nothing half-done, one writer at a time.

Builds of the bundled PAVE sample (one contract, one frequency: a train and a val
partition), crashed by SIGKILL at every publishing step in a subprocess, run beside a
held lock, into a full or read-only file system, and merged with earlier builds.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from tsfreq.errors import OptionError
from tsfreq.manifests.builder import BuildOptions, build_manifests, list_partitions
from tsfreq.manifests.publish import FAULT_ENV, JOURNAL_NAME, LOCK_NAME, acquire_lock
from tsfreq.manifests.release_bundle import verify_release

REPO = Path(__file__).resolve().parents[1]


def build(out: Path, models: list[str] | None = None, hz: list[float] | None = None, **kw: object) -> object:
    options = BuildOptions("pave", hz or [10.0], out, models=models or ["e2edriver"], **kw)  # type: ignore[arg-type]
    return build_manifests(options)


def cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    full_env = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "tsfreq", *args], capture_output=True, text=True, env=full_env, cwd=REPO,
        timeout=300,
    )


def leftovers(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir() if p.name.startswith(".tsfreq") or p.name.endswith(".tmp"))


def snapshot(out: Path) -> dict[str, bytes]:
    """Every published file's bytes (the lock and hidden folders excluded)."""
    return {
        p.relative_to(out).as_posix(): p.read_bytes()
        for p in sorted(out.rglob("*"))
        if p.is_file() and not any(part.startswith(".") for part in p.relative_to(out).parts)
    }


@pytest.fixture(scope="module")
def first_build(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("first") / "m"
    build(out)
    return out


def copy_of(first_build: Path, tmp_path: Path) -> Path:
    out = tmp_path / "m"
    shutil.copytree(first_build, out)
    return out


# ---------------------------------------------------------------------------- merging


def test_a_second_model_into_the_same_out_keeps_the_first(first_build: Path, tmp_path: Path) -> None:
    out = copy_of(first_build, tmp_path)
    before = set(list_partitions(out))
    build(out, models=["autovla"])
    after = set(list_partitions(out))
    assert before < after
    assert {r for r in after - before} == {
        "dataset=pave/model=autovla/split=train/hz=10", "dataset=pave/model=autovla/split=val/hz=10"}
    assert verify_release(out).ok
    release = json.loads((out / "release.json").read_text())
    assert sorted(p["path"] for p in release["partitions"]) == sorted(after)


def test_a_second_frequency_keeps_the_first_and_other_datasets(first_build: Path, tmp_path: Path) -> None:
    out = copy_of(first_build, tmp_path)
    build(out, hz=[5.0], val_hz=10.0)  # same val set: kept and rebuilt identically
    build_manifests(BuildOptions("nuscenes", [2.0], out, models=["e2edriver"]))
    parts = list_partitions(out)
    assert "dataset=pave/model=e2edriver/split=train/hz=10" in parts
    assert "dataset=pave/model=e2edriver/split=train/hz=5" in parts
    assert any(p.startswith("dataset=nuscenes/") for p in parts)
    assert verify_release(out).ok


def test_a_different_val_frequency_is_refused_without_clean(first_build: Path, tmp_path: Path) -> None:
    out = copy_of(first_build, tmp_path)
    before = snapshot(out)
    with pytest.raises(OptionError) as info:
        build(out, hz=[20.0])  # val would move from 10 Hz to 20 Hz
    message = str(info.value)
    assert "dataset=pave/model=e2edriver/split=val/hz=10" in message
    assert "dataset=pave/model=e2edriver/split=train/hz=10" in message  # the train set built against it
    assert "--val-hz 10" in message and "--clean" in message
    assert snapshot(out) == before and leftovers(out) == []


def test_clean_replaces_the_val_set_and_removes_what_it_did_not_build(first_build: Path, tmp_path: Path) -> None:
    out = copy_of(first_build, tmp_path)
    build(out, models=["autovla"])
    report = build(out, hz=[20.0], clean=True)
    assert set(list_partitions(out)) == {
        "dataset=pave/model=e2edriver/split=train/hz=20", "dataset=pave/model=e2edriver/split=val/hz=20"}
    removed = [n for n in report.notes if n.startswith("removed dataset=")]  # type: ignore[attr-defined]
    assert len(removed) == 4 and all("--clean" in n for n in removed)
    assert not (out / "dataset=pave/model=autovla").exists()  # emptied folders go too
    assert verify_release(out).ok


# ---------------------------------------------------------------------------- crashes


def publish_steps() -> list[str]:
    """Every fault point of a rebuild of the first build: staged, each rename, before the commit.

    The rebuild replaces four items (timeline, two partitions, release.json): four
    renames aside, four renames in.
    """
    return ["stage", *(f"rename:{i}" for i in range(1, 9)), "commit"]


@pytest.mark.parametrize("step", publish_steps())
def test_a_build_killed_at_any_publishing_step_leaves_the_previous_build(
    first_build: Path, tmp_path: Path, step: str
) -> None:
    out = copy_of(first_build, tmp_path)
    before = snapshot(out)
    crashed = cli("build-manifest", "-d", "pave", "--model", "e2edriver", "--hz", "10", "--phase", "0.01",
                  "--out", str(out), env={FAULT_ENV: step})
    assert crashed.returncode == -9, crashed.stderr  # SIGKILL: no cleanup ran
    assert leftovers(out), "a killed build leaves its lock and staging behind"
    report = verify_release(out)  # recovers the folder first, then verifies
    assert report.ok, report.failures
    assert snapshot(out) == before  # exactly the previous build, byte for byte
    if step != "stage":
        assert any("recovered" in n for n in report.notes)
    again = build(out, hz=[10.0], phase_s=0.01)  # the next run cleans up what is left and publishes
    assert not leftovers(out)
    if step == "stage":  # no journal: verify left the folder alone, the next build cleans up
        notes = again.notes  # type: ignore[attr-defined]
        assert any("stale lock" in n for n in notes) and any("removed .tsfreq-staging-" in n for n in notes)
    assert verify_release(out).ok
    assert snapshot(out) != before  # the new build (another phase) is in


def test_recovery_happens_at_the_next_build_too(first_build: Path, tmp_path: Path) -> None:
    out = copy_of(first_build, tmp_path)
    crashed = cli("build-manifest", "-d", "pave", "--model", "autovla", "--hz", "10", "--out", str(out),
                  env={FAULT_ENV: "rename:6"})
    assert crashed.returncode == -9
    assert (out / JOURNAL_NAME).is_file()
    report = build(out, models=["autovla"])
    notes = report.notes  # type: ignore[attr-defined]
    assert any(n.startswith("took over a stale lock") for n in notes)
    assert any(n.startswith("recovered") for n in notes)
    assert not leftovers(out) and verify_release(out).ok
    assert "dataset=pave/model=e2edriver/split=train/hz=10" in list_partitions(out)


# ---------------------------------------------------------------------------- the lock


def test_a_concurrent_build_fails_fast_naming_the_holder(first_build: Path, tmp_path: Path) -> None:
    out = copy_of(first_build, tmp_path)
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import sys, time; from pathlib import Path; from tsfreq.manifests.publish import acquire_lock; "
         "acquire_lock(Path(sys.argv[1]), 'build-manifest'); print('held', flush=True); time.sleep(120)", str(out)],
        stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        before = snapshot(out)
        result = cli("build-manifest", "-d", "pave", "--model", "e2edriver", "--hz", "10", "--out", str(out))
        assert result.returncode == 2
        line = " ".join(result.stderr.split())
        assert f"pid {holder.pid}" in line and socket.gethostname() in line and "being written" in line
        assert "Traceback" not in result.stderr
        assert snapshot(out) == before
    finally:
        holder.kill()
        holder.wait()


def test_a_stale_lock_of_a_dead_process_is_taken_over(first_build: Path, tmp_path: Path) -> None:
    out = copy_of(first_build, tmp_path)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / LOCK_NAME).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(),
                                             "started": "2026-01-01T00:00:00+00:00", "token": "x"}))
    report = build(out, models=["autovla"])
    assert any(f"pid {dead.pid}" in n and "no longer running" in n for n in report.notes)  # type: ignore[attr-defined]
    assert not (out / LOCK_NAME).exists()


def test_the_lock_is_released_after_a_failed_build(tmp_path: Path) -> None:
    with pytest.raises(OptionError):
        build(tmp_path / "m", hz=[1000.0])  # above the native rate
    lock = acquire_lock(tmp_path / "m")
    lock.release()


# ---------------------------------------------------------------------------- file systems


def test_out_that_is_a_file_is_a_one_line_error(tmp_path: Path) -> None:
    target = tmp_path / "m"
    target.write_text("not a folder")
    result = cli("build-manifest", "-d", "pave", "--model", "e2edriver", "--hz", "10", "--out", str(target))
    assert result.returncode == 2
    assert "is a file, not a folder" in result.stderr and "Traceback" not in result.stderr
    assert target.read_text() == "not a folder"


def _can_mount() -> bool:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    probe = Path(os.environ.get("TMPDIR", "/tmp")) / f"tsfreq-mount-probe-{os.getpid()}"
    probe.mkdir(exist_ok=True)
    try:
        ok = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(probe)],
                            capture_output=True).returncode == 0
        if ok:
            subprocess.run(["umount", str(probe)], check=True)
        return ok
    finally:
        probe.rmdir()


needs_mount = pytest.mark.skipif(not _can_mount(), reason="needs root and tmpfs mounts (run as root in a VM/CI)")


@pytest.fixture
def small_fs(first_build: Path, tmp_path: Path) -> object:
    """A tmpfs just larger than the first build, holding a copy of it."""
    mount = tmp_path / "fs"
    mount.mkdir()
    size_kib = sum(p.stat().st_size for p in first_build.rglob("*") if p.is_file()) // 1024 + 1024
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kib}k", "tmpfs", str(mount)], check=True)
    try:
        shutil.copytree(first_build, mount / "m")
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=True)


@needs_mount
def test_disk_full_is_a_one_line_error_and_keeps_the_previous_build(small_fs: Path) -> None:
    out = small_fs / "m"
    before = snapshot(out)
    result = cli("build-manifest", "-d", "pave", "--hz", "10,20", "--val-hz", "10", "--out", str(out))
    assert result.returncode == 2, result.stderr
    line = " ".join(result.stderr.split())
    assert "no space left on the device" in line and "Traceback" not in result.stderr
    assert snapshot(out) == before and not leftovers(out)
    assert verify_release(out).ok


@needs_mount
def test_a_read_only_out_is_a_one_line_error_and_still_verifies(small_fs: Path) -> None:
    out = small_fs / "m"
    before = snapshot(out)
    subprocess.run(["mount", "-o", "remount,ro", str(small_fs)], check=True)
    result = cli("build-manifest", "-d", "pave", "--model", "autovla", "--hz", "10", "--out", str(out))
    assert result.returncode == 2
    assert "read-only" in result.stderr and "Traceback" not in result.stderr
    assert snapshot(out) == before
    assert verify_release(out).ok  # verify writes nothing unless a publish was interrupted


DROP_DAC = ["setpriv", "--inh-caps=-dac_override,-dac_read_search", "--bounding-set=-dac_override,-dac_read_search",
            "--"]


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("setpriv") is None,
                    reason="needs root and setpriv (a root build without CAP_DAC_OVERRIDE meets real permissions)")
def test_permission_denied_is_a_one_line_error(first_build: Path, tmp_path: Path) -> None:
    out = copy_of(first_build, tmp_path)
    for path in [out, *out.rglob("*")]:
        os.chown(path, 65534, 65534)  # owned by someone else, 0755: not writable without DAC override
    before = snapshot(out)
    result = subprocess.run(
        [*DROP_DAC, sys.executable, "-m", "tsfreq", "build-manifest", "-d", "pave", "--model", "autovla", "--hz",
         "10", "--out", str(out)], capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)},
        cwd=REPO, timeout=300,
    )
    assert result.returncode == 2, result.stderr
    assert "permission denied" in result.stderr and "Traceback" not in result.stderr
    assert snapshot(out) == before


def test_outputs_get_the_umask_modes(tmp_path: Path) -> None:
    old = os.umask(0o027)
    try:
        out = tmp_path / "m"
        build(out)
    finally:
        os.umask(old)
    for path in [out, *out.rglob("*")]:
        mode = stat.S_IMODE(path.stat().st_mode)
        assert mode == (0o750 if path.is_dir() else 0o640), (path, oct(mode))


def test_partitions_from_other_inputs_are_refused_without_clean(first_build: Path, tmp_path: Path) -> None:
    out = copy_of(first_build, tmp_path)
    options = BuildOptions("pave", [10.0], out, models=["autovla"])
    options.index.val_fraction = 0.5  # another split assignment: another timeline
    with pytest.raises(OptionError, match="was built from other inputs"):
        build_manifests(options)
    options.clean = True
    build_manifests(options)
    assert all("/model=autovla/" in p for p in list_partitions(out)) and verify_release(out).ok


def test_strict_on_the_command_line_exits_2_and_publishes_nothing(first_build: Path, tmp_path: Path) -> None:
    out = copy_of(first_build, tmp_path)
    contracts = tmp_path / "long.toml"
    contracts.write_text('[long]\nextends = "e2edriver"\nfuture_steps = 400\n')
    before = snapshot(out)
    args = ("build-manifest", "-d", "pave", "--model", "long", "--hz", "10", "--contracts", str(contracts),
            "--out", str(out))
    loud = cli(*args)
    assert loud.returncode == 0 and "warning:" in loud.stderr and "kept no anchor" in " ".join(loud.stderr.split())
    shutil.rmtree(out)
    shutil.copytree(first_build, out)
    strict = cli(*args, "--strict")
    assert strict.returncode == 2 and "--strict" in strict.stderr and "Traceback" not in strict.stderr
    assert snapshot(out) == before and not leftovers(out)
