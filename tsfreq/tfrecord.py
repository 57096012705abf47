"""TFRecord shards read with positional reads, and a minimal protobuf wire-format codec.

Why positional reads: a WOD-E2E record is ~1.6 MB, of which more than 98% is JPEG payload
that indexing never needs. :class:`ShardFile` serves reads from a small read-ahead window
and jumps (``os.pread``) wherever the caller asks, so a walker over the protobuf structure
reads record headers, tags and the small messages it decodes, and steps over every
length-delimited payload it does not want without reading it. The absolute byte range of
each skipped payload is known, so a loader can later read just those bytes.

TFRecord framing (little-endian, repeated to the end of the file)::

    uint64 length | uint32 masked_crc32c(length) | data | uint32 masked_crc32c(data)

CRC policy, and why there are two modes: the length CRC is always checked (12 bytes, and a
wrong length would derail every later record). The data CRC covers the whole payload, JPEGs
included, so checking it means reading every byte: ``crc="full"`` does that (one sequential
read per record, then decoding from memory); ``crc="header"`` (the indexing default) reads
only the 4-byte stored data CRC, which still fingerprints the payload as its writer saw it
(see :attr:`TFRecordReader.framing_digest`). A record whose data is corrupt but whose
structure still parses passes ``crc="header"`` unnoticed; verify with ``crc="full"``.

The wire decoder is generic (no schema): :func:`iter_fields` walks a message held in
memory, :func:`walk_fields` walks one through any :class:`ByteSource`, and
:func:`repeated_floats` accepts packed and unpacked encodings alike. The encoder half
(:func:`field_varint` and friends, :func:`encode_record`) exists for fixtures and tests.
"""

from __future__ import annotations

import hashlib
import os
import struct
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import NamedTuple, Protocol

import crc32c
import numpy as np

from tsfreq.errors import InputError
from tsfreq.paths import open_regular

HEADER_BYTES = 12  # uint64 length + uint32 masked CRC of the length
FOOTER_BYTES = 4  # uint32 masked CRC of the data
DEFAULT_READAHEAD = 1024
CRC_MODES = ("header", "full")

_MASK_DELTA = 0xA282EAD8
_U32 = 0xFFFFFFFF
_LENGTH_HEADER = struct.Struct("<QI")
_U32_LE = struct.Struct("<I")
_U64_LE = struct.Struct("<Q")
_F32_LE = struct.Struct("<f")
_F64_LE = struct.Struct("<d")

WIRE_VARINT = 0
WIRE_FIXED64 = 1
WIRE_LEN = 2
WIRE_FIXED32 = 5
_FIXED_SIZE = {WIRE_FIXED64: 8, WIRE_FIXED32: 4}
_MAX_HEAD = 15  # longest tag (5 bytes) + longest fixed value (8) or length varint (10, capped)


# --------------------------------------------------------------------------- CRC-32C


def masked_crc32c(data: bytes | memoryview) -> int:
    """TFRecord's masked CRC-32C (Castagnoli) of ``data``."""
    crc = crc32c.crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & _U32) + _MASK_DELTA) & _U32


def encode_record(data: bytes) -> bytes:
    """Frame ``data`` as one TFRecord (length, length CRC, data, data CRC)."""
    length = _U64_LE.pack(len(data))
    return length + _U32_LE.pack(masked_crc32c(length)) + data + _U32_LE.pack(masked_crc32c(data))


# --------------------------------------------------------------------------- errors


class WireFormatError(InputError, ValueError):
    """A protobuf message does not parse; ``position`` is the absolute byte position at fault.

    An :class:`InputError` (the project's error type), and a ``ValueError`` for callers that
    treat it as a bad value.
    """

    def __init__(self, position: int, reason: str) -> None:
        super().__init__(f"byte {position}: {reason}")
        self.position = position
        self.reason = reason

    def __reduce__(self) -> tuple[type, tuple[int, str]]:
        return (type(self), (self.position, self.reason))


