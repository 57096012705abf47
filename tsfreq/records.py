"""Typed schemas of every JSON record tsfreq reads back, and one bounded reader for them.

A record read back (``release.json``, a partition sidecar, ``index.json``, ``build.json``,
the lock, a codebook header) may come from a downloaded or shared folder, so it is parsed
like raw input: at most :data:`MAX_RECORD_BYTES` bytes, nested at most :data:`MAX_DEPTH`
levels, and validated by one pydantic model per record kind. Any violation is one
:class:`~tsfreq.errors.InputError` (exit 2) of the form ``FILE: field X: expected ..., got
...``, never a ``KeyError``/``AttributeError``/``RecursionError`` traceback further on.

The models type the fields tsfreq reads and allow others (records of a newer tsfreq
with more fields still read); :func:`read_record` returns the validated JSON value itself,
so callers keep reading plain dicts whose types are now known.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Annotated, Any, TypeVar

from pydantic import AfterValidator as After
from pydantic import BaseModel, ConfigDict, Field, StrictInt, StrictStr, ValidationError

from tsfreq.errors import InputError
from tsfreq.paths import SAFE_NAME

MAX_RECORD_BYTES = 64 * 1024 * 1024
"""The largest record read (an index.json of nuScenes trainval is well under 1 MiB)."""
MAX_DEPTH = 32
"""The deepest nesting of objects and lists any record may have (tsfreq writes at most 6)."""
MAX_ITEMS = 200_000
"""The most partitions, files or list items one record may list."""

M = TypeVar("M", bound=BaseModel)


def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError("a finite number")
    return value


Sha256 = Annotated[StrictStr, Field(pattern=r"^[0-9a-f]{64}$")]
SafeName = Annotated[StrictStr, Field(pattern=SAFE_NAME.pattern)]
Count = Annotated[StrictInt, Field(ge=0)]
Number = Annotated[float, After(_finite)]  # strict: ints pass, bools and strings do not
Text = Annotated[StrictStr, Field(max_length=4096)]
Json = Any  # free-form values (fingerprints, options): bounded by the reader's depth and size only


class Record(BaseModel):
    """Common settings: unknown fields allowed, nothing coerced (``"3"`` is not 3)."""

    model_config = ConfigDict(extra="allow", strict=True, frozen=True)


class PartitionEntry(Record):
    path: Annotated[StrictStr, Field(max_length=1024)]
    dataset: SafeName
    model: SafeName
    split: SafeName
    hz: SafeName
    rows: Count
    dropped_rows: Count
    content_hash: Sha256
    dropped_content_hash: Sha256 | None = None
    files: Annotated[dict[SafeName | Annotated[StrictStr, Field(pattern=r"^_[a-z.]{1,32}$")], Sha256],
                     Field(max_length=16)]


class DatasetEntry(Record):
    build: dict[str, Json] | None = None
    files: Annotated[dict[StrictStr, Sha256], Field(max_length=16)] = {}
    inputs: dict[str, Json] = {}


class ReleaseRecord(Record):
    """``OUT/release.json``."""

    partitions: Annotated[list[PartitionEntry], Field(max_length=MAX_ITEMS)] = []
    datasets: Annotated[dict[SafeName, DatasetEntry], Field(max_length=4096)] = {}
    tsfreq_version: Text | None = None
    manifest_schema_version: StrictInt | None = None


class PartitionKeys(Record):
    dataset: SafeName
    model: SafeName
    split: SafeName
    hz: SafeName


class ContractRecord(Record):
    name: SafeName


class SidecarRecord(Record):
    """``<partition>/_manifest.json``; a hand-written one may leave out everything but the keys."""

    partition: PartitionKeys
    rows: Count | None = None
    dropped_rows: Count | None = None
    content_hash: Sha256 | None = None
    dropped_content_hash: Sha256 | None = None
    content_hash_version: StrictInt | None = None
    files: Annotated[dict[StrictStr, Sha256], Field(max_length=16)] = {}
    dropped_by_reason: dict[StrictStr, Count] | None = None
    contract: ContractRecord | None = None
    options: dict[str, Json] | None = None
    inputs: dict[str, Json] | None = None
    tsfreq_version: Text | None = None


class IndexedWith(Record):
    """``index.json``'s ``options``: the index options, and the split file's sha256 where one was given."""

    index: dict[str, Json] = {}
    split_file_sha256: Sha256 | None = None


class IndexRecord(Record):
    """``timeline/dataset=<d>/index.json`` (written by ``tsfreq index`` and every build)."""

    dataset: SafeName
    frames: Count
    scenes: Count
    native_rate_hz: Annotated[Number, Field(gt=0)]
    timeline_content_hash: Sha256
    content_hash_version: StrictInt | None = None
    timeline_schema_version: StrictInt | None = None
    tsfreq_version: Text | None = None
    fingerprint: Json = None
    skipped: dict[StrictStr, Count] = {}
    notes: Annotated[list[StrictStr], Field(max_length=10_000)] = []
    options: IndexedWith = IndexedWith()
    files: Annotated[dict[StrictStr, Sha256], Field(max_length=16)] = {}
    poses: Count | None = None
    poses_content_hash: Sha256 | None = None
    camera_roles: Annotated[list[SafeName], Field(max_length=64)] | None = None


class IndexOptionsRecord(Record):
    on_corrupt: StrictStr | None = None
    split_file: StrictStr | None = None
    val_fraction: Number | None = None


class BuildRecord(Record):
    """``timeline/dataset=<d>/build.json`` and a sidecar's ``options``: the options of one build."""

    dataset: SafeName
    hz: Annotated[list[SafeName], Field(min_length=1, max_length=256)]
    val_hz: SafeName | Number | None = None
    models: Annotated[list[SafeName], Field(max_length=2048)] | None = None
    phase_s: Number = 0.0
    phases: Annotated[StrictInt, Field(ge=1, le=64)] = 1
    tolerance_factor: Number = 0.55
    source: Text = ""
    root: Text | None = None
    contracts_file: Text | None = None
    index: IndexOptionsRecord = IndexOptionsRecord()


