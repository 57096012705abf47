"""``--executor ray`` gives the local executor's bytes, fails cleanly, and is an optional extra.

One local Ray with two CPUs serves the whole module (start-up costs seconds); chunks are
kept small (``chunk_frames``) so every sample is built from several Ray tasks.
"""

from __future__ import annotations

import hashlib
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from tsfreq.cli import app
from tsfreq.errors import ExecutorError, InputError, OptionError, OutputError
from tsfreq.executors import FAULT_MARK_ENV, FAULT_TASK_ENV, IN_FLIGHT_PER_CPU, ExecutorSpec, open_executor

runner = CliRunner()
CHUNK_FRAMES = 100  # one or two scenes per chunk: 3 to 5 chunks per sample
SAMPLES = ("pave", "nuscenes", "waymo")


@pytest.fixture(scope="module")
def ray_local() -> Iterator[Any]:
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="warning")
    try:
        yield ray
    finally:
        ray.shutdown()


def digests(out: Path) -> dict[str, str]:
    """sha256 of every file under ``out`` (the lock file excluded: it exists only while a build runs)."""
    return {p.relative_to(out).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(out.rglob("*")) if p.is_file() and not p.name.startswith(".tsfreq.lock")}


def leftovers(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir() if p.name.startswith(".tsfreq") or p.name.endswith(".tmp"))


def build(dataset: str, out: Path, executor: str) -> Any:
    from tsfreq.manifests.builder import BuildOptions, build_manifests
    from tsfreq.sample_data import bundled_root

    options = BuildOptions(dataset, [2.0, 5.0], out, root=bundled_root(dataset), chunk_frames=CHUNK_FRAMES,
                           executor=ExecutorSpec(executor))
    return build_manifests(options)


def cli(*args: str) -> Any:
    return runner.invoke(app, list(args), catch_exceptions=False)


@pytest.mark.parametrize("dataset", SAMPLES)
def test_ray_builds_every_sample_byte_identical_to_local(ray_local: Any, dataset: str, tmp_path: Path) -> None:
    from tsfreq.adapters import index_dataset
    from tsfreq.manifests.builder import scene_chunks
    from tsfreq.sample_data import bundled_root

    chunks = scene_chunks(index_dataset(dataset, bundled_root(dataset)).timeline, CHUNK_FRAMES)
    assert len(chunks) >= 3, "the sample must be built from several chunks (Ray tasks)"
    local = build(dataset, tmp_path / "local", "local")
    remote = build(dataset, tmp_path / "ray", "ray")
    assert digests(tmp_path / "local") == digests(tmp_path / "ray")
    assert [p.content_hash for p in local.partitions] == [p.content_hash for p in remote.partitions]
    assert sum(p.rows for p in remote.partitions) > 0


def test_cli_index_and_reusing_build_with_ray_equal_local(ray_local: Any, tmp_path: Path) -> None:
    """WOD-E2E index (one task per shard), then a build from the stored timeline (poses read per chunk)."""
    for executor in ("local", "ray"):
        out = tmp_path / executor
        result = cli("index", "-d", "waymo", "--out", str(out), "--executor", executor, "-q")
        assert result.exit_code == 0, result.output
        result = cli("build-manifest", "-d", "waymo", "--hz", "2,5", "--out", str(out), "--executor", executor, "-q")
        assert result.exit_code == 0, result.output
        assert "reusing timeline" in result.output
    assert digests(tmp_path / "local") == digests(tmp_path / "ray")
    assert any(k.startswith("timeline/") for k in digests(tmp_path / "ray"))