class CorruptRecordError(InputError):
    """A TFRecord is corrupt or truncated; the message names the shard and the byte offset.

    ``resumable`` says whether the next record's position is still known (a bad payload CRC
    or an unparsable payload) or not (a bad length header, a truncated shard), which decides
    how much ``on_corrupt="skip"`` can salvage.
    """

    def __init__(self, message: str, offset: int = -1, resumable: bool = False) -> None:
        super().__init__(message)
        self.offset = offset
        self.resumable = resumable

    def __reduce__(self) -> tuple[type, tuple[str, int, bool]]:
        return (type(self), (str(self), self.offset, self.resumable))


# --------------------------------------------------------------------------- byte sources


class ByteSource(Protocol):
    """Anything that returns exactly ``n`` bytes at absolute position ``pos``."""

    def read(self, pos: int, n: int) -> bytes | memoryview: ...


class BufferSource:
    """Bytes already in memory, addressed with absolute positions (``base`` is the first)."""

    def __init__(self, data: bytes | memoryview, base: int = 0) -> None:
        self._view = memoryview(data)
        self.base = base

    def read(self, pos: int, n: int) -> memoryview:
        start = pos - self.base
        if start < 0 or n < 0 or start + n > len(self._view):
            raise WireFormatError(pos, f"read of {n} bytes runs past the end of the data")
        return self._view[start : start + n]


class ShardFile:
    """A file read only through ``os.pread`` (a URL: byte-range requests) with a small read-ahead window.

    A read inside the current window costs nothing; any other read fetches
    ``max(n, readahead)`` bytes at ``pos``. Sequential small reads (tags, headers) are thus
    batched, while a jump over a JPEG never touches its bytes. ``bytes_read`` and ``reads``
    count what really came from the file.
    """

    def __init__(self, path: Path | str, readahead: int = DEFAULT_READAHEAD) -> None:
        from tsfreq.storage import REMOTE_READAHEAD, RangeFile, is_url, location

        self.path = Path(path)
        self.readahead = readahead
        self._fd = -1
        self._remote: RangeFile | None = None
        if is_url(path):  # a shard in object storage: byte-range requests, in windows worth a request
            self._remote = RangeFile(str(location(path)))
            self.readahead = max(readahead, REMOTE_READAHEAD)
            self.size = self._remote.size
        else:
            try:
                self._fd = open_regular(os.fspath(self.path))  # never blocks on a FIFO
            except ValueError as exc:
                raise InputError(f"{self.path}: {exc}") from None
            self.size = os.fstat(self._fd).st_size
        self.bytes_read = 0
        self.reads = 0
        self._window = memoryview(b"")
        self._start = 0
        self._end = 0

    def read(self, pos: int, n: int) -> bytes | memoryview:
        if self._start <= pos and pos + n <= self._end:
            at = pos - self._start
            return self._window[at : at + n]
        return self.read_exact(pos, n, self.readahead)

    def read_exact(self, pos: int, n: int, readahead: int = 0) -> memoryview:
        """Fetch ``max(n, readahead)`` bytes (capped at the file end) and make them the window."""
        if pos < 0 or n < 0 or pos + n > self.size:
            raise WireFormatError(pos, f"read of {n} bytes runs past the end of the file ({self.size} bytes)")
        want = min(max(n, readahead), self.size - pos)
        data = self._remote.pread(want, pos) if self._remote is not None else os.pread(self._fd, want, pos)
        self.bytes_read += len(data)
        self.reads += 1
        if len(data) < n:
            raise WireFormatError(pos, f"short read: {len(data)} of {n} bytes")
        self._window = memoryview(data)
        self._start, self._end = pos, pos + len(data)
        return self._window[:n]

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> ShardFile:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, value: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


# --------------------------------------------------------------------------- framing


class Record(NamedTuple):
    """One TFRecord: ``offset`` of its 12-byte header, payload ``length``, and where to read it.

    The payload spans ``[data_offset, data_offset + length)`` in ``source`` coordinates,
    which are always absolute shard positions.
    """

    offset: int
    length: int
    source: ByteSource

    @property
    def data_offset(self) -> int:
        return self.offset + HEADER_BYTES

    @property
    def data_end(self) -> int:
        return self.offset + HEADER_BYTES + self.length


