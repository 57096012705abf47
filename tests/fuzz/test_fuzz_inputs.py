"""Property-based fuzzing of every input reader: each input ends in success or a TsfreqError.

Targets: the TFRecord framing reader, the protobuf wire decoder, the WOD-E2E record decoder
(structure-aware: records are built from generated field values, then optionally damaged),
the PAVE ``data.json`` reader and the nuScenes table reader. Every run is derandomised
(the same cases on every machine and every run) and bounded by ``max_examples``, so the
whole suite takes a couple of minutes on two cores; the number of cases run per target is
printed in the terminal summary (see ``conftest.py``).

Success means more than "no exception": a timeline that comes out must pass the timeline
invariants (sorted, finite), which :func:`_check_timeline` asserts.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from lanes import examples

from tsfreq.adapters import IndexOptions, index_dataset, nuscenes_fixture, waymo_fixture
from tsfreq.errors import TsfreqError
from tsfreq.tfrecord import (
    BufferSource,
    ShardFile,
    TFRecordReader,
    encode_record,
    field_bytes,
    field_double,
    field_repeated,
    field_string,
    field_varint,
    group_fields,
    iter_fields,
    read_string,
    repeated_floats,
    walk_fields,
)

_BASE = settings(
    derandomize=True,
    deadline=None,
    database=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.function_scoped_fixture],
)


def fuzz(cases: int) -> settings:
    """Derandomised (a fixed seed from the test's name), no deadline, at most ``cases`` cases."""
    return settings(_BASE, max_examples=examples(cases))


def _count(counts: dict[str, int], target: str, outcome: str) -> None:
    """Outcome tallies (shown beside the case counts), so a suite that only ever refuses is visible."""
    key = f"{target} ({outcome})"
    counts[key] = counts.get(key, 0) + 1


def _check_timeline(table: Any) -> None:
    """What every successful index must satisfy: non-empty, sorted, finite ego state."""
    assert table.num_rows >= 2
    for name in ("speed", "vx", "vy", "ax", "ay", "x", "y", "yaw"):
        values = table[name].to_numpy(zero_copy_only=False).astype(float)
        assert np.isfinite(values[~np.isnan(values)]).all()
        assert not pc.any(pc.is_nan(table[name])).as_py()
    keys = list(zip(table["scene_id"].to_pylist(), table["t_us"].to_pylist(), strict=True))
    assert keys == sorted(keys) and len(set(keys)) == len(keys)


# --------------------------------------------------------------------------- TFRecord framing


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


_GOOD_SHARD = b"".join(encode_record(bytes([i]) * (i * 7 % 50)) for i in range(6))


@st.composite
def damaged_shards(draw: st.DrawFn) -> bytes:
    """A valid shard with flipped bytes, a cut, an insertion, or plain random bytes."""
    kind = draw(st.sampled_from(["flip", "cut", "insert", "random", "length"]))
    data = bytearray(_GOOD_SHARD)
    if kind == "random":
        return draw(st.binary(max_size=300))
    if kind == "flip":
        for _ in range(draw(st.integers(1, 4))):
            at = draw(st.integers(0, len(data) - 1))
            data[at] ^= draw(st.integers(1, 255))
    elif kind == "cut":
        data = data[: draw(st.integers(0, len(data) - 1))]
    elif kind == "insert":
        at = draw(st.integers(0, len(data)))
        data[at:at] = draw(st.binary(min_size=1, max_size=20))
    else:  # a huge or off-by-some length with a *valid* length CRC
        from tsfreq.tfrecord import masked_crc32c

        length = draw(st.one_of(st.integers(0, 100), st.integers(2**32, 2**64 - 1)))
        header = length.to_bytes(8, "little")
        data[0:12] = header + masked_crc32c(header).to_bytes(4, "little")
    return bytes(data)


@fuzz(400)
@given(shard=damaged_shards(), crc=st.sampled_from(["header", "full"]), skip=st.booleans())
def test_fuzz_tfrecord_reader(work: Path, fuzz_cases: dict[str, int], shard: bytes, crc: str, skip: bool) -> None:
    fuzz_cases["tfrecord_reader"] = fuzz_cases.get("tfrecord_reader", 0) + 1
    path = work / "shard.tfrecord"
    path.write_bytes(shard)
    try:
        with ShardFile(path, readahead=16) as source:
            reader = TFRecordReader(source, "shard.tfrecord", crc=crc, on_corrupt="skip" if skip else "error")
            for record in reader:
                assert 0 <= record.data_offset <= record.data_end <= len(shard)
                bytes(record.source.read(record.data_offset, record.length))
    except TsfreqError:
        if skip:  # skip mode steps over, or stops at, every corruption: it never fails
            raise


# --------------------------------------------------------------------------- protobuf wire format


@fuzz(1500)
@given(buf=st.binary(max_size=200), kind=st.sampled_from(["f", "d"]))
def test_fuzz_wire_decoder_on_random_bytes(fuzz_cases: dict[str, int], buf: bytes, kind: str) -> None:
    fuzz_cases["wire_decoder_bytes"] = fuzz_cases.get("wire_decoder_bytes", 0) + 1
    try:
        groups = group_fields(buf)
        walked = list(walk_fields(BufferSource(buf, 1000), 1000, 1000 + len(buf)))
        assert [f.number for f in walked] == [f.number for f in iter_fields(buf)]
        for fields in groups.values():
            repeated_floats(buf, fields, kind)
            read_string(buf, fields[0])
    except TsfreqError:
        pass


_WIRE_FIELD = st.one_of(
    st.tuples(st.just("varint"), st.integers(1, 2**29 - 1), st.integers(0, 2**64 - 1)),
    st.tuples(st.just("bytes"), st.integers(1, 2**29 - 1), st.binary(max_size=30)),
    st.tuples(st.just("double"), st.integers(1, 2**29 - 1), st.floats(allow_nan=False)),
)


@fuzz(500)
@given(fields=st.lists(_WIRE_FIELD, max_size=12))
def test_fuzz_wire_round_trip(fuzz_cases: dict[str, int], fields: list[tuple[str, int, Any]]) -> None:
    fuzz_cases["wire_round_trip"] = fuzz_cases.get("wire_round_trip", 0) + 1
    encoders = {"varint": field_varint, "bytes": field_bytes, "double": field_double}
    buf = b"".join(encoders[kind](number, value) for kind, number, value in fields)
    decoded = list(iter_fields(buf))
    assert [f.number for f in decoded] == [number for _, number, _ in fields]
    for (kind, _, value), field in zip(fields, decoded, strict=True):
        if kind == "varint":
            assert field.value == value
        elif kind == "bytes":
            assert buf[field.offset : field.offset + field.length] == value


# --------------------------------------------------------------------------- WOD-E2E records

_FLOATS = st.floats(width=32, allow_nan=True, allow_infinity=True)
_DOUBLES = st.one_of(st.floats(-1e4, 1e4), st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 1e308]))


