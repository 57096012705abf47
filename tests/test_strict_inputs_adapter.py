"""Strict inputs: every malformed input of every adapter is a named InputError/OptionError.

One test (or parameter) per row of the table in docs/inputs.md; each checks the error type
and that the message names the file, the record and the field at fault.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest

from tsfreq.adapters import IndexOptions, index_dataset, nuscenes_fixture, waymo, waymo_fixture
from tsfreq.errors import InputError, OptionError
from tsfreq.schema import TIMELINE
from tsfreq.tfrecord import encode_record, field_bytes, field_double, field_string, field_varint
from tsfreq.timeline import finalize_timeline

# --------------------------------------------------------------------------- PAVE


@pytest.fixture()
def pave(pave_root: Path, tmp_path: Path) -> Path:
    """A writable copy of the bundled PAVE sample (images as hard copies)."""
    target = tmp_path / "pave"
    shutil.copytree(pave_root, target)
    return target


def edit_pave(root: Path, edit: Any) -> None:
    path = root / "data.json"
    data = json.loads(path.read_text())
    result = edit(data)
    path.write_text(json.dumps(result if isinstance(result, list) else data))


def _set(path: list[Any], value: Any) -> Any:
    def edit(data: Any) -> None:
        target = data
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value

    return edit


PAVE_CASES = {
    "empty": (lambda d: [], r"data\.json: the array of frame groups is empty"),
    "single_frame": (lambda d: d[:1], r"no scene has two frames"),
    "timestamp_1e18": (_set([0, "timestamp"], 1e18), r"record 0 .*timestamp \(ms\) 1e\+18 is outside"),
    "timestamp_negative": (_set([2, "timestamp"], -5), r"record 2 .*timestamp \(ms\) -5 is outside"),
    "timestamp_string": (_set([2, "timestamp"], "12"), r"record 2 .*timestamp '12' is not a number"),
    "timestamp_bool": (_set([2, "timestamp"], True), r"record 2 .*timestamp \(ms\) True is not a number"),
    "framegroup_id_object": (_set([1, "framegroup_id"], {}), r"record 1: framegroup_id \{\} is not"),
    "framegroup_id_repeated": (
        lambda d: d[4].__setitem__("framegroup_id", d[0]["framegroup_id"]),
        r"record 4: framegroup_id '.*' is used again \(first by record 0\)",
    ),
    "camera_type_list": (_set([0, "frames", 0, "camera_type"], []), r"record 0 .*frames\[0\]: camera_type"),
    "frames_not_list": (_set([0, "frames"], {}), r"record 0 .*'frames' must be a list"),
    "trajectory_nan": (_set([3, "trajectory", 0, "x_m"], "nan"), r"record 3 .*trajectory\[0\]: x_m 'nan' is not finite"),
    "trajectory_bool": (_set([3, "trajectory", 1, "vx_mps"], True), r"trajectory\[1\]: vx_mps True is not a number"),
    "trajectory_missing_key": (
        lambda d: d[3]["trajectory"][2].pop("ay_mps2"), r"trajectory\[2\]: trajectory point lacks 'ay_mps2'"
    ),
    "trajectory_far_time": (
        _set([3, "trajectory", 0, "timestamp"], 0), r"trajectory\[0\]: trajectory timestamp 0 is more than"
    ),
    "calibration_type": (
        _set([0, "frames", 0, "camera_calibration", "intrinsic"], {"fx": 1}),
        r"frames\[0\]: camera_calibration\.intrinsic of type dict",
    ),
    "calibration_zero_focal": (
        _set([0, "frames", 0, "camera_calibration", "intrinsic"], [0, 0, 32, 24]),
        r"frames\[0\]: camera_calibration\.intrinsic has focal lengths 0\.0, 0\.0",
    ),
}


@pytest.mark.parametrize("case", sorted(PAVE_CASES))
def test_pave_malformed_inputs_are_named(pave: Path, case: str) -> None:
    edit, message = PAVE_CASES[case]
    edit_pave(pave, edit)
    with pytest.raises(InputError, match=message) as info:
        index_dataset("pave", pave)
    assert "data.json" in str(info.value)


def _mark_present_calibration(root: Path, key: str, raw: str) -> None:
    """Set ``key`` of the first calibration whose image exists to the raw JSON text ``raw``."""
    data = json.loads((root / "data.json").read_text())
    frame = next(f for g in data for f in g["frames"] if (root / "images" / f["image_name"]).is_file())
    frame["camera_calibration"][key] = "@MARK@"
    (root / "data.json").write_text(json.dumps(data).replace('"@MARK@"', raw, 1))


@pytest.mark.parametrize(
    ("key", "raw", "message"),
    [  # a string, as some releases ship calibrations
        ("intrinsic", '"[[1e999, 0, 32], [0, 30, 24], [0, 0, 1]]"', r"camera_calibration\.intrinsic has a non-finite"),
        ("extrinsic", '"[[1, 0, 0, NaN], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]"', r"\.extrinsic has a non-finite"),
        # a JSON number that overflows a double: the JSON reader refuses it, naming the position
        ("intrinsic", "[[1e999, 0, 32], [0, 30, 24], [0, 0, 1]]", r"not valid JSON \(number is infinity.*char \d+"),
    ],
)
def test_pave_nonfinite_calibration_is_refused(pave: Path, key: str, raw: str, message: str) -> None:
    _mark_present_calibration(pave, key, raw)
    with pytest.raises(InputError, match=message):
        index_dataset("pave", pave)


@pytest.mark.parametrize("value", ["nan", "inf", "-1", "0", "x"])
def test_pave_gap_option_is_bounded(pave_root: Path, value: str) -> None:
    from tsfreq.cli import parse_adapter_options

    with pytest.raises(OptionError, match="--gap-s"):
        index_dataset("pave", pave_root, IndexOptions(extra={"gap_s": parse_adapter_options([f"g={value}"])["g"]}))


# --------------------------------------------------------------------------- confinement


def _first_image(root: Path) -> tuple[str, Path]:
    data = json.loads((root / "data.json").read_text())
    name = data[0]["frames"][0]["image_name"]
    return name, root / "images" / name


def test_pave_symlinked_image_outside_the_root_is_refused(pave: Path, tmp_path: Path) -> None:
    _name, image = _first_image(pave)
    outside = tmp_path / "outside.jpg"
    shutil.copy(image, outside)
    image.unlink()
    image.symlink_to(outside)
    with pytest.raises(InputError, match=r"symbolic link to .*outside the dataset root"):
        index_dataset("pave", pave)
    with pytest.raises(InputError, match=r"outside the dataset root"):
        index_dataset("pave", pave, IndexOptions(follow_symlinks=True))


def test_pave_symlink_inside_the_root_needs_follow_symlinks(pave: Path) -> None:
    name, image = _first_image(pave)
    inside = pave / "store" / name
    inside.parent.mkdir()
    os.replace(image, inside)
    image.symlink_to(inside)
    with pytest.raises(InputError, match=r"is a symbolic link .*--follow-symlinks"):
        index_dataset("pave", pave)
    result = index_dataset("pave", pave, IndexOptions(follow_symlinks=True))
    uris = {c["uri"] for cams in result.timeline["cameras"].to_pylist() for c in cams}
    assert f"images/{name}" in uris


def test_pave_symlinked_images_folder_is_refused(pave: Path, tmp_path: Path) -> None:
    outside = tmp_path / "elsewhere"
    shutil.move(pave / "images", outside)
    (pave / "images").symlink_to(outside)
    with pytest.raises(InputError, match=r"images: resolves to .*outside the dataset root"):
        index_dataset("pave", pave)


def test_pave_fifo_at_an_image_path_is_refused_without_hanging(pave: Path) -> None:
    _name, image = _first_image(pave)
    image.unlink()
    os.mkfifo(image)
    outcome: list[BaseException | None] = []

    def run() -> None:
        try:
            index_dataset("pave", pave)
            outcome.append(None)
        except BaseException as exc:  # the test asserts on it below
            outcome.append(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(60)
    assert outcome, "indexing hung on a FIFO"
    assert isinstance(outcome[0], InputError) and "FIFO" in str(outcome[0])


def test_loader_refuses_links_out_of_the_root_and_fifos(pave: Path, tmp_path: Path) -> None:
    from tsfreq.training.data.anchors import CameraRef
    from tsfreq.training.data.frames import FrameReadError, FrameSource

    name, image = _first_image(pave)
    ref = CameraRef(name="front_wide", role="front", uri=f"images/{name}", t_us=0, width=0, height=0,
                    byte_offset=None, byte_length=None)
    assert FrameSource(pave).read(ref)[:2] == b"\xff\xd8"
    outside = tmp_path / "secret.jpg"
    shutil.copy(image, outside)
    image.unlink()
    image.symlink_to(outside)
    with pytest.raises(ValueError, match="outside the dataset root"):
        FrameSource(pave).read(ref)
    image.unlink()
    os.mkfifo(image)
    with pytest.raises(ValueError, match="FIFO"):
        FrameSource(pave).read(ref)
    from tsfreq.training.data.frames import FrameLoader, ImageSpec

    with pytest.raises(FrameReadError, match="FIFO"):
        FrameLoader(pave).load(ref, ImageSpec().geometry(64, 48))


def test_waymo_shard_symlink_and_fifo_are_refused(tmp_path: Path) -> None:
    root = waymo_fixture.generate(tmp_path / "w", sequences=1, seconds=2.0, shards=2)
    shard = sorted(root.glob("*.tfrecord*"))[0]
    outside = tmp_path / "moved.tfrecord"
    os.replace(shard, outside)
    shard.symlink_to(outside)
    with pytest.raises(InputError, match=r"outside the dataset root"):
        waymo.index_dataset(root, IndexOptions())
    shard.unlink()
    os.mkfifo(shard)
    with pytest.raises(InputError, match=r"not a regular file \(a FIFO\)"):
        waymo.index_dataset(root, IndexOptions())


# --------------------------------------------------------------------------- nuScenes


@pytest.fixture(scope="module")
def nu_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return nuscenes_fixture.generate(tmp_path_factory.mktemp("nu"), scenes=2, scene_seconds=4.0, images=False)


@pytest.fixture()
def nu(nu_root: Path, tmp_path: Path) -> Path:
    target = tmp_path / "nu"
    shutil.copytree(nu_root, target)
    return target


def edit_nu(root: Path, table: str, edit: Any, raw: bool = False) -> None:
    path = root / "v1.0-mini" / f"{table}.json"
    if raw:
        path.write_text(edit(path.read_text()))
        return
    records = json.loads(path.read_text())
    result = edit(records)
    path.write_text(json.dumps(records if result is None else result, indent=0))


def _each(key: str, value: Any, rows: slice = slice(None)) -> Any:
    def edit(records: list[dict[str, Any]]) -> None:
        for record in records[rows]:
            record[key] = value

    return edit


def _first_number(text: str, key: str, opening: str, value: str) -> str:
    """``text`` with the first number of the first ``key`` array replaced by ``value`` (raw JSON)."""
    pattern = re.escape(f'"{key}": {opening}') + r"[^,\]]+"
    return re.sub(pattern, f'"{key}": {opening}{value}', text, count=1)


NU_CASES = {
    "sample_data_empty": ("sample_data", lambda r: [], False, r"no frames to index"),
    "sample_data_object": ("sample_data", lambda r: {"a": 1}, False, r"sample_data\.json: cannot read"),
    "timestamp_string": ("sample_data", _each("timestamp", "x", slice(3, 4)), False, r"sample_data\.json: cannot read"),
    "timestamp_negative": (
        "sample_data", _each("timestamp", -5, slice(3, 4)), False,
        r"sample_data\.json: record '[0-9a-f]{32}' has timestamp -5, outside",
    ),
    "timestamp_huge": (
        "ego_pose", _each("timestamp", 9 * 10**18, slice(2, 3)), False,
        r"ego_pose\.json: record '[0-9a-f]{32}' has timestamp 9000000000000000000, outside",
    ),
    "width_zero": ("sample_data", _each("width", 0), False, r"sample_data\.json: record .* has width 0, outside"),
    "duplicate_sample_data_token": (
        "sample_data", lambda r: r[5].__setitem__("token", r[0]["token"]), False,
        r"sample_data\.json: token '[0-9a-f]{32}' is used by more than one record",
    ),
    "duplicate_scene_token": (
        "scene", lambda r: r[1].__setitem__("token", r[0]["token"]), False, r"scene\.json: token .* more than one",
    ),
    "duplicate_scene_name": (
        "scene", lambda r: r[1].__setitem__("name", r[0]["name"]), False, r"scene\.json: scene name .* used twice",
    ),
    "calibration_zero_quaternion": (
        "calibrated_sensor", _each("rotation", [0, 0, 0, 0]), False,
        r"calibrated_sensor\.json: camera calibration '[0-9a-f]{32}' has a zero quaternion",
    ),
    "calibration_nonfinite_intrinsic": (
        "calibrated_sensor", lambda t: _first_number(t, "camera_intrinsic", "[[", "1e999"), True,
        r"calibrated_sensor\.json: camera calibration '[0-9a-f]{32}' has a non-finite value in 'camera_intrinsic'",
    ),
    "calibration_zero_focal": (
        "calibrated_sensor", _each("camera_intrinsic", [[0, 0, 1], [0, 0, 1], [0, 0, 1]]), False,
        r"non-positive focal lengths",
    ),
    "ego_pose_zero_quaternion": (
        "ego_pose", _each("rotation", [0, 0, 0, 0], slice(4, 5)), False,
        r"ego_pose\.json: record '[0-9a-f]{32}' lacks a 3-number 'translation' .*non-zero",
    ),
    "ego_pose_nonfinite": (
        "ego_pose", lambda t: _first_number(t, "translation", "[", "1e999"), True,
        r"ego_pose\.json: record '[0-9a-f]{32}' lacks a 3-number 'translation'",
    ),
}


@pytest.mark.parametrize("case", sorted(NU_CASES))
def test_nuscenes_malformed_inputs_are_named(nu: Path, case: str) -> None:
    table, edit, raw, message = NU_CASES[case]
    edit_nu(nu, table, edit, raw)
    with pytest.raises(InputError, match=message):
        index_dataset("nuscenes", nu)


SECOND_FAULTS = {  # a fault found after the sample_data scan: by the ego_pose scan or by a join
    "ego_pose_short_translation": ("ego_pose", _each("translation", [1.0, 2.0], slice(2, 3))),
    "sample_dangling_scene": ("sample", _each("scene_token", "f" * 32, slice(0, 1))),
    "calibrated_sensor_dangling_sensor": ("calibrated_sensor", _each("sensor_token", "e" * 32, slice(0, 1))),
    "scene_name_twice": ("scene", lambda r: r[1].__setitem__("name", r[0]["name"])),
    "sample_data_dangling_ego_pose": ("sample_data", _each("ego_pose_token", "d" * 32, slice(7, 8))),
}


@pytest.mark.parametrize("second", sorted(SECOND_FAULTS))
def test_a_repeated_sample_data_token_is_reported_before_later_faults(nu: Path, second: str) -> None:
    """The token check runs beside the ego_pose scan and the joins; its error still comes first."""
    edit_nu(nu, "sample_data", lambda r: r[5].__setitem__("token", r[0]["token"]))
    table, edit = SECOND_FAULTS[second]
    edit_nu(nu, table, edit)
    with pytest.raises(InputError, match=r"sample_data\.json: token '[0-9a-f]{32}' is used by more than one record"):
        index_dataset("nuscenes", nu)


@pytest.mark.parametrize("second", sorted(SECOND_FAULTS))
def test_each_later_fault_alone_is_named(nu: Path, second: str) -> None:
    table, edit = SECOND_FAULTS[second]
    edit_nu(nu, table, edit)
    with pytest.raises(InputError, match=rf"{table}\.json"):
        index_dataset("nuscenes", nu)


def test_nuscenes_nonfinite_can_messages_are_counted_not_used(nu: Path) -> None:
    clean = index_dataset("nuscenes", nu)
    path = sorted((nu / "can_bus").glob("*_pose.json"))[0]
    path.write_text(re.sub(r'"vel": \[[^,\]]+', '"vel": [1e999', path.read_text(), count=1))
    result = index_dataset("nuscenes", nu)
    assert result.skipped["can_messages_malformed"] == clean.skipped.get("can_messages_malformed", 0) + 1
    for name in ("vx", "vy", "ax", "ay", "speed"):
        values = result.timeline[name].to_numpy(zero_copy_only=False)
        assert np.isfinite(values[~np.isnan(values)]).all()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ({"comand_horizon_s": 1}, r"--option comand_horizon_s: not an option .*valid option keys: version"),
        ({"command_horizon_s": float("nan")}, r"--option command_horizon_s: must be a finite number"),
        ({"group_tolerance_s": float("inf")}, r"group_tolerance_s: must be a finite"),
        ({"crc": "full"}, r"--crc does not apply to the nuscenes adapter"),
        ({"gap_s": 2}, r"--gap-s does not apply to the nuscenes adapter"),
    ],
)
def test_nuscenes_options_are_strict(nu_root: Path, extra: dict[str, Any], message: str) -> None:
    with pytest.raises(OptionError, match=message):
        index_dataset("nuscenes", nu_root, IndexOptions(extra=extra))


@pytest.mark.parametrize(
    ("dataset", "extra", "message"),
    [
        ("pave", {"comand_horizon_s": 1}, r"not an option to the pave adapter; valid option keys: gap_s"),
        ("pave", {"crc": "full"}, r"--crc does not apply to the pave adapter"),
        ("waymo", {"comand_horizon_s": 1}, r"not an option to the waymo adapter; valid option keys: crc, split, readahead"),
        ("waymo", {"gap_s": 1.0}, r"--gap-s does not apply to the waymo adapter"),
        ("waymo", {"readahead": float("nan")}, r"--option readahead: must be a finite number"),
        ("waymo", {"readahead": 2.5}, r"--option readahead: expected a whole number"),
        ("waymo", {"crc": "none"}, r"--crc: 'none' is not one of header, full"),
    ],
)
def test_unknown_and_invalid_options_name_the_valid_keys(
    dataset: str, extra: dict[str, Any], message: str, pave_root: Path, tmp_path: Path
) -> None:
    root = pave_root if dataset == "pave" else waymo_fixture.generate(tmp_path, sequences=1, seconds=1.0, shards=1)
    with pytest.raises(OptionError, match=message):
        index_dataset(dataset, root, IndexOptions(extra=extra))


# --------------------------------------------------------------------------- WOD-E2E records


def _one_record_shard(tmp_path: Path, record: bytes) -> Path:
    root = tmp_path / "wod"
    root.mkdir()
    good = waymo_fixture._RecordWriter("small", 0).record(waymo_fixture.default_sequences(1, 1.0)[0], 0)
    (root / "a.tfrecord").write_bytes(encode_record(good) + encode_record(record))
    return root


def _frame(name: str = "seq-1", image: bytes = b"", calibration: bytes = b"") -> bytes:
    context = field_string(1, name) + (field_bytes(2, calibration) if calibration else b"")
    return field_bytes(1, field_bytes(1, context) + (field_bytes(4, image) if image else b""))


WAYMO_CASES = {
    "pose_timestamp_inf": (
        _frame(image=field_varint(1, 1) + field_bytes(2, b"\xff\xd8") + field_double(5, float("inf"))),
        r"pose_timestamp inf is not a finite time",
    ),
    "intrinsic_nan": (
        _frame(calibration=field_varint(1, 1) + field_bytes(2, np.array([np.nan, 1, 1, 1], "<f8").tobytes())),
        r"camera 1: intrinsic has a non-finite value",
    ),
    "width_out_of_range": (
        _frame(calibration=field_varint(1, 1) + field_bytes(2, np.array([1, 1, 1, 1], "<f8").tobytes())
               + field_varint(4, 1 << 40)),
        r"camera 1: width \d+ is outside",
    ),
    "width_wrong_wire_type": (
        _frame(calibration=field_varint(1, 1) + field_bytes(2, np.array([1, 1, 1, 1], "<f8").tobytes())
               + field_bytes(4, b"xx")),
        r"width \(field 4\) has wire type 2",
    ),
    "frame_index_huge": (_frame(name="seq-" + "9" * 30), r"frame index above"),
    "trajectory_nan": (
        _frame() + field_bytes(5, field_bytes(1, np.array([np.nan], "<f4").tobytes())
                               + field_bytes(2, np.array([1.0], "<f4").tobytes())),
        r"trajectory array 1 has a non-finite value",
    ),
    "no_name": (field_bytes(1, field_bytes(1, b"")), r"frame\.context\.name is missing"),
}


@pytest.mark.parametrize("case", sorted(WAYMO_CASES))
def test_waymo_malformed_records_are_named_and_skippable(tmp_path: Path, case: str) -> None:
    record, message = WAYMO_CASES[case]
    root = _one_record_shard(tmp_path, record)
    with pytest.raises(InputError, match=rf"a\.tfrecord: record at byte offset \d+ is not a valid E2EDFrame: .*{message}"):
        index_dataset("waymo", root)
    with pytest.raises(InputError, match="no scene has two frames"):  # the other record alone is one frame
        index_dataset("waymo", root, IndexOptions(on_corrupt="skip"))


# --------------------------------------------------------------------------- the timeline tail


def _timeline_rows(**overrides: Any) -> pa.Table:
    columns: dict[str, Any] = {
        "dataset": ["x", "x"], "split": ["train", "train"], "scene_id": ["s", "s"], "t_us": [0, 100_000],
        "source_id": ["a", "b"], "speed": [1.0, 1.0], "vx": [1.0, 1.0], "vy": [0.0, 0.0], "ax": [0.0, 0.0],
        "ay": [0.0, 0.0], "x": [None, None], "y": [None, None], "yaw": [None, None],
        "command": ["straight"] * 2, "command_source": ["t"] * 2,
    }
    columns.update(overrides)
    table = pa.table({k: pa.array(v, TIMELINE.field(k).type) for k, v in columns.items()})
    for name in ("cameras", "past", "future", "calibrations"):
        table = table.append_column(TIMELINE.field(name), pa.nulls(2, TIMELINE.field(name).type))
    return table


def test_timeline_tail_refuses_infinities_and_nulls_nan() -> None:
    with pytest.raises(InputError, match=r"origin: column 'vx' holds an infinite value at scene 's', t_us 0"):
        finalize_timeline(_timeline_rows(vx=[float("inf"), 1.0]), "origin")
    table = finalize_timeline(_timeline_rows(speed=[float("nan"), 1.0]), "origin")
    assert table["speed"].to_pylist() == [None, 1.0]


def test_timeline_tail_refuses_empty_and_single_frame_inputs() -> None:
    with pytest.raises(InputError, match="no frames to index"):
        finalize_timeline(_timeline_rows().slice(0, 0), "origin")
    with pytest.raises(InputError, match="no scene has two frames"):
        finalize_timeline(_timeline_rows(scene_id=["a", "b"]), "origin")


def test_nan_ego_values_are_counted(pave: Path) -> None:
    """A frame whose trajectory does not reach dt = 0 has no ego state: null, and counted."""
    data = json.loads((pave / "data.json").read_text())
    group = data[7]
    group["trajectory"] = [p for p in group["trajectory"] if p["timestamp"] > group["timestamp"]]
    (pave / "data.json").write_text(json.dumps(data))
    result = index_dataset("pave", pave)
    assert result.skipped["ego_values_nan_as_null"] == 5  # speed, vx, vy, ax, ay
    row = result.timeline["source_id"].to_pylist().index(str(group["framegroup_id"]))
    assert result.timeline["vx"][row].as_py() is None