class TFRecordReader:
    """Iterate a shard's records, checking framing and CRCs (see the module docstring).

    With ``on_corrupt="skip"`` framing failures are collected in :attr:`corrupt` instead of
    raised: a bad payload CRC skips that record, while a bad
    length header or a truncation ends the shard there (nothing after it can be located).
    ``name`` is how the shard is named in messages (a path relative to the dataset root).
    """

    def __init__(
        self,
        shard: ShardFile,
        name: str,
        crc: str = "header",
        on_corrupt: str = "error",
    ) -> None:
        if crc not in CRC_MODES:
            raise ValueError(f"crc must be one of {CRC_MODES}, not {crc!r}")
        self.shard = shard
        self.name = name
        self.crc = crc
        self.on_corrupt = on_corrupt
        self.corrupt: list[CorruptRecordError] = []
        self.records = 0
        self._digest = hashlib.sha256()

    @property
    def framing_digest(self) -> str:
        """sha256 over every record's (length, stored data CRC): a payload fingerprint read in 16 bytes."""
        return self._digest.hexdigest()

    def error(self, offset: int, reason: str, resumable: bool) -> CorruptRecordError:
        return CorruptRecordError(
            f"{self.name}: corrupt TFRecord at byte offset {offset}: {reason}", offset, resumable
        )

    def __iter__(self) -> Iterator[Record]:
        pos, size = 0, self.shard.size
        while pos < size:
            try:
                record = self._frame(pos)
            except CorruptRecordError as exc:
                if self.on_corrupt != "skip":
                    raise
                self.corrupt.append(exc)
                if not exc.resumable:
                    return
                pos = self._next_offset(pos)
                continue
            self.records += 1
            yield record
            if self.crc == "header":
                footer = self.shard.read(record.data_end, FOOTER_BYTES)
                self._digest.update(_LENGTH_HEADER.pack(record.length, _U32_LE.unpack(footer)[0]))
            pos = record.data_end + FOOTER_BYTES

    def _next_offset(self, pos: int) -> int:
        (length,) = _U64_LE.unpack(self.shard.read(pos, 8))
        return int(pos + HEADER_BYTES + length + FOOTER_BYTES)

    def _frame(self, pos: int) -> Record:
        left = self.shard.size - pos
        if left < HEADER_BYTES:
            raise self.error(pos, f"truncated record header ({left} of {HEADER_BYTES} bytes)", False)
        header = self.shard.read(pos, HEADER_BYTES)
        length, length_crc = _LENGTH_HEADER.unpack(header)
        if masked_crc32c(header[:8]) != length_crc:
            raise self.error(pos, "length header CRC mismatch", False)
        end = pos + HEADER_BYTES + length + FOOTER_BYTES
        if end > self.shard.size:
            raise self.error(
                pos,
                f"record of {length} bytes overruns the end of the shard ({self.shard.size} bytes)",
                False,
            )
        if self.crc == "header":
            return Record(pos, length, self.shard)
        body = self.shard.read_exact(pos + HEADER_BYTES, length + FOOTER_BYTES)
        data = body[:length]
        (stored,) = _U32_LE.unpack(body[length:])
        self._digest.update(_LENGTH_HEADER.pack(length, stored))
        if masked_crc32c(data) != stored:
            raise self.error(pos, "payload CRC mismatch", True)
        return Record(pos, length, BufferSource(data, pos + HEADER_BYTES))


# --------------------------------------------------------------------------- wire decoding


class WireField(NamedTuple):
    """One protobuf field occurrence.

    ``value`` is the varint value, the raw little-endian bits of a fixed32/fixed64 value (see
    :func:`as_float`, :func:`as_double`), or the payload length of a length-delimited field.
    ``offset`` is where the value or payload starts and ``length`` how many bytes it takes,
    so a length-delimited payload is ``[offset, offset + length)`` and was not read.
    """

    number: int
    wire_type: int
    value: int
    offset: int
    length: int