@st.composite
def e2ed_records(draw: st.DrawFn) -> bytes:
    """An E2EDFrame built from generated field values, optionally damaged afterwards."""
    name = draw(st.one_of(st.integers(0, 10**14).map(lambda i: f"seq-{i}"), st.text(max_size=12)))
    context = field_string(1, name)
    for _ in range(draw(st.integers(0, 3))):
        intrinsic = draw(st.lists(_DOUBLES, max_size=10))
        calibration = field_varint(1, draw(st.integers(-3, 12))) + field_repeated(
            2, intrinsic, "d", packed=draw(st.booleans())
        )
        if draw(st.booleans()):
            matrix = draw(st.lists(_DOUBLES, min_size=0, max_size=17))
            calibration += field_bytes(3, field_repeated(1, matrix, "d"))
        for number in (4, 5):
            if draw(st.booleans()):
                calibration += field_varint(number, draw(st.integers(0, 2**64 - 1)))
        context += field_bytes(2, calibration)
    frame = field_bytes(1, context)
    if draw(st.booleans()):
        frame += field_varint(2, draw(st.integers(0, 2**64 - 1)))
    for _ in range(draw(st.integers(0, 3))):
        image = field_varint(1, draw(st.integers(0, 12)))
        if draw(st.booleans()):
            image += field_bytes(2, draw(st.binary(max_size=8)))
        if draw(st.booleans()):
            image += field_double(5, draw(_DOUBLES))
        frame += field_bytes(4, image)
    record = field_bytes(1, frame) if draw(st.integers(0, 9)) else b""
    for number in (5, 6):
        if draw(st.booleans()):
            n = draw(st.integers(0, 6))
            states = b"".join(
                field_repeated(k, draw(st.lists(_FLOATS, min_size=n, max_size=n)), "f", packed=draw(st.booleans()))
                for k in range(1, 8)
                if k <= 2 or draw(st.booleans())
            )
            if draw(st.integers(0, 9)) == 0:  # a mismatched array length
                states += field_repeated(3, [1.0] * (n + 1), "f")
            record += field_bytes(number, states)
    if draw(st.booleans()):
        record += field_varint(7, draw(st.integers(0, 2**64 - 1)))
    damage = draw(st.sampled_from(["none", "none", "flip", "cut"]))
    data = bytearray(record)
    if damage == "flip" and data:
        at = draw(st.integers(0, len(data) - 1))
        data[at] ^= draw(st.integers(1, 255))
    elif damage == "cut" and data:
        data = data[: draw(st.integers(0, len(data) - 1))]
    return bytes(data)


