"""Waymo Open Motion ``Scenario`` records: read (and, for fixtures, write) with tfrecord.py's wire codec.

Only what the toy study uses is decoded (shared/docs/formats.md, Waymo Open Motion):
timestamps, tracks with their object states, the SDC index, the current time index and
the map features that are polylines (lanes, road lines, road edges) or polygons
(crosswalks, speed bumps, driveways). Other fields (dynamic map states, objects of
interest, tracks to predict) are skipped unread. Proto3 leaves fields at their default
value off the wire, so a missing number reads as 0 (or False), as protobuf would.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tsfreq.errors import InputError
from tsfreq.tfrecord import (
    WIRE_FIXED32,
    WIRE_FIXED64,
    WIRE_LEN,
    ShardFile,
    TFRecordReader,
    WireField,
    WireFormatError,
    as_double,
    as_float,
    as_int64,
    encode_record,
    field_bytes,
    field_double,
    field_float,
    field_repeated,
    field_string,
    field_varint,
    iter_fields,
    read_string,
    repeated_floats,
)

# Scenario
F_TIMESTAMPS, F_TRACKS, F_SCENARIO_ID, F_SDC, F_MAP, F_CURRENT = 1, 2, 5, 6, 8, 10
# Track
F_TRACK_ID, F_TRACK_TYPE, F_STATES = 1, 2, 3
# ObjectState: field number -> column
STATE_FIELDS = {2: "x", 3: "y", 4: "z", 5: "length", 6: "width", 7: "height", 8: "heading", 9: "vx", 10: "vy"}
STATE_DOUBLES = frozenset({2, 3, 4})
F_VALID = 11
STATE_COLUMNS = ("x", "y", "z", "length", "width", "height", "heading", "vx", "vy")
# MapFeature: field number -> kind; where each kind keeps its points
MAP_KINDS = {3: "lane", 4: "road_line", 5: "road_edge", 7: "stop_sign", 8: "crosswalk", 9: "speed_bump",
             10: "driveway"}
MAP_KIND_NUMBER = {v: k for k, v in MAP_KINDS.items()}
POINTS_FIELD = {"lane": 8, "road_line": 2, "road_edge": 2, "crosswalk": 1, "speed_bump": 1, "driveway": 1}
TYPE_FIELD = {"lane": 2, "road_line": 1, "road_edge": 1}


@dataclass
class Track:
    """One object's states over the scenario's steps: ``states`` [T, 9] (STATE_COLUMNS), ``valid`` [T]."""

    id: int
    object_type: int
    states: np.ndarray
    valid: np.ndarray


@dataclass
class MapFeature:
    """A lane, road line, road edge, crosswalk, ...: its points [N, 3] (x, y, z)."""

    id: int
    kind: str
    points: np.ndarray
    type: int = 0


@dataclass
class Scenario:
    scenario_id: str
    timestamps: np.ndarray  # [T] seconds
    tracks: list[Track]
    map_features: list[MapFeature] = field(default_factory=list)
    sdc_track_index: int = 0
    current_time_index: int = 0

    @property
    def sdc(self) -> Track:
        return self.tracks[self.sdc_track_index]


# --------------------------------------------------------------------------- decoding


def _fields(buf: memoryview, f: WireField) -> dict[int, list[WireField]]:
    groups: dict[int, list[WireField]] = {}
    for sub in iter_fields(buf, f.offset, f.offset + f.length):
        groups.setdefault(sub.number, []).append(sub)
    return groups


def _scalar(f: WireField) -> float:
    if f.wire_type == WIRE_FIXED64:
        return as_double(f.value)
    if f.wire_type == WIRE_FIXED32:
        return as_float(f.value)
    raise WireFormatError(f.offset, f"field {f.number}: expected a float or double, got wire type {f.wire_type}")


def _state(buf: memoryview, f: WireField) -> tuple[list[float], bool]:
    values = [0.0] * len(STATE_COLUMNS)
    valid = False
    for sub in iter_fields(buf, f.offset, f.offset + f.length):
        if sub.number == F_VALID:
            valid = bool(sub.value)
        elif sub.number in STATE_FIELDS:
            values[sub.number - 2] = _scalar(sub)
    return values, valid


def _track(buf: memoryview, f: WireField) -> Track:
    groups = _fields(buf, f)
    rows, valid = [], []
    for sf in groups.get(F_STATES, []):
        values, ok = _state(buf, sf)
        rows.append(values)
        valid.append(ok)
    track_id = as_int64(groups[F_TRACK_ID][-1].value) if F_TRACK_ID in groups else 0
    kind = int(groups[F_TRACK_TYPE][-1].value) if F_TRACK_TYPE in groups else 0
    states = np.array(rows, dtype=np.float64).reshape(-1, len(STATE_COLUMNS))
    return Track(track_id, kind, states, np.array(valid, dtype=bool))


def _points(buf: memoryview, fields: list[WireField]) -> np.ndarray:
    out = np.zeros((len(fields), 3))
    for i, pf in enumerate(fields):
        for sub in iter_fields(buf, pf.offset, pf.offset + pf.length):
            if 1 <= sub.number <= 3:
                out[i, sub.number - 1] = _scalar(sub)
    return out


def _map_feature(buf: memoryview, f: WireField) -> MapFeature | None:
    groups = _fields(buf, f)
    feature_id = as_int64(groups[1][-1].value) if 1 in groups else 0
    for number, kind in MAP_KINDS.items():
        if number not in groups:
            continue
        body = groups[number][-1]
        if kind == "stop_sign":  # a position, not a polyline: the toy does not draw it
            return None
        inner = _fields(buf, body)
        points = _points(buf, inner.get(POINTS_FIELD[kind], []))
        type_number = TYPE_FIELD.get(kind)
        kind_type = int(inner[type_number][-1].value) if type_number and type_number in inner else 0
        return MapFeature(feature_id, kind, points, kind_type)
    return None


def decode_scenario(data: bytes | memoryview) -> Scenario:
    """One serialized ``Scenario`` message -> :class:`Scenario` (raises WireFormatError if it does not parse)."""
    buf = memoryview(data)
    groups: dict[int, list[WireField]] = {}
    for f in iter_fields(buf):
        groups.setdefault(f.number, []).append(f)
    timestamps = repeated_floats(buf, groups.get(F_TIMESTAMPS, []), "d")
    tracks = [_track(buf, f) for f in groups.get(F_TRACKS, []) if f.wire_type == WIRE_LEN]
    features = [m for f in groups.get(F_MAP, []) if (m := _map_feature(buf, f)) is not None]
    scenario_id = read_string(buf, groups[F_SCENARIO_ID][-1]) if F_SCENARIO_ID in groups else ""
    sdc = as_int64(groups[F_SDC][-1].value) if F_SDC in groups else 0
    current = as_int64(groups[F_CURRENT][-1].value) if F_CURRENT in groups else 0
    return Scenario(scenario_id, timestamps, tracks, features, int(sdc), int(current))


def read_scenarios(path: Path) -> Iterator[Scenario]:
    """Every ``Scenario`` of a TFRecord shard, CRC-checked; a bad record raises an error naming shard and offset."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such scenario file")
    with ShardFile(path) as shard:
        for record in TFRecordReader(shard, str(path), crc="full"):
            data = record.source.read(record.data_offset, record.length)
            try:
                scenario = decode_scenario(data)
            except WireFormatError as exc:
                raise InputError(f"{path}: record at byte {record.offset} is not a Scenario ({exc})") from None
            if not scenario.tracks or not 0 <= scenario.sdc_track_index < len(scenario.tracks):
                raise InputError(f"{path}: scenario {scenario.scenario_id!r} has no SDC track "
                                 f"(index {scenario.sdc_track_index} of {len(scenario.tracks)} tracks)")
            yield scenario


