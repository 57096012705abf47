"""Dataset roots are recorded by the build and found, or relocated, the same way everywhere."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from tsfreq.errors import InputError, OptionError
from tsfreq.manifests.builder import BuildOptions, build_manifests
from tsfreq.manifests.roots import dataset_root, parse_roots
from tsfreq.manifests.verify import verify_rebuild
from tsfreq.sample_data import bundled_root

PARTITION = "dataset=pave/model=autovla/split=train/hz=2"


@pytest.fixture
def own_root(tmp_path: Path) -> Path:
    root = tmp_path / "data" / "pave"
    shutil.copytree(bundled_root("pave"), root)
    return root


@pytest.fixture
def built(own_root: Path, tmp_path: Path) -> Path:
    out = tmp_path / "m"
    build_manifests(BuildOptions("pave", [2.0], out, root=own_root, models=["autovla"]))
    return out


def test_the_build_records_its_root(built: Path, own_root: Path) -> None:
    record = json.loads((built / "timeline/dataset=pave/build.json").read_text())
    assert record["root"] == str(own_root.resolve()) and record["source"] == "root"
    sidecar = json.loads((built / PARTITION / "_manifest.json").read_text())
    assert "root" not in sidecar["options"]  # sidecars stay free of machine paths
    assert dataset_root(built, "pave") == own_root.resolve()


def test_a_bundled_sample_build_records_no_path(tmp_path: Path) -> None:
    build_manifests(BuildOptions("pave", [2.0], tmp_path / "m", models=["autovla"]))
    assert json.loads((tmp_path / "m/timeline/dataset=pave/build.json").read_text())["root"] is None
    assert dataset_root(tmp_path / "m", "pave") == bundled_root("pave")


def test_dataset_export_and_rebuild_find_the_recorded_root(built: Path, tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from tsfreq.training.autovla.export import export_autovla
    from tsfreq.training.data.datasets import ManifestDataset

    ds = ManifestDataset(built / PARTITION, image_dtype="uint8")
    assert len(ds) > 0 and ds[0] is not None
    assert export_autovla(built / PARTITION, None, tmp_path / "x").samples == len(ds)
    assert verify_rebuild(built, reindex=True).ok


def test_a_moved_root_is_named_and_relocated_the_same_way_everywhere(built: Path, own_root: Path,
                                                                     tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from tsfreq.training.autovla.export import export_autovla
    from tsfreq.training.data.datasets import ManifestDataset

    moved = tmp_path / "elsewhere"
    own_root.rename(moved)
    for attempt in (lambda: ManifestDataset(built / PARTITION), lambda: verify_rebuild(built, reindex=True),
                    lambda: export_autovla(built / PARTITION, None, tmp_path / "x")):
        with pytest.raises(InputError, match=r"was built from .*not there now; pass --root pave=DIR"):
            attempt()
    assert len(ManifestDataset(built / PARTITION, {"pave": moved})) > 0
    assert len(ManifestDataset(built / PARTITION, moved)) > 0
    assert verify_rebuild(built, {"pave": moved}, reindex=True).ok
    assert verify_rebuild(built).ok  # from the recorded timeline: the inputs are not needed
    assert export_autovla(built / PARTITION, {"pave": moved}, tmp_path / "x").samples > 0


def test_the_cli_takes_dataset_equals_dir_for_verify_and_export(built: Path, own_root: Path, tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from typer.testing import CliRunner

    from tsfreq.cli import app

    moved = tmp_path / "elsewhere"
    own_root.rename(moved)
    runner = CliRunner()
    result = runner.invoke(app, ["verify", str(built), "--rebuild", "--reindex", "--root", f"pave={moved}"])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["export", "autovla", str(built), "--to", str(tmp_path / "x"), "--root",
                                 f"pave={moved}", "--root", f"nuscenes={tmp_path}"])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["export", "autovla", str(built), "--to", str(tmp_path / "y")])
    assert result.exit_code == 2 and "--root pave=DIR" in " ".join(result.output.split())


@pytest.mark.parametrize("items, expected", [
    (["pave=/a"], {"pave": Path("/a")}),
    (["/a"], {"*": Path("/a")}),
    (["pave=/a", "nuscenes=/b"], {"pave": Path("/a"), "nuscenes": Path("/b")}),
    ([], {}),
])
def test_roots_parse(items: list[str], expected: dict[str, Path]) -> None:
    assert parse_roots(items) == expected


@pytest.mark.parametrize("items", [["pave="], ["=/a"], ["pave=/a", "pave=/b"]])
def test_bad_roots_are_option_errors(items: list[str]) -> None:
    with pytest.raises(OptionError):
        parse_roots(items)