@pytest.fixture(scope="module")
def good_records() -> list[bytes]:
    writer = waymo_fixture._RecordWriter("small", 0)
    spec = waymo_fixture.default_sequences(1, 1.0)[0]
    return [writer.record(spec, index) for index in list(spec.indices)[:2]]


@fuzz(500)
@given(record=e2ed_records(), skip=st.booleans(), crc=st.sampled_from(["header", "full"]))
def test_fuzz_wod_e2e_record_decoder(
    work: Path, good_records: list[bytes], fuzz_cases: dict[str, int], record: bytes, skip: bool, crc: str
) -> None:
    fuzz_cases["wod_e2e_records"] = fuzz_cases.get("wod_e2e_records", 0) + 1
    root = work / "wod"
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir()
    (root / "a.tfrecord").write_bytes(b"".join(encode_record(r) for r in [*good_records, record]))
    options = IndexOptions(on_corrupt="skip" if skip else "error", extra={"crc": crc})
    try:
        result = index_dataset("waymo", root, options)
    except TsfreqError:
        _count(fuzz_cases, "wod_e2e_records", "refused")
        return
    _check_timeline(result.timeline)
    _count(fuzz_cases, "wod_e2e_records", "indexed")


# --------------------------------------------------------------------------- PAVE data.json

_JSON_SCALAR = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(allow_nan=False, allow_infinity=False),
    st.text(max_size=8), st.sampled_from(["nan", "inf", "1e999", "[[1, 2], [3]]", "12", "../x", "/etc/passwd"]),
)
_JSON = st.recursive(_JSON_SCALAR, lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                            st.dictionaries(st.text(max_size=5), inner, max_size=3)),
                     max_leaves=8)


def _containers(value: Any) -> list[Any]:
    """Every dict and list inside ``value`` (itself included): the places a mutation can hit."""
    found = [value] if isinstance(value, (dict, list)) else []
    children = value.values() if isinstance(value, dict) else value if isinstance(value, list) else []
    for child in children:
        found.extend(_containers(child))
    return found


@st.composite
def pave_documents(draw: st.DrawFn) -> Any:
    """A well-formed data.json of 1-6 frame groups, then 0-2 mutations (a value set, a key dropped)."""
    if draw(st.integers(0, 49)) == 49:
        return draw(st.one_of(_JSON, st.just([])))
    groups = []
    stamp = 1_714_557_600_000
    for i in range(draw(st.integers(1, 6))):
        stamp += draw(st.sampled_from([33, 34, 0, 2000]))
        frames = [
            {
                "image_name": draw(st.sampled_from(["a.jpg", "b.jpg", "missing.jpg"])),
                "camera_type": draw(st.sampled_from(["front_wide", "left_wide", "right_wide", "fish"])),
                "camera_calibration": {
                    "intrinsic": [[30.0, 0, 32], [0, 30.0, 24], [0, 0, 1]],
                    "extrinsic": "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]",
                    "distortion": [],
                },
            }
            for _ in range(draw(st.integers(0, 3)))
        ]
        trajectory = [
            {"timestamp": stamp + 50 * (k - 2), "x_m": 1.0 * k, "y_m": 0.0, "vx_mps": 5.0, "vy_mps": 0.0,
             "ax_mps2": 0.0, "ay_mps2": 0.0}
            for k in range(draw(st.integers(0, 5)))
        ]
        groups.append({"framegroup_id": f"fg{i}", "timestamp": stamp, "driver_intent": 1, "frames": frames,
                       "trajectory": trajectory})
    for _ in range(draw(st.integers(0, 2))):
        target = draw(st.sampled_from(_containers(groups)))
        if isinstance(target, dict) and target:
            key = draw(st.sampled_from(sorted(target)))
            if draw(st.booleans()):
                target[key] = draw(_JSON)
            else:
                del target[key]
        elif isinstance(target, list) and target:
            target[draw(st.integers(0, len(target) - 1))] = draw(_JSON)
    return groups