# --------------------------------------------------------------------------- encoding (fixtures)


def _encode_state(values: np.ndarray, valid: bool) -> bytes:
    parts = []
    for number, column in STATE_FIELDS.items():
        value = float(values[STATE_COLUMNS.index(column)])
        if value != 0.0:
            parts.append(field_double(number, value) if number in STATE_DOUBLES else field_float(number, value))
    if valid:
        parts.append(field_varint(F_VALID, 1))
    return b"".join(parts)


def _encode_points(number: int, points: np.ndarray) -> bytes:
    return b"".join(field_bytes(number, field_double(1, p[0]) + field_double(2, p[1]) + field_double(3, p[2]))
                    for p in points)


def encode_scenario(scenario: Scenario) -> bytes:
    """Serialize ``scenario`` as a ``Scenario`` message (the fields :func:`decode_scenario` reads)."""
    parts = [field_repeated(F_TIMESTAMPS, scenario.timestamps, "d")]
    for track in scenario.tracks:
        body = field_varint(F_TRACK_ID, track.id) + field_varint(F_TRACK_TYPE, track.object_type)
        body += b"".join(field_bytes(F_STATES, _encode_state(s, bool(v)))
                         for s, v in zip(track.states, track.valid, strict=True))
        parts.append(field_bytes(F_TRACKS, body))
    parts.append(field_string(F_SCENARIO_ID, scenario.scenario_id))
    parts.append(field_varint(F_SDC, scenario.sdc_track_index))
    for feature in scenario.map_features:
        inner = b""
        if feature.kind in TYPE_FIELD and feature.type:
            inner += field_varint(TYPE_FIELD[feature.kind], feature.type)
        inner += _encode_points(POINTS_FIELD[feature.kind], feature.points)
        body = field_varint(1, feature.id) + field_bytes(MAP_KIND_NUMBER[feature.kind], inner)
        parts.append(field_bytes(F_MAP, body))
    parts.append(field_varint(F_CURRENT, scenario.current_time_index))
    return b"".join(parts)


def write_scenarios(path: Path, scenarios: list[Scenario]) -> Path:
    """Write ``scenarios`` as one TFRecord shard (atomically)."""
    from tsfreq.io import atomic_write_bytes

    atomic_write_bytes(Path(path), b"".join(encode_record(encode_scenario(s)) for s in scenarios))
    return Path(path)