def decode_varint(buf: bytes | memoryview, pos: int, end: int) -> tuple[int, int]:
    """The varint at ``buf[pos:]`` (not past ``end``) and the position after it."""
    result = shift = 0
    while pos < end:
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if byte < 0x80:
            return result, pos
        shift += 7
        if shift >= 70:
            raise WireFormatError(pos, "varint longer than 10 bytes")
    raise WireFormatError(pos, "truncated varint")


def _field_at(buf: bytes | memoryview, pos: int, end: int, base: int) -> tuple[WireField, int]:
    """Parse the field starting at ``buf[pos]``; positions in the result are ``base``-shifted.

    One-byte tags, values and lengths (nearly all of them) take a fast path without a call.
    """
    if pos < end and buf[pos] < 0x80:
        key, at = buf[pos], pos + 1
    else:
        try:
            key, at = decode_varint(buf, pos, end)
        except WireFormatError as exc:
            raise WireFormatError(base + pos, f"bad field tag ({exc.reason})") from None
    number, wire_type = key >> 3, key & 7
    if number == 0:
        raise WireFormatError(base + pos, "field number 0")
    if wire_type in (WIRE_VARINT, WIRE_LEN):
        if at < end and buf[at] < 0x80:
            value, after = buf[at], at + 1
        else:
            try:
                value, after = decode_varint(buf, at, end)
            except WireFormatError as exc:
                raise WireFormatError(base + at, f"field {number}: {exc.reason}") from None
        if wire_type == WIRE_VARINT:
            return WireField(number, wire_type, value, base + at, after - at), after
        return WireField(number, wire_type, value, base + after, value), after + value
    size = _FIXED_SIZE.get(wire_type)
    if size is None:
        raise WireFormatError(base + pos, f"field {number}: unsupported wire type {wire_type}")
    if at + size > end:
        raise WireFormatError(base + at, f"field {number}: truncated fixed{size * 8} value")
    value = int.from_bytes(buf[at : at + size], "little")
    return WireField(number, wire_type, value, base + at, size), at + size


def iter_fields(buf: bytes | memoryview, start: int = 0, end: int | None = None) -> Iterator[WireField]:
    """Walk the message in ``buf[start:end]``; offsets in the fields index ``buf``."""
    stop = len(buf) if end is None else end
    pos = start
    while pos < stop:
        field, pos = _field_at(buf, pos, stop, 0)
        if pos > stop:
            raise WireFormatError(
                field.offset, f"field {field.number} overruns its message by {pos - stop} bytes"
            )
        yield field


def walk_fields(source: ByteSource, start: int, end: int) -> Iterator[WireField]:
    """Walk the message at absolute ``[start, end)`` of ``source``, never reading a payload.

    Each step reads at most 15 bytes (tag and value or length); a length-delimited field
    only reports its payload range, so skipping it costs nothing. Read the payload with
    ``source.read(field.offset, field.length)`` or walk into it with another call.
    """
    pos = start
    while pos < end:
        head = source.read(pos, min(_MAX_HEAD, end - pos))
        field, used = _field_at(head, 0, len(head), pos)
        after = pos + used
        if after > end:
            raise WireFormatError(
                field.offset, f"field {field.number} overruns its message by {after - end} bytes"
            )
        pos = after
        yield field


def group_fields(
    buf: bytes | memoryview, start: int = 0, end: int | None = None
) -> dict[int, list[WireField]]:
    """All fields of an in-memory message grouped by number, each list in wire order."""
    groups: dict[int, list[WireField]] = {}
    for field in iter_fields(buf, start, end):
        groups.setdefault(field.number, []).append(field)
    return groups


def as_float(bits: int) -> float:
    """A fixed32 field's raw bits as an IEEE float."""
    return float(_F32_LE.unpack(_U32_LE.pack(bits))[0])


def as_double(bits: int) -> float:
    """A fixed64 field's raw bits as an IEEE double."""
    return float(_F64_LE.unpack(_U64_LE.pack(bits))[0])


def as_int64(value: int) -> int:
    """A varint as a two's-complement int64 (int32/int64 fields; negative values take 10 bytes)."""
    value &= (1 << 64) - 1
    return value - (1 << 64) if value >> 63 else value


