"""Index once, build many: a build from a stored timeline is the build from the raw inputs.

The stored timeline is streamed in whole-scene chunks; the partition writers cut row
groups of a fixed size, so the files are byte-identical however the build was chunked.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from tsfreq.errors import InputError, OptionError
from tsfreq.manifests.builder import BuildOptions, build_manifests
from tsfreq.manifests.verify import verify_rebuild
from tsfreq.sample_data import bundled_root


def files_of(out: Path) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("dataset, hz", [("pave", [2.0, 10.0]), ("nuscenes", [2.0, 4.0]), ("waymo", [2.0, 10.0])])
def test_a_build_from_the_stored_timeline_is_byte_identical(tmp_path: Path, dataset: str, hz: list[float]) -> None:
    raw = build_manifests(BuildOptions(dataset, hz, tmp_path / "raw"))
    stored = tmp_path / "raw" / f"timeline/dataset={dataset}"
    again = build_manifests(BuildOptions(dataset, hz, tmp_path / "again", timeline=stored, chunk_frames=64))
    assert [p.content_hash for p in raw.partitions] == [p.content_hash for p in again.partitions]
    assert files_of(tmp_path / "raw") == files_of(tmp_path / "again")  # every file, release.json included


def test_a_changed_stored_timeline_is_refused(tmp_path: Path) -> None:
    build_manifests(BuildOptions("pave", [2.0], tmp_path / "raw", models=["autovla"]))
    stored = tmp_path / "copy"
    shutil.copytree(tmp_path / "raw/timeline/dataset=pave", stored)
    data = bytearray((stored / "timeline.parquet").read_bytes())
    data[len(data) // 2] ^= 1
    (stored / "timeline.parquet").write_bytes(bytes(data))
    with pytest.raises(InputError, match="changed since it was indexed"):
        build_manifests(BuildOptions("pave", [2.0], tmp_path / "m", models=["autovla"], timeline=stored))
    assert not (tmp_path / "m" / "release.json").exists()


def test_a_timeline_indexed_with_other_options_or_of_another_dataset_is_refused(tmp_path: Path) -> None:
    build_manifests(BuildOptions("pave", [2.0], tmp_path / "raw", models=["autovla"]))
    stored = tmp_path / "raw/timeline/dataset=pave"
    options = BuildOptions("pave", [2.0], tmp_path / "m", models=["autovla"], timeline=stored)
    options.index.val_fraction = 0.5
    with pytest.raises(OptionError, match=r"val_fraction: indexed with 0\.2, asked 0\.5"):
        build_manifests(options)
    with pytest.raises(OptionError, match="a timeline of 'pave', not 'nuscenes'"):
        build_manifests(BuildOptions("nuscenes", [2.0], tmp_path / "n", timeline=stored))
    with pytest.raises(InputError, match="run `tsfreq index`"):
        build_manifests(BuildOptions("pave", [2.0], tmp_path / "m", timeline=tmp_path))


def test_verify_rebuild_uses_the_recorded_timeline_and_reindex_the_inputs(tmp_path: Path) -> None:
    root = tmp_path / "data"
    shutil.copytree(bundled_root("pave"), root)
    out = tmp_path / "m"
    build_manifests(BuildOptions("pave", [2.0], out, root=root, models=["autovla"]))
    assert verify_rebuild(out, reindex=True).ok
    shutil.rmtree(root)  # the inputs are gone: the recorded timeline still rebuilds the manifests
    assert verify_rebuild(out).ok
    with pytest.raises(InputError, match="not there now"):
        verify_rebuild(out, reindex=True)


def test_the_cli_builds_from_the_output_of_tsfreq_index(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from tsfreq.cli import app

    runner = CliRunner()
    assert runner.invoke(app, ["index", "-d", "pave", "--out", str(tmp_path / "t")]).exit_code == 0
    result = runner.invoke(app, ["build-manifest", "-d", "pave", "--hz", "2", "--model", "autovla", "--out",
                                 str(tmp_path / "m"), "--timeline", str(tmp_path / "t/timeline/dataset=pave"), "--json"])
    assert result.exit_code == 0, result.output
    direct = runner.invoke(app, ["build-manifest", "-d", "pave", "--hz", "2", "--model", "autovla", "--out",
                                 str(tmp_path / "d"), "--json"])
    chunked = runner.invoke(app, ["build-manifest", "-d", "pave", "--hz", "2", "--model", "autovla", "--out",
                                  str(tmp_path / "c"), "--chunk-frames", "7", "--json"])
    hashes = [[p["content_hash"] for p in json.loads(r.stdout[r.stdout.index("{"):])["partitions"]]
              for r in (result, direct, chunked)]
    assert hashes[0] == hashes[1] == hashes[2]
    bad = runner.invoke(app, ["build-manifest", "-d", "pave", "--hz", "2", "--out", str(tmp_path / "b"),
                              "--chunk-frames", "0"])
    assert bad.exit_code == 2 and "--chunk-frames: 0 must be a whole number" in bad.output
    assert not (tmp_path / "b").exists()


def test_a_build_can_reuse_the_timeline_already_in_its_out(tmp_path: Path) -> None:
    from tsfreq.manifests.release_bundle import verify_release

    out = tmp_path / "m"
    build_manifests(BuildOptions("pave", [2.0], out, models=["e2edriver"]))
    build_manifests(BuildOptions("pave", [2.0], out, models=["autovla"], timeline=out / "timeline/dataset=pave"))
    assert verify_release(out).ok
    assert (out / "dataset=pave/model=e2edriver/split=train/hz=2").is_dir()
    assert (out / "dataset=pave/model=autovla/split=train/hz=2").is_dir()


def test_the_cli_default_chunk_is_the_library_default() -> None:
    import inspect

    from tsfreq.cli import build_manifest
    from tsfreq.manifests.builder import DEFAULT_CHUNK_FRAMES

    assert inspect.signature(build_manifest).parameters["chunk_frames"].default == DEFAULT_CHUNK_FRAMES


def test_timeline_accepts_the_out_folder_tsfreq_index_wrote(tmp_path: Path) -> None:
    """``--timeline OUT`` (the folder the user gave ``tsfreq index --out``) finds the dataset inside it."""
    from typer.testing import CliRunner

    from tsfreq.cli import app

    runner = CliRunner()
    for dataset in ("pave", "waymo"):
        assert runner.invoke(app, ["index", "-d", dataset, "--out", str(tmp_path / "t")]).exit_code == 0
    built = runner.invoke(app, ["build-manifest", "-d", "pave", "--hz", "2", "--model", "autovla", "--out",
                                str(tmp_path / "m"), "--timeline", str(tmp_path / "t"), "--json"])
    assert built.exit_code == 0, built.output
    direct = build_manifests(BuildOptions("pave", [2.0], tmp_path / "d", models=["autovla"],
                                          timeline=tmp_path / "t/timeline/dataset=pave"))
    assert [p["content_hash"] for p in json.loads(built.stdout[built.stdout.index("{"):])["partitions"]] == \
        [p.content_hash for p in direct.partitions]
    with pytest.raises(OptionError, match=r"without a timeline of 'nuscenes'; it holds pave, waymo"):
        build_manifests(BuildOptions("nuscenes", [2.0], tmp_path / "n", timeline=tmp_path / "t"))
    assert not (tmp_path / "n" / "release.json").exists()
    only = tmp_path / "only"
    shutil.copytree(tmp_path / "t/timeline/dataset=waymo", only / "timeline/dataset=waymo")
    with pytest.raises(OptionError, match="a timeline of 'waymo', not 'pave'"):  # one dataset: named as before
        build_manifests(BuildOptions("pave", [2.0], tmp_path / "p", timeline=only))
