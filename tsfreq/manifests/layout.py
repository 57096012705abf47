"""The layout of a manifest folder, formatted and parsed here and nowhere else.

Owns the partition path ``dataset=<d>/model=<m>/split=<s>/hz=<f>`` (frequencies in
:func:`~tsfreq.manifests.sampling.canonical_hz` spelling), the names of the files in a
partition and at the top of ``OUT``, and the listing and ordering of the partitions of a
folder (the timeline folder ``timeline/dataset=<d>`` is named by the core module
:mod:`tsfreq.timeline`, which writes it). Every module that builds, reads, verifies or bundles a manifest folder goes
through these functions, so changing the layout is a change to this module only.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa

from tsfreq.manifests.sampling import canonical_hz
from tsfreq.paths import SAFE_NAME, check_name
from tsfreq.schema import DROPPED, MANIFEST
from tsfreq.timeline import timeline_dir

KEYS = ("dataset", "model", "split", "hz")
"""The partition keys, in path order."""
MANIFEST_FILE = "manifest.parquet"
DROPPED_FILE = "_dropped.parquet"
SIDECAR_FILE = "_manifest.json"
"""The drops and the sidecar start with ``_`` so that Parquet readers pointed at a folder
(pyarrow.dataset, pandas) skip them: a folder reads as its manifest rows only."""
PARQUET_FILES = (MANIFEST_FILE, DROPPED_FILE)
PARTITION_FILES = (MANIFEST_FILE, DROPPED_FILE, SIDECAR_FILE)
"""Every file a partition folder holds."""
RELEASE_FILE = "release.json"

_NAME = SAFE_NAME.pattern.strip("^$")
PARTITION_PATTERN = re.compile(
    rf"^dataset=(?P<dataset>{_NAME})/model=(?P<model>{_NAME})/split=(?P<split>{_NAME})/hz=(?P<hz>{_NAME})$"
)
"""A partition path relative to ``OUT``; every key a :data:`~tsfreq.paths.SAFE_NAME`."""
PARTITION_FILE_PATTERN = (
    rf"dataset={_NAME}/model={_NAME}/split={_NAME}/hz={_NAME}/(" + "|".join(re.escape(f) for f in PARTITION_FILES) + ")"
)
"""A file of a partition, relative to ``OUT`` (a regular-expression fragment, for bundle members)."""


def stored_schema(schema: pa.Schema) -> pa.Schema:
    """``schema`` without the partition keys: the columns a partition's Parquet files hold.

    The keys live in the path only, so every reader that derives them from the path
    (pyarrow.dataset, pandas, Polars, DuckDB with hive partitioning) sees each key once,
    with the type it infers, instead of a path key clashing with an in-file copy.
    """
    return pa.schema([f for f in schema if f.name not in KEYS], metadata=schema.metadata)


MANIFEST_STORED = stored_schema(MANIFEST)
"""What ``manifest.parquet`` holds: :data:`tsfreq.schema.MANIFEST` less the partition keys."""
DROPPED_STORED = stored_schema(DROPPED)
"""What ``_dropped.parquet`` holds: :data:`tsfreq.schema.DROPPED` less the partition keys."""


def with_keys(table: pa.Table, key: PartitionKey, schema: pa.Schema) -> pa.Table:
    """A stored table with its partition keys added back as columns, in ``schema``'s order.

    Columns already in the file (a manifest written before the keys left the files) are kept.
    """
    n = table.num_rows
    values = {"dataset": key.dataset, "model": key.model, "split": key.split}
    columns = {}
    for field in schema:
        if field.name in table.column_names:
            columns[field.name] = table[field.name]
        elif field.name == "hz":
            columns[field.name] = pa.array([key.hz_value] * n, field.type)
        elif field.name in values:
            columns[field.name] = pa.array([values[field.name]] * n, field.type)
    extra = [c for c in table.column_names if c not in columns]
    return pa.table({**columns, **{c: table[c] for c in extra}})


@dataclass(frozen=True)
class PartitionKey:
    """The four keys of one partition; ``hz`` in its canonical spelling (``"7.5"``)."""

    dataset: str
    model: str
    split: str
    hz: str

    def __post_init__(self) -> None:
        for key in KEYS:  # the one place a name becomes a partition folder: never a path of its own
            check_name(getattr(self, key), f"partition key {key}")

    @property
    def path(self) -> str:
        """The partition's folder relative to ``OUT``."""
        return f"dataset={self.dataset}/model={self.model}/split={self.split}/hz={self.hz}"

    @property
    def hz_value(self) -> float:
        return float(self.hz)

    def as_record(self) -> dict[str, str]:
        return {"dataset": self.dataset, "model": self.model, "split": self.split, "hz": self.hz}


def partition_key(dataset: str, model: str, split: str, hz: float | str) -> PartitionKey:
    """The key of a partition; a float ``hz`` is spelled canonically."""
    return PartitionKey(dataset, model, split, hz if isinstance(hz, str) else canonical_hz(hz))


def partition_path(dataset: str, model: str, split: str, hz: float | str) -> str:
    """``dataset=<d>/model=<m>/split=<s>/hz=<f>``."""
    return partition_key(dataset, model, split, hz).path


def parse_partition(rel: str) -> PartitionKey:
    """The keys of a partition path (relative to ``OUT``); ValueError if it is not one."""
    match = PARTITION_PATTERN.match(rel)
    if match is None:
        raise ValueError(f"{rel!r} is not a partition path (dataset=<d>/model=<m>/split=<s>/hz=<f>)")
    return PartitionKey(**match.groupdict())


def is_partition_path(rel: str) -> bool:
    return PARTITION_PATTERN.match(rel) is not None


def dataset_of(rel: str) -> str:
    """The dataset of a partition path."""
    return parse_partition(rel).dataset


def sort_key(rel: str) -> tuple[str, float]:
    """Partitions sorted by path with frequencies in numeric order (a non-numeric hz last)."""
    head, _, hz = rel.rpartition("/hz=")
    try:
        return head, float(hz)
    except ValueError:
        return head, float("inf")


def list_partitions(out: Path) -> list[str]:
    """Partition folders under ``out`` that hold a sidecar (relative paths), in :func:`sort_key` order."""
    found = []
    for sidecar in Path(out).glob(f"dataset=*/model=*/split=*/hz=*/{SIDECAR_FILE}"):
        rel = sidecar.parent.relative_to(out).as_posix()
        if is_partition_path(rel):
            found.append(rel)
    return sorted(found, key=sort_key)


def partition_out(folder: Path) -> Path:
    """The manifest folder ``OUT`` a partition folder sits in (four levels up)."""
    return Path(folder).parents[3]


def timeline_rel(dataset: str) -> str:
    """``timeline/dataset=<d>``: a dataset's timeline folder relative to ``OUT`` (named by :mod:`tsfreq.timeline`)."""
    return timeline_dir(Path(), dataset).as_posix()