def test_a_failing_chunk_fails_the_cli_build_and_publishes_nothing(
    ray_local: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "out"
    build("nuscenes", out, "local")
    before = digests(out)
    monkeypatch.setenv(FAULT_TASK_ENV, "chunk:2")  # after chunks 0 and 1 reached the stage
    result = cli("build-manifest", "-d", "nuscenes", "--hz", "2,5", "--out", str(out), "--executor", "ray",
                 "--chunk-frames", str(CHUNK_FRAMES), "--reindex", "-q")
    assert result.exit_code == 2
    assert result.output.startswith("error: injected fault in chunk task 2 "), result.output
    assert "Traceback" not in result.output and "RayTaskError" not in result.output
    assert digests(out) == before, "the previous OUT is unchanged"
    assert leftovers(out) == [], "no staging folder or lock is left behind"


def test_a_failing_chunk_keeps_its_error_type_through_the_library(
    ray_local: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "out"
    build("pave", out, "local")
    before = digests(out)
    monkeypatch.setenv(FAULT_TASK_ENV, "chunk:3")
    with pytest.raises(InputError, match=r"^injected fault in chunk task 3 "):
        build("pave", out, "ray")
    assert digests(out) == before
    assert leftovers(out) == []


def test_a_failing_shard_fails_the_index(ray_local: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(FAULT_TASK_ENV, "shard:1")
    result = cli("index", "-d", "waymo", "--out", str(tmp_path / "out"), "--executor", "ray", "-q")
    assert result.exit_code == 2
    assert "injected fault in shard task 1" in result.output
    assert not (tmp_path / "out" / "timeline").exists()


def test_a_transient_oserror_is_retried_and_the_build_completes(
    ray_local: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    mark = tmp_path / "failed-once"
    monkeypatch.setenv(FAULT_TASK_ENV, "chunk:1:oserror")
    monkeypatch.setenv(FAULT_MARK_ENV, str(mark))
    build("waymo", tmp_path / "ray", "ray")
    assert mark.is_file(), "the first attempt of chunk 1 failed"
    monkeypatch.delenv(FAULT_TASK_ENV)
    build("waymo", tmp_path / "local", "local")
    assert digests(tmp_path / "ray") == digests(tmp_path / "local")


def test_an_oserror_on_every_attempt_fails_the_build_after_the_retries(
    ray_local: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The OSError surfaces as it would inline: the build's OutputError (exit 2) with the task's text."""
    monkeypatch.setenv(FAULT_TASK_ENV, "chunk:0:oserror")
    with pytest.raises(OutputError, match=r"injected OSError in chunk task 0 "):
        build("pave", tmp_path / "out", "ray")
    assert not (tmp_path / "out" / "release.json").exists()
    assert leftovers(tmp_path / "out") == []


def test_results_come_in_order_with_a_bounded_number_in_flight(ray_local: Any) -> None:
    pulled: list[int] = []

    def items() -> Iterator[tuple[int, int]]:
        for i in range(40):
            pulled.append(i)
            yield i, 2

    with open_executor(ExecutorSpec("ray")) as executor:
        window = IN_FLIGHT_PER_CPU * executor.cpus
        results = []
        for value in executor.map_ordered(pow, items(), kind="test"):  # a function workers can import
            results.append(value)
            assert len(pulled) <= len(results) + window, "never more than the window submitted ahead"
    assert results == [i * i for i in range(40)]


def test_missing_ray_is_the_one_line_extra_message(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now fails as if it were not installed
    result = cli("build-manifest", "-d", "pave", "--hz", "2", "--out", str(tmp_path / "out"), "--executor", "ray")
    assert result.exit_code == 2
    assert "needs the 'scale' extra" in result.stderr and "pip install 'tsfreq[scale]'" in result.stderr
    assert "Traceback" not in result.output and len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out" / "release.json").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--executor", "spark"), "--executor: 'spark' is not one of local, ray"),
        (("--ray-cpus", "2"), "--ray-cpus applies to --executor ray only"),
        (("--executor", "ray", "--ray-cpus", "0"), "--ray-cpus: 0 must be a whole number of at least 1"),
    ],
)
def test_bad_executor_options_are_refused(tmp_path: Path, args: tuple[str, ...], message: str) -> None:
    result = cli("index", "-d", "pave", "--out", str(tmp_path / "out"), *args)
    assert result.exit_code == 2
    assert message in result.output


def test_ray_cpus_with_ray_address_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    """--ray-cpus sizes a Ray started here; it cannot resize a running cluster (refused before connecting)."""
    ray = pytest.importorskip("ray")
    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:1")
    monkeypatch.setattr(ray, "is_initialized", lambda: False)  # as in a fresh process
    monkeypatch.setattr(ray, "init", lambda *a, **k: pytest.fail("ray.init must not be reached"))
    with pytest.raises(OptionError, match=r"RAY_ADDRESS=127\.0\.0\.1:1 names a running cluster"), \
            open_executor(ExecutorSpec("ray", cpus=2)) as executor:
        executor.cpus  # noqa: B018 (connecting is what is tested)


def test_an_unreachable_ray_address_fails_fast_with_its_name(monkeypatch: pytest.MonkeyPatch) -> None:
    ray = pytest.importorskip("ray")
    import socket

    with socket.socket() as probe:  # a port nobody listens on: bound, never listening
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
        monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{port}")
        monkeypatch.setattr(ray, "is_initialized", lambda: False)
        monkeypatch.setattr(ray, "init", lambda *a, **k: pytest.fail("ray.init must not be reached"))
        with pytest.raises(ExecutorError, match=f"RAY_ADDRESS=127.0.0.1:{port}: no Ray cluster answers there"), \
                open_executor(ExecutorSpec("ray")) as executor:
            executor.cpus  # noqa: B018 (connecting is what is tested)
