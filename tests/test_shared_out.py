"""Commands that share OUT, bundles, and the raw-input cases left from the first adversarial round.

``index`` into a built OUT keeps the build valid or refuses; a killed command's leftovers
are removed by the next one; a bundle with a member release.json does not list fails
verify; a PAVE root without ``images/`` and a truncated nuScenes table are named
InputErrors; ``--workers 2`` works from a folder holding a ``tsfreq/`` directory.
"""

from __future__ import annotations

import gzip
import io
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

from tsfreq.adapters import IndexOptions, index_dataset
from tsfreq.errors import InputError, OptionError
from tsfreq.manifests.builder import BuildOptions, build_manifests
from tsfreq.manifests.indexing import index_into
from tsfreq.manifests.release_bundle import verify_release, write_bundle
from tsfreq.sample_data import bundled_root
from tsfreq.sample_data import nuscenes as nuscenes_fixture

REPO = Path(__file__).resolve().parents[1]


def tsfreq(cwd: Path, *argv: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "tsfreq", *argv], capture_output=True, text=True, env=env,
                          cwd=cwd, timeout=600)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("shared") / "out"
    build_manifests(BuildOptions("pave", [10.0], out, models=["e2edriver"]))
    return out


def files(out: Path) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()
            and not p.name.startswith(".tsfreq")}


def test_index_into_a_built_out_keeps_the_same_timeline(built: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    shutil.copytree(built, out)
    before = files(out)
    report = index_into(out, index_dataset("pave", bundled_root("pave")), IndexOptions())
    assert report.kept and "already holds a build" in report.notes[0]
    assert files(out) == before
    assert verify_release(out).ok


def test_index_of_another_timeline_into_a_built_out_is_refused(built: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    shutil.copytree(built, out)
    before = files(out)
    options = IndexOptions(val_fraction=0.5)
    with pytest.raises(OptionError, match="would break that build"):
        index_into(out, index_dataset("pave", bundled_root("pave"), options), options)
    assert files(out) == before
    assert verify_release(out).ok
    assert not [p for p in out.iterdir() if p.name.startswith(".tsfreq-")]


def test_index_removes_what_a_killed_command_left_and_publishes_atomically(tmp_path: Path) -> None:
    out = tmp_path / "out"
    (out / ".tsfreq-staging-killed" / "timeline").mkdir(parents=True)
    report = index_into(out, index_dataset("pave", bundled_root("pave")), IndexOptions())
    assert any("removed .tsfreq-staging-killed" in note for note in report.notes)
    assert sorted(p.name for p in out.iterdir()) == ["timeline"]
    assert (out / "timeline/dataset=pave/index.json").is_file()


def test_index_on_the_command_line_into_a_built_out_exits_2_and_keeps_it(built: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    shutil.copytree(built, out)
    result = tsfreq(tmp_path, "index", "-d", "pave", "--out", str(out), "--val-fraction", "0.5", "--quiet")
    assert result.returncode == 2, result.stderr
    assert "would break that build" in " ".join(result.stderr.split())
    assert tsfreq(tmp_path, "verify", str(out)).returncode == 0


def add_member(bundle: Path, name: str, data: bytes) -> None:
    with gzip.open(bundle, "rb") as handle:
        raw = handle.read()
    buffer = io.BytesIO()
    with tarfile.open(fileobj=io.BytesIO(raw), mode="r") as source, tarfile.open(fileobj=buffer, mode="w") as target:
        for member in source:
            target.addfile(member, source.extractfile(member))
        info = tarfile.TarInfo(name)
        info.size = len(data)
        target.addfile(info, io.BytesIO(data))
    bundle.write_bytes(gzip.compress(buffer.getvalue()))


@pytest.mark.parametrize("member", [
    "timeline/dataset=other/index.json",
    "dataset=pave/model=e2edriver/split=train/hz=99/_dropped.parquet",
])
def test_a_bundle_with_an_unlisted_member_fails_verify(built: Path, tmp_path: Path, member: str) -> None:
    bundle = tmp_path / "release.tar.gz"
    write_bundle(built, bundle)
    assert verify_release(bundle).ok
    add_member(bundle, member, b"{}")
    report = verify_release(bundle)
    assert not report.ok
    assert any(member in failure and "not listed" in failure for failure in report.failures)


def test_a_pave_root_without_images_is_an_input_error(tmp_path: Path) -> None:
    root = tmp_path / "pave"
    shutil.copytree(bundled_root("pave"), root)
    shutil.rmtree(root / "images")
    with pytest.raises(InputError, match="no images/ folder"):
        index_dataset("pave", root)


def test_a_truncated_nuscenes_table_is_an_input_error(tmp_path: Path) -> None:
    root = nuscenes_fixture.generate(tmp_path / "nu", scenes=2, scene_seconds=2.0, images=False)
    table = next(root.glob("v1.0-*/sample_data.json"))
    data = table.read_bytes()
    table.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"sample_data\.json"):
        index_dataset("nuscenes", root)
    result = tsfreq(tmp_path, "index", "-d", "nuscenes", "--root", str(root), "--out", str(tmp_path / "o"),
                    "--quiet")
    assert result.returncode == 2 and "Traceback" not in result.stderr and "internal error" not in result.stderr


def test_workers_from_a_folder_holding_a_tsfreq_directory(tmp_path: Path) -> None:
    (tmp_path / "tsfreq").mkdir()
    (tmp_path / "tsfreq" / "__init__.py").write_text("raise ImportError('the wrong tsfreq')\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONSAFEPATH"}
    script = Path(sys.executable).with_name("tsfreq")
    command = [str(script)] if script.is_file() else [sys.executable, "-m", "tsfreq"]
    result = subprocess.run([*command, "index", "-d", "waymo", "--workers", "2", "--out", str(tmp_path / "o"),
                             "--quiet"], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "o/timeline/dataset=waymo/index.json").is_file()
