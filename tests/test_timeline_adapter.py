"""``--dataset timeline``: a user-written timeline, validated strictly, gives the native manifests."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from tsfreq.adapters import IndexOptions, index_dataset, input_fingerprint
from tsfreq.errors import InputError, OptionError
from tsfreq.manifests.builder import BuildOptions, build_manifests
from tsfreq.sample_data import bundled_root
from tsfreq.timeline import write_index

DATASETS = ("pave", "nuscenes", "waymo")


def _export(dataset: str, folder: Path) -> Path:
    """What `tsfreq index` writes: timeline.parquet (+ poses.parquet), the user-facing format."""
    write_index(index_dataset(dataset, bundled_root(dataset)), folder, {})
    return folder


def _hashes(report: Any) -> dict[tuple[str, str, str], tuple[int, str]]:
    return {(p.model, p.split, p.hz): (p.rows, p.content_hash) for p in report.partitions}


@pytest.mark.parametrize("dataset", DATASETS)
def test_an_exported_timeline_gives_the_native_manifests(dataset: str, tmp_path: Path) -> None:
    folder = _export(dataset, tmp_path / "export")
    hz = [4.0, 2.0]
    native = build_manifests(BuildOptions(dataset, hz, tmp_path / "native", root=bundled_root(dataset)))
    user = build_manifests(BuildOptions("timeline", hz, tmp_path / "user", root=folder))
    assert _hashes(user) == _hashes(native)
    assert any(rows for rows, _ in _hashes(native).values())


def test_a_file_root_and_the_fingerprint(tmp_path: Path) -> None:
    folder = _export("pave", tmp_path / "export")
    result = index_dataset("timeline", folder / "timeline.parquet")
    assert result.timeline.equals(index_dataset("pave", bundled_root("pave")).timeline)
    assert input_fingerprint("timeline", folder) == result.fingerprint
    assert result.camera_roles == ("front", "front_left", "front_right", "front_tele")


@pytest.fixture()
def pave_table(tmp_path: Path) -> pa.Table:
    return pq.read_table(_export("pave", tmp_path / "export") / "timeline.parquet")


def _write(tmp_path: Path, table: pa.Table) -> Path:
    path = tmp_path / "user" / "timeline.parquet"
    path.parent.mkdir(exist_ok=True)
    pq.write_table(table, path)
    return path


def _set(table: pa.Table, name: str, values: Any, type_: pa.DataType | None = None) -> pa.Table:
    field = pa.field(name, type_ or table.schema.field(name).type)  # nullable, so nulls can be written
    return table.set_column(table.schema.get_field_index(name), field, pa.array(values, field.type))


CASES = {
    "missing_column": (lambda t: t.drop_columns(["t_us"]), r"missing required column\(s\) \['t_us'\]"),
    "unknown_column": (lambda t: t.append_column("speeed", pc.cast(t["speed"], pa.float64())), r"unknown column"),
    "wrong_type": (lambda t: _set(t, "t_us", ["x"] * t.num_rows, pa.string()), r"column 't_us' of type string is not int64"),
    "null_time": (lambda t: _set(t, "t_us", [None, *t["t_us"].to_pylist()[1:]], pa.int64()), r"column 't_us' is null at row 0"),
    "null_scene": (lambda t: _set(t, "scene_id", [None, *t["scene_id"].to_pylist()[1:]], pa.string()), r"'scene_id' is null at row 0"),
    "duplicate_time": (
        lambda t: _set(t, "t_us", [t["t_us"][0].as_py(), *t["t_us"].to_pylist()[:-1]]), r"time repeated within a scene at row 1"
    ),
    "unsorted": (lambda t: t.take(pa.array([1, 0, *range(2, t.num_rows)])), r"not sorted by \(scene_id, t_us\): row 1"),
    "nan_speed": (lambda t: _set(t, "speed", [float("nan"), *t["speed"].to_pylist()[1:]]), r"column 'speed' is not finite at row 0"),
    "inf_vx": (lambda t: _set(t, "vx", [*t["vx"].to_pylist()[:5], float("inf"), *t["vx"].to_pylist()[6:]]), r"'vx' is not finite at row 5"),
    "bad_frame": (lambda t: _set(t, "frame", [*t["frame"].to_pylist()[:3], 99, *t["frame"].to_pylist()[4:]]), r"column 'frame' is not 0, 1, \.\.\. per scene at row 3"),
    "bad_split": (lambda t: _set(t, "split", ["trian"] * t.num_rows), r"split must be one of train, val"),
    "scene_in_two_splits": (
        lambda t: _set(t, "split", [{"train": "val", "val": "train"}[t["split"][0].as_py()], *t["split"].to_pylist()[1:]]),
        r"a scene has rows in more than one split",
    ),
    "two_datasets": (lambda t: _set(t, "dataset", ["a", *(["b"] * (t.num_rows - 1))]), r"one dataset per timeline"),
    "empty": (lambda t: t.slice(0, 0), r"the timeline has no rows"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_user_timeline_errors_are_named(pave_table: pa.Table, tmp_path: Path, case: str) -> None:
    edit, message = CASES[case]
    path = _write(tmp_path, edit(pave_table))
    with pytest.raises(InputError, match=message) as info:
        index_dataset("timeline", path)
    assert str(path) in str(info.value)


def test_nonfinite_trajectory_and_calibration_are_refused(pave_table: pa.Table, tmp_path: Path) -> None:
    rows = pave_table.to_pylist()
    rows[2]["future"][0]["x"] = float("nan")
    with pytest.raises(InputError, match=r"column 'future' has a non-finite 'x' value"):
        index_dataset("timeline", _write(tmp_path, pa.Table.from_pylist(rows, pave_table.schema)))
    rows = pave_table.to_pylist()
    rows[4]["calibrations"][0]["intrinsic"][0] = float("inf")
    with pytest.raises(InputError, match=r"'calibrations' has a non-finite 'intrinsic' value"):
        index_dataset("timeline", _write(tmp_path, pa.Table.from_pylist(rows, pave_table.schema)))


def test_minimal_columns_and_the_hash_split(pave_table: pa.Table, tmp_path: Path) -> None:
    minimal = pave_table.select(["dataset", "scene_id", "t_us"])
    result = index_dataset("timeline", _write(tmp_path, minimal))
    assert set(result.timeline["command"].to_pylist()) == {"unknown"}
    assert result.timeline["split"].equals(pave_table["split"])  # the hash split is a function of scene_id
    with pytest.raises(OptionError, match=r"--option split: 'column' is not one of auto, hash"):
        index_dataset("timeline", _write(tmp_path, minimal), IndexOptions(extra={"split": "column"}))


def test_poses_are_validated(tmp_path: Path) -> None:
    folder = _export("nuscenes", tmp_path / "export")
    poses = pq.read_table(folder / "poses.parquet")
    pq.write_table(poses.take(pa.array([1, 0, *range(2, poses.num_rows)])), folder / "poses.parquet")
    with pytest.raises(InputError, match=r"poses\.parquet: rows are not sorted"):
        index_dataset("timeline", folder)
    shutil.rmtree(folder)


def test_no_bundled_sample_for_a_user_timeline() -> None:
    with pytest.raises(OptionError, match="--dataset timeline has no bundled sample"):
        bundled_root("timeline")
