"""fsspec URLs for OUT, partitions, results and WOD-E2E roots: a memory:// round trip against local builds.

memory:// lives in this process only, so every command runs in-process (typer's CliRunner).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from tsfreq.cli import app
from tsfreq.sample_data import bundled_root
from tsfreq.storage import (
    FAULT_ENV,
    JOURNAL_NAME,
    LOCK_NAME,
    InjectedFault,
    is_url,
    location,
    readable_out,
)

fsspec = pytest.importorskip("fsspec")

runner = CliRunner()
BUILD = ("--dataset", "pave", "--hz", "2,4", "--model", "e2edriver,tiny-ssr", "--quiet")


def invoke(*args: str) -> Any:
    return runner.invoke(app, list(args))


@pytest.fixture
def memory() -> Iterator[Any]:
    """The memory filesystem, emptied after the test."""
    fs = fsspec.filesystem("memory")
    yield fs
    fs.store.clear()
    fs.pseudo_dirs.clear()
    fs.pseudo_dirs.append("")


def local_files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and not any(part.startswith(".") for part in p.relative_to(folder).parts)}


def remote_files(fs: Any, root: str) -> dict[str, bytes]:
    return {str(p)[len(root) + 1:]: fs.cat_file(p) for p in sorted(fs.find(root))}


def test_location_reads_urls_and_their_path_form_and_maps_file_urls_to_paths(tmp_path: Path) -> None:
    assert location("memory://bucket/out") == "memory://bucket/out"
    assert location(Path("s3://bucket/out")) == "s3://bucket/out"  # Path folded the '//'
    assert location(f"file://{tmp_path}") == tmp_path
    assert location("relative/folder") == Path("relative/folder")
    assert not is_url(tmp_path) and is_url(Path("gs://b/k"))


def test_a_build_into_memory_gives_the_local_build_bytes_and_verifies(tmp_path: Path, memory: Any) -> None:
    local = tmp_path / "local"
    assert invoke("build-manifest", *BUILD, "--out", str(local)).exit_code == 0
    result = invoke("build-manifest", *BUILD, "--out", "memory://bucket/out", "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["out"] == "memory://bucket/out"
    assert remote_files(memory, "/bucket/out") == local_files(local)  # every file, byte for byte
    checked = invoke("verify", "memory://bucket/out", "--json")
    assert checked.exit_code == 0, checked.output
    assert json.loads(checked.stdout)["ok"] and json.loads(checked.stdout)["checked"] == 6
    # stats read a cached mirror of the URL: the same numbers as the local folder
    remote_stats = invoke("stats", "memory://bucket/out", "--json")
    assert remote_stats.exit_code == 0, remote_stats.output
    rows, expected = json.loads(remote_stats.stdout), json.loads(invoke("stats", str(local), "--json").stdout)
    assert len(rows) == len(expected) == 6
    for row, want in zip(rows, expected, strict=True):  # DuckDB's parallel sums may differ in the last bit
        assert row.keys() == want.keys()
        for key, value in row.items():
            assert value == (pytest.approx(want[key]) if isinstance(value, float) else want[key]), key


def test_a_second_build_reuses_the_remote_timeline_and_clean_removes_remote_partitions(tmp_path: Path,
                                                                                        memory: Any) -> None:
    local = tmp_path / "local"
    for out in (str(local), "memory://bucket/out"):
        assert invoke("build-manifest", *BUILD, "--out", out).exit_code == 0
        again = invoke("build-manifest", "--dataset", "pave", "--hz", "4", "--model", "e2edriver", "--clean",
                       "--quiet", "--out", out)
        assert again.exit_code == 0, again.output
        assert "reusing timeline/dataset=pave" in again.output
    assert remote_files(memory, "/bucket/out") == local_files(local)
    assert not memory.find("/bucket/out/dataset=pave/model=tiny-ssr")  # --clean removed them remotely too
    assert invoke("verify", "memory://bucket/out").exit_code == 0


def test_an_upload_stopped_after_its_journal_is_rolled_forward_by_verify(tmp_path: Path, memory: Any,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    local = tmp_path / "local"
    assert invoke("build-manifest", *BUILD, "--out", "memory://bucket/out").exit_code == 0
    monkeypatch.setenv(FAULT_ENV, "copied")  # dies after the first file copied into place
    crashed = invoke("build-manifest", *BUILD, "--phase", "0.1", "--out", "memory://bucket/out")
    assert isinstance(crashed.exception, InjectedFault)
    monkeypatch.delenv(FAULT_ENV)
    assert memory.exists(f"/bucket/out/{JOURNAL_NAME}")
    refused = invoke("stats", "memory://bucket/out")
    assert refused.exit_code == 2 and "interrupted" in refused.output
    checked = invoke("verify", "memory://bucket/out")
    assert checked.exit_code == 0, checked.output
    assert "completed an interrupted upload" in checked.output
    assert invoke("build-manifest", *BUILD, "--phase", "0.1", "--out", str(local)).exit_code == 0
    assert remote_files(memory, "/bucket/out") == local_files(local)


def test_an_upload_stopped_before_its_journal_leaves_the_remote_out_as_it_was(memory: Any,
                                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    assert invoke("build-manifest", *BUILD, "--out", "memory://bucket/out").exit_code == 0
    before = remote_files(memory, "/bucket/out")
    monkeypatch.setenv(FAULT_ENV, "staged")
    crashed = invoke("build-manifest", *BUILD, "--phase", "0.1", "--out", "memory://bucket/out")
    assert isinstance(crashed.exception, InjectedFault)
    monkeypatch.delenv(FAULT_ENV)
    staged = {k for k in remote_files(memory, "/bucket/out") if k.startswith(".tsfreq-upload-")}
    assert staged and {k: v for k, v in remote_files(memory, "/bucket/out").items() if k not in staged} == before
    assert invoke("verify", "memory://bucket/out").exit_code == 0
    assert remote_files(memory, "/bucket/out") == before  # the stale staging prefix is gone


def test_a_second_writer_is_refused_while_the_lock_object_is_held(memory: Any) -> None:
    memory.pipe_file(f"/bucket/out/{LOCK_NAME}", json.dumps(
        {"pid": 1, "host": "elsewhere", "command": "build-manifest", "started": "now"}).encode())
    refused = invoke("build-manifest", *BUILD, "--out", "memory://bucket/out")
    assert refused.exit_code == 2
    assert "another tsfreq command" in refused.output and "elsewhere" in refused.output
    assert sorted(remote_files(memory, "/bucket/out")) == [LOCK_NAME]


def test_a_manifest_dataset_on_a_memory_partition_yields_the_local_samples(tmp_path: Path, memory: Any) -> None:
    pytest.importorskip("torch")
    import torch

    from tsfreq.training.data.datasets import ManifestDataset

    local = tmp_path / "local"
    assert invoke("build-manifest", *BUILD, "--out", str(local)).exit_code == 0
    assert invoke("build-manifest", *BUILD, "--out", "memory://bucket/out").exit_code == 0
    rel = "dataset=pave/model=tiny-ssr/split=train/hz=4"
    mine = ManifestDataset(local / rel, image_dtype="uint8")
    remote = ManifestDataset(f"memory://bucket/out/{rel}", image_dtype="uint8")
    assert len(remote) == len(mine) > 0
    for i in range(len(mine)):
        a, b = mine[i], remote[i]
        assert a is not None and b is not None and a.keys() == b.keys()
        for key, value in a.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(value, b[key]), key
            else:
                assert value == b[key], key


def test_a_wod_root_in_memory_indexes_to_the_local_timeline_and_trains_from_byte_ranges(tmp_path: Path,
                                                                                         memory: Any) -> None:
    root = bundled_root("waymo")
    for path in sorted(root.rglob("*")):
        if path.is_file():
            memory.pipe_file(f"/wod/root/{path.relative_to(root).as_posix()}", path.read_bytes())
    local, remote = tmp_path / "local", tmp_path / "remote"
    assert invoke("index", "--dataset", "waymo", "--root", str(root), "--out", str(local), "-q").exit_code == 0
    indexed = invoke("index", "--dataset", "waymo", "--root", "memory://wod/root", "--out", str(remote), "-q")
    assert indexed.exit_code == 0, indexed.output
    folder = "timeline/dataset=waymo"
    for name in ("timeline.parquet", "poses.parquet"):
        if (local / folder / name).is_file():
            assert (remote / folder / name).read_bytes() == (local / folder / name).read_bytes(), name
    records = [json.loads((out / folder / "index.json").read_text()) for out in (local, remote)]
    assert records[0]["timeline_content_hash"] == records[1]["timeline_content_hash"]
    assert records[0]["fingerprint"] == records[1]["fingerprint"]
    pytest.importorskip("torch")
    import torch

    from tsfreq.training.data.datasets import ManifestDataset

    built = invoke("build-manifest", "--dataset", "waymo", "--root", "memory://wod/root", "--hz", "2",
                   "--model", "e2edriver", "--out", str(remote), "-q")
    assert built.exit_code == 0, built.output
    assert "reusing" in built.output  # the fingerprint read through byte ranges matches the stored one
    assert json.loads((remote / folder / "build.json").read_text())["root"] == "memory://wod/root"
    assert invoke("verify", str(remote)).exit_code == 0
    rebuilt = invoke("verify", str(remote), "--rebuild", "--reindex")  # re-reads the shards from the recorded URL
    assert rebuilt.exit_code == 0, rebuilt.output
    rel = "dataset=waymo/model=e2edriver/split=train/hz=2"
    from_memory = ManifestDataset(remote / rel, image_dtype="uint8")  # the recorded root: the URL
    from_disk = ManifestDataset(remote / rel, root=root, image_dtype="uint8")
    assert type(from_memory.loader.source).__name__ == "RemoteFrameSource"
    assert len(from_memory) == len(from_disk) > 0
    a, b = from_memory[0], from_disk[0]
    assert a is not None and b is not None and torch.equal(a["images"], b["images"])
    jpeg_bytes = from_disk.loader.source.bytes_read
    assert from_memory.loader.source.bytes_read == jpeg_bytes  # exactly the JPEG ranges, nothing more


def test_a_results_file_in_memory_is_written_and_read_back(memory: Any) -> None:
    pytest.importorskip("torch")
    from tsfreq.training.harness.results import RESULTS, read_results, write_results

    url = "memory://bucket/runs/results.parquet"
    assert read_results(Path(url)) == []  # the Path form the sweep passes
    rows = [{**{f.name: None for f in RESULTS}, "dataset": "pave", "model": "e2edriver", "contract": "e2edriver",
             "schedule": "epochs", "hz": hz, "seed": 0, "ade_3s": 1.0 / hz} for hz in (4.0, 2.0)]
    write_results(Path(url), rows)
    back = read_results(url)
    assert [r["hz"] for r in back] == [2.0, 4.0] and back[0]["ade_3s"] == 0.5
    assert memory.exists("/bucket/runs/results.parquet") and len(memory.find("/bucket/runs")) == 1


def test_release_bundle_from_and_to_urls_verifies(tmp_path: Path, memory: Any) -> None:
    assert invoke("build-manifest", *BUILD, "--out", "memory://bucket/out").exit_code == 0
    made = invoke("release", "memory://bucket/out", "--to", "memory://bucket/release.tar.gz")
    assert made.exit_code == 0, made.output
    assert "memory://bucket/release.tar.gz" in made.output
    assert invoke("verify", "memory://bucket/release.tar.gz").exit_code == 0


def test_the_read_cache_redownloads_a_copy_that_does_not_match_the_release(memory: Any) -> None:
    assert invoke("build-manifest", *BUILD, "--out", "memory://bucket/out").exit_code == 0
    folder = readable_out("memory://bucket/out")
    manifest = folder / "dataset=pave/model=e2edriver/split=train/hz=2/manifest.parquet"
    good = manifest.read_bytes()
    # a changed cache entry with the state still claiming the right digest is trusted, so tamper the state
    state = json.loads((folder / ".tsfreq-cache.json").read_text())
    state["dataset=pave/model=e2edriver/split=train/hz=2/manifest.parquet"] = "0" * 64
    (folder / ".tsfreq-cache.json").write_text(json.dumps(state))
    manifest.write_bytes(b"junk")
    assert readable_out("memory://bucket/out") == folder and manifest.read_bytes() == good


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (("verify", "nosuch://bucket/out"), "unknown storage protocol 'nosuch'"),
        (("build-manifest", "--dataset", "pave", "--out", "memory://"), "no bucket or path"),
        (("stats", "memory://bucket/absent"), "no release.json"),
        (("build-manifest", "--dataset", "pave", "--root", "memory://bucket/pave", "--out", "x"),
         "read by --dataset waymo only"),
    ],
)
def test_a_bad_url_is_one_line_and_exit_2(args: tuple[str, ...], expected: str, memory: Any, tmp_path: Path,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # nothing may be written here, under any name
    result = invoke(*args)
    assert result.exit_code == 2, result.output
    assert expected in result.output
    assert result.output.startswith("error:") and result.output.strip().count("\n") == 0
    assert not any(tmp_path.iterdir())


def test_s3_without_s3fs_names_the_package() -> None:
    try:
        import s3fs  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("s3fs is installed")
    result = invoke("verify", "s3://bucket/out")
    assert result.exit_code == 2 and "s3fs" in result.output


def test_index_into_memory_then_build_from_the_remote_timeline(tmp_path: Path, memory: Any) -> None:
    indexed = invoke("index", "--dataset", "pave", "--out", "memory://bucket/t", "-q")
    assert indexed.exit_code == 0, indexed.output
    assert invoke("index", "--dataset", "pave", "--out", str(tmp_path / "t"), "-q").exit_code == 0
    assert remote_files(memory, "/bucket/t") == local_files(tmp_path / "t")
    for timeline, out in (("memory://bucket/t/timeline/dataset=pave", "memory://bucket/m"),
                          (str(tmp_path / "t/timeline/dataset=pave"), str(tmp_path / "m"))):
        built = invoke("build-manifest", *BUILD, "--timeline", timeline, "--out", out)
        assert built.exit_code == 0, built.output
    assert remote_files(memory, "/bucket/m") == local_files(tmp_path / "m")


def test_verify_does_not_roll_forward_beside_a_live_writer(memory: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    assert invoke("build-manifest", *BUILD, "--out", "memory://bucket/out").exit_code == 0
    monkeypatch.setenv(FAULT_ENV, "copied")
    assert isinstance(invoke("build-manifest", *BUILD, "--phase", "0.1", "--out", "memory://bucket/out").exception,
                      InjectedFault)
    monkeypatch.delenv(FAULT_ENV)
    memory.pipe_file(f"/bucket/out/{LOCK_NAME}", json.dumps(
        {"pid": 1, "host": "elsewhere", "command": "build-manifest", "started": "now"}).encode())
    refused = invoke("verify", "memory://bucket/out")
    assert refused.exit_code == 2 and "is writing to it" in refused.output
    assert memory.exists(f"/bucket/out/{JOURNAL_NAME}")  # left for the writer (or a later verify) to finish


def test_export_reads_a_partition_url(tmp_path: Path, memory: Any) -> None:
    pytest.importorskip("torch")
    args = ("--dataset", "pave", "--hz", "2", "--model", "autovla", "--quiet")
    assert invoke("build-manifest", *args, "--out", "memory://bucket/out").exit_code == 0
    rel = "dataset=pave/model=autovla/split=train/hz=2"
    exported = invoke("export", "autovla", f"memory://bucket/out/{rel}", "--to", str(tmp_path / "json"), "--json")
    assert exported.exit_code == 0, exported.output
    assert json.loads(exported.stdout)[0]["samples"] > 0


def test_a_lock_left_by_a_dead_process_of_this_host_is_taken_over(memory: Any) -> None:
    import socket
    import subprocess
    import sys

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          check=True)
    memory.pipe_file(f"/bucket/out/{LOCK_NAME}", json.dumps(
        {"pid": int(gone.stdout), "host": socket.gethostname(), "command": "build-manifest", "started": "then"}).encode())
    result = invoke("build-manifest", *BUILD, "--out", "memory://bucket/out")
    assert result.exit_code == 0, result.output
    assert "took over the lock" in result.output
    assert not memory.exists(f"/bucket/out/{LOCK_NAME}")