def repeated_floats(buf: bytes | memoryview, fields: Iterable[WireField], kind: str = "f") -> np.ndarray:
    """Values of a repeated ``float`` (``kind="f"``) or ``double`` (``"d"``) field, as float64.

    Accepts packed chunks (one length-delimited field holding many values) and unpacked
    values (one fixed32/fixed64 field each), mixed in any order, as the protobuf parsing
    rules require. ``fields`` carry offsets into ``buf`` (from :func:`iter_fields`).
    """
    if kind not in ("f", "d"):
        raise ValueError(f"kind must be 'f' or 'd', not {kind!r}")
    size, fixed = (4, WIRE_FIXED32) if kind == "f" else (8, WIRE_FIXED64)
    dtype, bits_dtype = np.dtype(f"<f{size}"), np.dtype(f"<u{size}")
    chunks: list[np.ndarray] = []
    singles: list[int] = []
    for field in fields:
        if field.wire_type == fixed:
            singles.append(field.value)
            continue
        if field.wire_type != WIRE_LEN:
            raise WireFormatError(
                field.offset, f"field {field.number}: wire type {field.wire_type} for a {kind} list"
            )
        if field.length % size:
            raise WireFormatError(
                field.offset, f"field {field.number}: packed length {field.length} not a multiple of {size}"
            )
        if singles:
            chunks.append(np.array(singles, dtype=bits_dtype).view(dtype))
            singles = []
        chunks.append(np.frombuffer(buf, dtype=dtype, count=field.length // size, offset=field.offset))
    if singles:
        chunks.append(np.array(singles, dtype=bits_dtype).view(dtype))
    if not chunks:
        return np.empty(0, dtype=np.float64)
    return np.concatenate(chunks).astype(np.float64)


def read_string(buf: bytes | memoryview, field: WireField) -> str:
    """A length-delimited field's payload as UTF-8 text."""
    if field.wire_type != WIRE_LEN:
        raise WireFormatError(
            field.offset, f"field {field.number}: expected a string, got wire type {field.wire_type}"
        )
    try:
        return bytes(buf[field.offset : field.offset + field.length]).decode("utf-8")
    except UnicodeDecodeError:
        raise WireFormatError(field.offset, f"field {field.number}: not valid UTF-8") from None


# --------------------------------------------------------------------------- wire encoding


def encode_varint(value: int) -> bytes:
    """Varint bytes of ``value`` (negative values as 10-byte two's complement, like int64)."""
    if value < 0:
        value &= (1 << 64) - 1
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _key(number: int, wire_type: int) -> bytes:
    return encode_varint((number << 3) | wire_type)


def field_varint(number: int, value: int) -> bytes:
    """An int32/int64/uint/bool/enum field."""
    return _key(number, WIRE_VARINT) + encode_varint(int(value))


def field_bytes(number: int, payload: bytes) -> bytes:
    """A length-delimited field: bytes, string or an encoded sub-message."""
    return _key(number, WIRE_LEN) + encode_varint(len(payload)) + payload


def field_string(number: int, text: str) -> bytes:
    return field_bytes(number, text.encode("utf-8"))


def field_double(number: int, value: float) -> bytes:
    return _key(number, WIRE_FIXED64) + _F64_LE.pack(value)


def field_float(number: int, value: float) -> bytes:
    return _key(number, WIRE_FIXED32) + _F32_LE.pack(value)


def field_repeated(
    number: int, values: Sequence[float] | np.ndarray, kind: str = "f", packed: bool = True
) -> bytes:
    """A repeated float (``kind="f"``) or double (``"d"``) field, packed or one field per value."""
    array = np.asarray(values, dtype="<f4" if kind == "f" else "<f8")
    if packed:
        return field_bytes(number, array.tobytes()) if array.size else b""
    wire_type = WIRE_FIXED32 if kind == "f" else WIRE_FIXED64
    key = _key(number, wire_type)
    width = array.itemsize
    raw = array.tobytes()
    return b"".join(key + raw[i : i + width] for i in range(0, len(raw), width))
