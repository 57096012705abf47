"""Dataset adapters: native files in, one timeline table (and an optional dense pose table) out.

Each dataset lives in its own module, ``tsfreq.adapters.<name>``, exposing

* ``ADAPTER``, an instance of a :class:`tsfreq.adapters.base.Adapter` subclass (the hooks and
  the typed options class; the shared tail lives in the base),
* ``index_dataset(root: Path, options: IndexOptions) -> IndexResult``.

A native dataset's sample generator (the small dataset in its native layout that the
tests and the bundled samples use) lives one layer up, in :mod:`tsfreq.sample_data`.

Modules are imported lazily through :data:`ADAPTERS`, so adding a dataset touches one
place and a missing optional dependency of one adapter does not break the others.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

from tsfreq.errors import OptionError
from tsfreq.schema import CAMERA_ROLES
from tsfreq.timeline import IndexResult

__all__ = ["ADAPTERS", "DatasetInfo", "IndexOptions", "IndexResult", "dataset_info", "index_dataset",
           "input_fingerprint"]


@dataclass(frozen=True)
class DatasetInfo:
    """Static facts about a dataset that the operators and the CLI need."""

    name: str
    nominal_hz: float
    default_sweep_hz: tuple[float, ...]
    camera_roles: tuple[str, ...]  # the full rig, in canonical role order


ADAPTERS: dict[str, DatasetInfo] = {
    "pave": DatasetInfo(
        "pave", 30.0, (2, 4, 6, 8, 10, 12, 15, 18, 20), ("front", "front_left", "front_right", "front_tele")
    ),
    "nuscenes": DatasetInfo(
        "nuscenes",
        12.0,
        (2, 4, 6, 8, 10, 12),
        ("front", "front_left", "front_right", "rear_left", "rear", "rear_right"),
    ),
    "waymo": DatasetInfo(
        "waymo",
        10.0,
        (2, 4, 6, 8, 10),
        ("front", "front_left", "front_right", "side_left", "side_right", "rear_left", "rear", "rear_right"),
    ),
    # a user-written timeline (tsfreq.adapters.timeline); its rig comes from the file (IndexResult.camera_roles)
    "timeline": DatasetInfo("timeline", 10.0, (2, 4, 6, 8, 10), CAMERA_ROLES),
}


@dataclass
class IndexOptions:
    """Options shared by all adapters; adapter-specific ones go in ``extra``."""

    split_file: Path | None = None
    val_fraction: float = 0.2
    workers: int | str = 1  # a count, or "auto" (the adapter decides; WOD-E2E: only where a pool pays)
    on_corrupt: str = "error"  # "error" or "skip"
    extra: dict[str, Any] = field(default_factory=dict)
    follow_symlinks: bool = False  # allow symbolic links below the root whose targets stay inside it

    def __post_init__(self) -> None:
        # a record read back (verify --rebuild) puts every non-shared key into ``extra``
        if "follow_symlinks" in self.extra:
            self.extra = dict(self.extra)
            self.follow_symlinks = bool(self.extra.pop("follow_symlinks"))

    def as_record(self) -> dict[str, Any]:
        """Options as plain JSON values, for manifest sidecars (no absolute paths)."""
        record: dict[str, Any] = {
            "val_fraction": self.val_fraction,
            "on_corrupt": self.on_corrupt,
            "split_file": self.split_file.name if self.split_file else None,
        }
        record.update({k: v for k, v in sorted(self.extra.items())})
        if self.follow_symlinks:  # recorded only when set, so earlier records keep their bytes
            record["follow_symlinks"] = True
        return record


def dataset_info(name: str) -> DatasetInfo:
    """The registered dataset called ``name``, or a clear error listing the known ones."""
    try:
        return ADAPTERS[name]
    except KeyError:
        known = ", ".join(sorted(ADAPTERS))
        raise OptionError(f"--dataset: unknown dataset {name!r}; known datasets: {known}") from None


def adapter_module(name: str) -> ModuleType:
    """Import ``tsfreq.adapters.<name>`` (the reader)."""
    dataset_info(name)
    return importlib.import_module(f"tsfreq.adapters.{name}")



def index_dataset(name: str, root: Path, options: IndexOptions | None = None) -> IndexResult:
    """Read the native dataset ``name`` under ``root`` into a timeline."""
    module = adapter_module(name)
    result: IndexResult = module.index_dataset(Path(root), options or IndexOptions())
    return result


def input_fingerprint(name: str, root: Path, options: IndexOptions | None = None) -> dict[str, Any]:
    """The input fingerprint ``index_dataset`` would store in ``index.json``, without reading frames.

    Cheap next to indexing (PAVE: data.json hash and an image listing; nuScenes: table and
    CAN-file hashes; WOD-E2E: each record's 16 framing bytes), so a builder can tell a stale
    stored timeline from a current one.
    """
    fingerprint: dict[str, Any] = adapter_module(name).ADAPTER.input_fingerprint(Path(root), options or IndexOptions())
    return fingerprint