@pytest.fixture(scope="module")
def pave_fuzz_root(work: Path, pave_root: Path) -> Path:
    root = work / "pave"
    (root / "images").mkdir(parents=True)
    jpeg = next(p for p in sorted((pave_root / "images").iterdir()) if p.suffix == ".jpg")
    shutil.copy(jpeg, root / "images" / "a.jpg")
    shutil.copy(jpeg, root / "images" / "b.jpg")
    return root


@fuzz(500)
@given(document=pave_documents(), gap=st.sampled_from([None, 0.5, 1.0, 10.0]))
def test_fuzz_pave_data_json(
    pave_fuzz_root: Path, work: Path, fuzz_cases: dict[str, int], document: Any, gap: float | None
) -> None:
    from tsfreq.timeline import write_index

    fuzz_cases["pave_data_json"] = fuzz_cases.get("pave_data_json", 0) + 1
    (pave_fuzz_root / "data.json").write_text(json.dumps(document))
    extra = {} if gap is None else {"gap_s": gap}
    try:
        result = index_dataset("pave", pave_fuzz_root, IndexOptions(extra=extra))
    except TsfreqError:
        _count(fuzz_cases, "pave_data_json", "refused")
        return
    _check_timeline(result.timeline)
    _count(fuzz_cases, "pave_data_json", "indexed")
    write_index(result, work / "pave-out", {})  # the index record must be writable (finite, JSON-safe)


# --------------------------------------------------------------------------- nuScenes tables

_NU_TABLES = ("sensor", "calibrated_sensor", "scene", "sample", "sample_data", "ego_pose")
_NU_FIELDS = {
    "sensor": ("token", "channel", "modality"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation", "camera_intrinsic"),
    "scene": ("token", "name"),
    "sample": ("token", "scene_token"),
    "sample_data": ("token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp",
                    "filename", "width", "height"),
    "ego_pose": ("token", "timestamp", "translation", "rotation"),
}
_NU_VALUES = st.one_of(
    _JSON,
    st.sampled_from([0, -1, 2**63, 10**20, 1e999, "1e999", [0, 0, 0, 0], [1e999, 0, 0], [[0, 0, 0]] * 3, "", "../x"]),
)


@pytest.fixture(scope="module")
def nu_fuzz_base(work: Path) -> Path:
    return nuscenes_fixture.generate(work / "nu-base", scenes=2, scene_seconds=1.0, images=False)


@fuzz(100)
@given(
    table=st.sampled_from(_NU_TABLES),
    row=st.integers(0, 30),
    action=st.sampled_from(["perturb", "perturb", "set", "delete", "replace_table", "duplicate"]),
    data=st.data(),
)
def test_fuzz_nuscenes_tables(
    nu_fuzz_base: Path, work: Path, fuzz_cases: dict[str, int], table: str, row: int, action: str,
    data: st.DataObject,
) -> None:
    fuzz_cases["nuscenes_tables"] = fuzz_cases.get("nuscenes_tables", 0) + 1
    root = work / "nu"
    shutil.rmtree(root, ignore_errors=True)
    shutil.copytree(nu_fuzz_base, root)
    path = root / "v1.0-mini" / f"{table}.json"
    records = json.loads(path.read_text())
    row %= max(len(records), 1)
    if action == "replace_table":
        records = data.draw(_JSON)
    elif action == "duplicate" and records:
        records.append(dict(records[row]))
    elif records:
        key = data.draw(st.sampled_from(_NU_FIELDS[table]))
        value = records[row].get(key)
        if action == "delete":
            records[row].pop(key, None)
        elif action == "perturb" and isinstance(value, int):
            records[row][key] = value + data.draw(st.integers(-(10**7), 10**7))
        elif action == "perturb" and isinstance(value, list) and value and not isinstance(value[0], list):
            value[data.draw(st.integers(0, len(value) - 1))] = data.draw(st.floats())
        else:
            records[row][key] = data.draw(_NU_VALUES)
    text = json.dumps(records).replace("Infinity", "1e999")  # JSON has no infinity: write an overflowing literal
    path.write_text(text)
    try:
        result = index_dataset("nuscenes", root)
    except TsfreqError:
        _count(fuzz_cases, "nuscenes_tables", "refused")
        return
    _check_timeline(result.timeline)
    _count(fuzz_cases, "nuscenes_tables", "indexed")