class LockRecord(Record):
    """``OUT/.tsfreq.lock``: who holds the folder."""

    pid: StrictInt
    host: Text
    started: Text | None = None
    command: Text | None = None
    token: Text
    argv: list[StrictStr] = []


class CodebookHeader(Record):
    """The JSON header of a trajectory codebook (``tsfreq.codebook`` in its Parquet metadata)."""

    format: Text
    tokens: Count
    content_hash: Sha256
    future_step_s: Number
    sub_step_s: Number
    box_m: Annotated[list[Number], Field(min_length=2, max_length=2)]
    tokens_requested: Count | None = None
    mode: Text | None = None
    options: dict[str, Json] = {}


# --------------------------------------------------------------------------- reading


def _depth(value: Any, limit: int) -> int:
    """The nesting depth of a JSON value (iteratively, so a deep value cannot overflow the stack)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, level = stack.pop()
        if isinstance(item, dict | list):
            deepest = max(deepest, level)
            if deepest > limit:
                return deepest
            children = item.values() if isinstance(item, dict) else item
            stack.extend((child, level + 1) for child in children if isinstance(child, dict | list))
    return deepest


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number (tsfreq records hold finite numbers only)")


def load_json(source: Path | bytes | str, origin: str | None = None, max_bytes: int = MAX_RECORD_BYTES,
              max_depth: int = MAX_DEPTH) -> Any:
    """One JSON value from a file (or bytes), bounded in size and depth; InputError naming ``origin`` otherwise."""
    where = origin or str(source)
    if isinstance(source, Path):
        try:
            with open(source, "rb") as handle:
                data = handle.read(max_bytes + 1)
        except FileNotFoundError:
            raise InputError(f"{where}: not found") from None
        except IsADirectoryError:
            raise InputError(f"{where}: is a folder, not a JSON record") from None
        except OSError as exc:
            raise InputError(f"{where}: cannot be read ({exc.strerror or exc})") from None
    else:
        data = source.encode() if isinstance(source, str) else source
    if len(data) > max_bytes:
        raise InputError(f"{where}: larger than {max_bytes:,} bytes, the most a record may be")
    try:
        value = json.loads(data, parse_constant=_no_constant)
    except RecursionError:
        raise InputError(f"{where}: nested deeper than {max_depth} levels") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"{where}: not valid JSON ({exc})") from None
    if _depth(value, max_depth) > max_depth:
        raise InputError(f"{where}: nested deeper than {max_depth} levels")
    return value


def _shown(value: Any) -> str:
    text = f"{type(value).__name__} {value!r}" if not isinstance(value, dict | list) else type(value).__name__
    return text if len(text) <= 80 else text[:77] + "..."


def describe_validation(origin: str, error: ValidationError) -> str:
    """``FILE: field X: expected ..., got ...`` for the first problem (and how many more there are)."""
    problems = error.errors(include_url=False)
    first = problems[0]
    field = ".".join(str(part) for part in first["loc"]) or "(the record)"
    expected = first["msg"]
    for lead in ("Input should be ", "Value error, ", "String should "):
        if expected.startswith(lead):
            expected = expected[len(lead):]
    if first["type"] == "missing":
        expected, got = "a value", "nothing (the field is missing)"
    else:
        got = _shown(first.get("input"))
    more = f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
    return f"{origin}: field {field}: expected {expected}, got {got}{more}"


def check_record(model: type[M], value: Any, origin: str) -> M:
    """``value`` validated as ``model``; InputError ``FILE: field X: expected ..., got ...`` otherwise."""
    if not isinstance(value, dict):
        raise InputError(f"{origin}: expected a JSON object, got {_shown(value)}")
    try:
        return model.model_validate(value)
    except ValidationError as exc:
        raise InputError(describe_validation(origin, exc)) from None


def read_record(path: Path, model: type[BaseModel], origin: str | None = None,
                max_bytes: int = MAX_RECORD_BYTES) -> dict[str, Any]:
    """The JSON object at ``path``, bounded and validated as ``model`` (returned as the plain dict)."""
    where = origin or os.fspath(path)
    value = load_json(Path(path), where, max_bytes)
    check_record(model, value, where)
    return value


def parse_record(data: bytes | str, model: type[BaseModel], origin: str,
                 max_bytes: int = MAX_RECORD_BYTES) -> dict[str, Any]:
    """Like :func:`read_record`, for bytes already read (a remote file)."""
    value = load_json(data, origin, max_bytes)
    check_record(model, value, origin)
    return value
