"""WOD-E2E adapter: TFRecord framing and CRCs, wire decoding, order, byte ranges, values.

Most tests read the generated fixture (tsfreq.adapters.waymo_fixture); one wraps the real
Perception Frame from ../shared/data/waymo into E2EDFrame records so real JPEGs and
calibrations go through the reader (skipped where ../shared is absent).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from lanes import examples

from tsfreq.adapters import IndexOptions, IndexResult, waymo, waymo_fixture
from tsfreq.errors import InputError, OptionError
from tsfreq.tfrecord import (
    BufferSource,
    ShardFile,
    TFRecordReader,
    WireFormatError,
    decode_varint,
    encode_record,
    encode_varint,
    field_bytes,
    field_repeated,
    field_string,
    field_varint,
    group_fields,
    iter_fields,
    masked_crc32c,
    repeated_floats,
    walk_fields,
)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REAL_FRAME = SHARED / "data" / "waymo" / "pvps_data_one_frame.tfrecord"


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return waymo_fixture.generate(tmp_path_factory.mktemp("wod_e2e"))


@pytest.fixture(scope="module")
def indexed(dataset: Path) -> IndexResult:
    return waymo.index_dataset(dataset, IndexOptions())


@pytest.fixture()
def tiny(tmp_path: Path) -> Path:
    """One 2 s sequence over two shards: cheap to copy and corrupt."""
    return waymo_fixture.generate(tmp_path / "tiny", sequences=1, seconds=2.0, shards=2)


def _record_offsets(path: Path) -> list[tuple[int, int]]:
    with ShardFile(path) as shard:
        return [(r.offset, r.length) for r in TFRecordReader(shard, path.name)]


def _flip(path: Path, offset: int) -> None:
    with open(path, "r+b") as handle:
        handle.seek(offset)
        byte = handle.read(1)
        handle.seek(offset)
        handle.write(bytes([byte[0] ^ 0x5A]))


def _rows(result: IndexResult) -> list[dict]:
    return result.timeline.to_pylist()


# --------------------------------------------------------------------------- framing and CRC


def test_masked_crc32c_uses_castagnoli_and_the_tfrecord_mask() -> None:
    crc = 0xE3069283  # CRC-32C check value of b"123456789"
    assert (
        masked_crc32c(b"123456789") == ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF
    )


def test_framing_round_trips_offsets_and_payloads(tmp_path: Path) -> None:
    payloads = [b"", b"a", b"x" * 5000, bytes(range(256))]
    path = tmp_path / "plain.tfrecord"
    path.write_bytes(b"".join(encode_record(p) for p in payloads))
    for crc in ("header", "full"):
        with ShardFile(path, readahead=64) as shard:
            records = list(TFRecordReader(shard, path.name, crc=crc))
            got = [bytes(r.source.read(r.data_offset, r.length)) for r in records]
        assert got == payloads
        assert [r.offset for r in records] == [0, 16, 33, 5049]


def test_flipped_length_byte_names_shard_and_offset(tiny: Path) -> None:
    shard = sorted(tiny.glob("*.tfrecord*"))[1]
    offset = _record_offsets(shard)[3][0]
    _flip(shard, offset + 2)
    with pytest.raises(
        InputError, match=rf"{shard.name}: corrupt TFRecord at byte offset {offset}: length header"
    ):
        waymo.index_dataset(tiny, IndexOptions())


def test_skip_mode_counts_a_broken_length_and_keeps_the_rest(tiny: Path) -> None:
    clean = waymo.index_dataset(tiny, IndexOptions())
    shard = sorted(tiny.glob("*.tfrecord*"))[1]
    offsets = _record_offsets(shard)
    _flip(shard, offsets[3][0] + 2)
    result = waymo.index_dataset(tiny, IndexOptions(on_corrupt="skip"))
    assert result.skipped["corrupt_shard_tail"] == 1
    assert result.timeline.num_rows == clean.timeline.num_rows - (len(offsets) - 3)
    assert any(f"byte offset {offsets[3][0]}" in note for note in result.notes)


def test_flipped_jpeg_byte_needs_full_crc_and_skip_drops_one_record(tiny: Path) -> None:
    clean = waymo.index_dataset(tiny, IndexOptions())
    camera = clean.timeline["cameras"][5].as_py()[2]
    shard = tiny / camera["uri"]
    record = max(o for o, _ in _record_offsets(shard) if o < camera["byte_offset"])
    _flip(shard, camera["byte_offset"] + camera["byte_length"] // 2)
    # The default indexing never reads JPEG bytes, so it cannot see this (by design) ...
    assert waymo.index_dataset(tiny, IndexOptions()).timeline.equals(clean.timeline)
    # ... while crc="full" reads every byte and names the record.
    with pytest.raises(
        InputError, match=rf"{shard.name}: corrupt TFRecord at byte offset {record}: payload CRC"
    ):
        waymo.index_dataset(tiny, IndexOptions(extra={"crc": "full"}))
    skipped = waymo.index_dataset(tiny, IndexOptions(on_corrupt="skip", extra={"crc": "full"}))
    assert skipped.skipped == {"corrupt_record": 1}
    assert skipped.timeline.num_rows == clean.timeline.num_rows - 1


def test_truncated_shard_names_the_last_record(tiny: Path) -> None:
    shard = sorted(tiny.glob("*.tfrecord*"))[0]
    last = _record_offsets(shard)[-1][0]
    with open(shard, "r+b") as handle:
        handle.truncate(shard.stat().st_size - 10)
    with pytest.raises(
        InputError, match=rf"{shard.name}: corrupt TFRecord at byte offset {last}: .*overruns"
    ):
        waymo.index_dataset(tiny, IndexOptions())
    result = waymo.index_dataset(tiny, IndexOptions(on_corrupt="skip"))
    assert result.skipped == {"corrupt_shard_tail": 1}


def test_unparsable_payload_is_an_error_naming_the_record(tiny: Path) -> None:
    shard = sorted(tiny.glob("*.tfrecord*"))[0]
    size = shard.stat().st_size
    with open(shard, "ab") as handle:
        handle.write(encode_record(b"\x0a\xff\xff\xff\x0f" + b"\x00" * 8))  # frame field claims 4 GB
    with pytest.raises(
        InputError, match=rf"{shard.name}: record at byte offset {size} is not a valid E2EDFrame"
    ):
        waymo.index_dataset(tiny, IndexOptions())
    result = waymo.index_dataset(tiny, IndexOptions(on_corrupt="skip"))
    assert result.skipped == {"corrupt_record": 1}


def test_duplicate_frame_names_across_shards_are_an_error(tiny: Path) -> None:
    first, second = sorted(tiny.glob("*.tfrecord*"))
    offset, length = _record_offsets(first)[0]
    with open(first, "rb") as handle:
        handle.seek(offset)
        record = handle.read(length + 16)
    with open(second, "ab") as handle:
        handle.write(record)
    with pytest.raises(InputError, match=rf"appears more than once: in {first.name} at byte offset {offset}"):
        waymo.index_dataset(tiny, IndexOptions())


def test_split_file_assigns_listed_sequences_and_counts_the_rest(dataset: Path, tmp_path: Path) -> None:
    first, second, third = (s.sequence_id for s in waymo_fixture.default_sequences())
    split_file = tmp_path / "splits.json"
    split_file.write_text(json.dumps({"train": [first], "val": [second]}))
    result = waymo.index_dataset(dataset, IndexOptions(split_file=split_file))
    splits = dict(
        zip(result.timeline["scene_id"].to_pylist(), result.timeline["split"].to_pylist(), strict=True)
    )
    assert splits == {first: "train", second: "val"}
    assert result.skipped["frames_not_in_split_file"] == len(waymo_fixture.default_sequences()[2].indices)
    assert third not in splits


def test_bad_options_are_refused(tiny: Path) -> None:
    with pytest.raises(OptionError, match="--workers"):
        waymo.index_dataset(tiny, IndexOptions(workers=0))
    with pytest.raises(OptionError, match="--on-corrupt"):
        waymo.index_dataset(tiny, IndexOptions(on_corrupt="ignore"))
    with pytest.raises(OptionError, match="crc"):
        waymo.index_dataset(tiny, IndexOptions(extra={"crc": "none"}))


# --------------------------------------------------------------------------- wire format


@settings(max_examples=examples(60), deadline=None)
@given(st.integers(min_value=-(2**63), max_value=2**64 - 1))
def test_varints_round_trip(value: int) -> None:
    data = encode_varint(value)
    decoded, end = decode_varint(data, 0, len(data))
    assert end == len(data)
    assert decoded == (value & (2**64 - 1))


@settings(max_examples=examples(60), deadline=None)
@given(
    st.lists(st.floats(width=32, allow_nan=False), max_size=40),
    st.lists(st.booleans(), min_size=1, max_size=6),
    st.sampled_from(["f", "d"]),
)
def test_packed_and_unpacked_floats_decode_alike(values: list[float], packing: list[bool], kind: str) -> None:
    chunks = np.array_split(np.array(values, dtype=np.float64), len(packing))
    message = b"".join(
        field_repeated(3, chunk, kind, packed) for chunk, packed in zip(chunks, packing, strict=True)
    )
    message = field_varint(1, 7) + message + field_string(9, "after")
    groups = group_fields(message)
    np.testing.assert_array_equal(repeated_floats(message, groups.get(3, []), kind), np.array(values))
    assert groups[1][0].value == 7


def test_walking_skips_payloads_without_reading_them() -> None:
    payload = bytes(10_000)
    message = field_varint(1, 3) + field_bytes(2, payload) + field_varint(5, 42)
    requested: list[tuple[int, int]] = []

    class Counting(BufferSource):
        def read(self, pos: int, n: int) -> memoryview:
            requested.append((pos, n))
            return super().read(pos, n)

    fields = list(walk_fields(Counting(message, base=100), 100, 100 + len(message)))
    assert [(f.number, f.value) for f in fields] == [(1, 3), (2, 10_000), (5, 42)]
    assert fields[1].offset == 100 + 2 + 1 + len(encode_varint(10_000))  # varint field, tag, length
    assert sum(n for _, n in requested) < 45  # tags and values only, never the 10 kB


def test_truncated_and_overrunning_messages_raise_with_position() -> None:
    with pytest.raises(WireFormatError, match="truncated varint"):
        list(iter_fields(b"\x08\x80"))
    with pytest.raises(WireFormatError, match="overruns its message"):
        list(iter_fields(field_bytes(2, b"abcdef")[:-2]))
    with pytest.raises(WireFormatError, match="wire type 3"):
        list(iter_fields(b"\x0b"))


# --------------------------------------------------------------------------- the timeline


def test_order_is_rebuilt_across_shuffled_shards(dataset: Path, indexed: IndexResult) -> None:
    rows = _rows(indexed)
    for spec in waymo_fixture.default_sequences():
        scene = [r for r in rows if r["scene_id"] == spec.sequence_id]
        shards = {r["cameras"][0]["uri"] for r in scene}
        assert len(shards) >= 3  # the fixture really did shuffle the sequence
        assert [r["frame"] for r in scene] == list(range(len(scene)))
        assert [r["source_id"] for r in scene] == [f"{spec.sequence_id}-{i}" for i in spec.indices]
    assert all(r["command_source"] == "wod_intent" and r["x"] is None for r in rows)


def test_shuffling_records_over_other_shards_gives_the_same_timeline(tmp_path: Path) -> None:
    def timeline(seed: int, shards: int) -> pa.Table:
        root = waymo_fixture.generate(
            tmp_path / f"{seed}-{shards}", sequences=2, seconds=3.0, shards=shards, seed=seed
        )
        table = waymo.index_dataset(root, IndexOptions()).timeline
        return table.drop_columns(["cameras"])  # shard names and byte offsets differ, by design

    assert timeline(0, 2).equals(timeline(7, 5))


def test_index_gaps_stay_gaps_and_time_comes_from_the_index(indexed: IndexResult) -> None:
    rows = _rows(indexed)
    for spec in waymo_fixture.default_sequences():
        t_us = [r["t_us"] for r in rows if r["scene_id"] == spec.sequence_id]
        assert t_us == [i * 100_000 for i in spec.indices]
        steps = np.diff(t_us)
        expected_gap = {0: 600_000, 1: 200_000, 2: None}[
            ["straight_stop", "left", "right"].index(spec.manoeuvre)
        ]
        assert set(steps) == ({100_000} if expected_gap is None else {100_000, expected_gap})
    assert any("timestamp_micros: nonzero in 0 of" in note for note in indexed.notes)


def test_byte_ranges_point_exactly_at_decodable_jpegs(dataset: Path, indexed: IndexResult) -> None:
    rows = _rows(indexed)
    for row in rows[::37]:
        assert [c["name"] for c in row["cameras"]] == list(waymo.CAMERA_NAMES.values())
        for number, camera in enumerate(row["cameras"], start=1):
            fd = os.open(dataset / camera["uri"], os.O_RDONLY)
            try:
                data = os.pread(fd, camera["byte_length"], camera["byte_offset"])
            finally:
                os.close(fd)
            assert data[:2] == b"\xff\xd8" and data[-2:] == b"\xff\xd9"
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            assert image is not None and image.shape == (camera["height"], camera["width"], 3)
            assert (camera["width"], camera["height"]) == waymo_fixture.SMALL_SIZES[number]
            background = np.median(image.reshape(-1, 3), axis=0)  # the moving bar covers 1/12 of it
            assert np.abs(background - waymo_fixture.ROLE_COLOURS[number]).max() < 12
            assert camera["t_us"] == row["t_us"] and camera["role"] == camera["name"].lower()


def test_trajectories_intent_and_ego_state_match_the_generated_motion(indexed: IndexResult) -> None:
    specs = {s.sequence_id: s for s in waymo_fixture.default_sequences()}
    commands = {0: "unknown", 1: "straight", 2: "left", 3: "right"}
    seen = set()
    for row in _rows(indexed)[::7]:
        spec = specs[row["scene_id"]]
        index = int(row["source_id"].rpartition("-")[2])
        t0 = (index - spec.first_index) / 10
        assert row["command"] == commands[waymo_fixture.intent_for(spec, index)]
        seen.add(row["command"])
        for key, dts in (("past", waymo_fixture.PAST_DT), ("future", waymo_fixture.FUTURE_DT)):
            points = row[key]
            truth = spec.motion.ego_states(t0, dts)
            np.testing.assert_allclose([p["dt_s"] for p in points], dts)
            for name in ("x", "y", "vx", "vy", "ax", "ay"):
                np.testing.assert_allclose([p[name] for p in points], truth[name], atol=2e-3, rtol=1e-5)
            np.testing.assert_allclose([p["heading"] for p in points], truth["heading"], atol=2e-3)
        current = row["past"][-1]
        assert current["dt_s"] == 0.0 and current["heading"] == 0.0
        assert (row["vx"], row["vy"], row["ax"], row["ay"]) == (
            current["vx"],
            current["vy"],
            current["ax"],
            current["ay"],
        )
        assert row["speed"] == pytest.approx(math.hypot(current["vx"], current["vy"]))
    assert seen == {"unknown", "straight", "left", "right"}
    assert any("preference trajectories: 60 in 20 frames" in note for note in indexed.notes)


def test_heading_holds_while_stopped_and_survives_reversing() -> None:
    vx = np.array([[2.0, 0.1, 0.0, -2.0]])  # slows, stops, then reverses
    vy = np.array([[0.2, 0.0, 0.0, -0.2]])
    x = np.array([[0.5, 0.6, 0.6, 0.1]])
    y = np.zeros((1, 4))
    heading = waymo.derive_heading(x, y, vx, vy, past=False)
    expected = math.atan2(0.2, 2.0)
    np.testing.assert_allclose(heading[0], [expected, expected, expected, expected], atol=1e-12)


def test_calibrations_parse_from_packed_and_unpacked_intrinsics(indexed: IndexResult) -> None:
    specs = {s.sequence_id: s for s in waymo_fixture.default_sequences()}
    packings = set()
    for row in _rows(indexed)[::50]:
        packings.add(specs[row["scene_id"]].packed_calibration)
        calibrations = row["calibrations"]
        assert [c["name"] for c in calibrations] == list(waymo.CAMERA_NAMES.values())
        for number, calibration in enumerate(calibrations, start=1):
            width, height = waymo_fixture.SMALL_SIZES[number]
            f_u, f_v, c_u, c_v, *distortion = waymo_fixture.camera_intrinsic(number, width, height)
            assert calibration["intrinsic"] == [f_u, 0.0, c_u, 0.0, f_v, c_v, 0.0, 0.0, 1.0]
            assert calibration["distortion"] == distortion
            optical = waymo_fixture.camera_extrinsic(number) @ waymo.OPTICAL_TO_WAYMO_CAMERA
            assert calibration["extrinsic"] == optical.reshape(-1).tolist()
            assert (calibration["width"], calibration["height"]) == (width, height)
    assert packings == {True, False}


def test_parallel_full_crc_and_serial_indexing_agree(dataset: Path, indexed: IndexResult) -> None:
    parallel = waymo.index_dataset(dataset, IndexOptions(workers=2))
    full = waymo.index_dataset(dataset, IndexOptions(extra={"crc": "full"}))
    for other in (parallel, full):
        assert other.timeline.equals(indexed.timeline)
        assert other.fingerprint == indexed.fingerprint
    assert parallel.notes == indexed.notes


def test_fingerprint_names_shards_and_tracks_content(tiny: Path) -> None:
    before = waymo.index_dataset(tiny, IndexOptions()).fingerprint
    assert [s["name"] for s in before["shards"]] == [p.name for p in sorted(tiny.glob("*.tfrecord*"))]
    assert all(s["size"] == (tiny / s["name"]).stat().st_size for s in before["shards"])
    # Re-writing one record's JPEG (with a correct CRC, as a writer would) changes the fingerprint.
    shard = tiny / before["shards"][0]["name"]
    offset, length = _record_offsets(shard)[0]
    data = bytearray(shard.read_bytes())
    body = bytearray(data[offset + 12 : offset + 12 + length])
    body[length // 2] ^= 1
    data[offset + 12 : offset + 16 + length] = body + struct.pack("<I", masked_crc32c(bytes(body)))
    shard.write_bytes(bytes(data))
    after = waymo.index_dataset(tiny, IndexOptions()).fingerprint
    assert after["sha256"] != before["sha256"]
    assert after["shards"][1] == before["shards"][1]


def test_indexing_reads_under_two_percent_of_realistic_records(tmp_path: Path) -> None:
    root = waymo_fixture.generate(tmp_path / "big", sequences=1, seconds=0.6, shards=1, jpeg="realistic")
    shard = next(root.glob("*.tfrecord*"))
    task = waymo.ShardTask(str(shard), shard.name)
    index = waymo.index_shard(task)
    assert index.records == 6
    assert index.size / index.records > 1_000_000
    assert index.bytes_read / index.size < 0.02


# --------------------------------------------------------------------------- the real frame


def _rename_frame(frame: bytes, name: str) -> bytes:
    """The Frame with context.name replaced; every other field is copied byte for byte.

    Fields are contiguous, so a field's raw bytes run from the previous field's end to its own.
    """
    out, start = [], 0
    for field in iter_fields(frame):
        end = field.offset + field.length
        if field.number == 1:
            context = frame[field.offset : end]
            kept, at = [], 0
            for inner in iter_fields(context):
                inner_end = inner.offset + inner.length
                if inner.number != 1:
                    kept.append(context[at:inner_end])
                at = inner_end
            out.append(field_bytes(1, field_string(1, name) + b"".join(kept)))
        else:
            out.append(frame[start:end])
        start = end
    return b"".join(out)


@pytest.mark.skipif(not REAL_FRAME.is_file(), reason="../shared/data/waymo is not available")
def test_real_perception_frame_wrapped_as_e2ed_goes_through_the_reader(tmp_path: Path) -> None:
    with ShardFile(REAL_FRAME) as shard:
        records = list(TFRecordReader(shard, REAL_FRAME.name, crc="full"))  # real CRCs check out
        assert len(records) == 1
        frame = bytes(records[0].source.read(records[0].data_offset, records[0].length))
    timestamp = next(f.value for f in iter_fields(frame) if f.number == 2)
    motion = waymo_fixture.Motion("left", 3.0)
    root = tmp_path / "real"
    root.mkdir()
    for shard_number, indices in enumerate(((12, 15), (13,))):
        with open(root / f"real.tfrecord-{shard_number:05d}-of-00002", "wb") as handle:
            for index in indices:
                t0 = (index - 12) / 10
                record = field_bytes(1, _rename_frame(frame, f"realseq-{index}"))
                record += field_bytes(
                    5, waymo_fixture.encode_states(motion.ego_states(t0, waymo_fixture.FUTURE_DT), True)
                )
                record += field_bytes(
                    6, waymo_fixture.encode_states(motion.ego_states(t0, waymo_fixture.PAST_DT), False)
                )
                record += field_varint(7, 2)
                handle.write(encode_record(record))
    result = waymo.index_dataset(root, IndexOptions(extra={"crc": "full"}))
    rows = _rows(result)
    assert [r["t_us"] for r in rows] == [1_200_000, 1_300_000, 1_500_000]
    assert all(r["command"] == "left" and len(r["past"]) == 16 and len(r["future"]) == 20 for r in rows)
    row = rows[0]
    assert [c["name"] for c in row["cameras"]] == [
        "FRONT",
        "FRONT_LEFT",
        "FRONT_RIGHT",
        "SIDE_LEFT",
        "SIDE_RIGHT",
    ]
    for camera in row["cameras"]:
        fd = os.open(root / camera["uri"], os.O_RDONLY)
        try:
            data = os.pread(fd, camera["byte_length"], camera["byte_offset"])
        finally:
            os.close(fd)
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert image is not None and image.shape[1] == 1920 == camera["width"]
        assert image.shape[0] == camera["height"]
        assert 0 < camera["t_us"] - row["t_us"] < 100_000  # real per-camera offsets kept
    calibrations = {c["name"]: c for c in row["calibrations"]}
    front = calibrations["FRONT"]
    assert front["intrinsic"][0] == pytest.approx(2044.5083584358413)
    assert front["intrinsic"][2] == pytest.approx(949.5746451352071)
    assert len(front["distortion"]) == 5
    extrinsic = np.array(front["extrinsic"]).reshape(4, 4)
    np.testing.assert_allclose(extrinsic[3], [0, 0, 0, 1])
    np.testing.assert_allclose(extrinsic[:3, :3] @ extrinsic[:3, :3].T, np.eye(3), atol=1e-6)
    assert {c["height"] for c in calibrations.values()} == {1280, 886}
    assert any("nonzero in 3 of 3" in note for note in result.notes)
    assert timestamp > 0


def test_timeline_matches_the_schema(indexed: IndexResult) -> None:
    from tsfreq.schema import TIMELINE

    assert indexed.timeline.schema.equals(TIMELINE, check_metadata=False)
    assert isinstance(indexed.timeline, pa.Table)
    assert indexed.poses is None


def test_fixture_is_deterministic_and_small(tmp_path: Path, dataset: Path) -> None:
    again = waymo_fixture.generate(tmp_path / "again")
    names = sorted(p.name for p in dataset.glob("*.tfrecord*"))
    assert names == sorted(p.name for p in again.glob("*.tfrecord*"))
    assert all((dataset / n).read_bytes() == (again / n).read_bytes() for n in names)
    assert sum((dataset / n).stat().st_size for n in names) < 6_000_000
    shutil.rmtree(again)
