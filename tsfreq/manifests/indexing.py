"""``tsfreq index`` as a library call: a dataset's timeline folder published into OUT, never breaking a build.

:func:`index_into` takes OUT's lock (the one ``build-manifest`` and ``verify`` take),
recovers or removes what an interrupted command left (a killed ``index`` leaves a staging
folder: it is removed here), writes the timeline folder in a stage and publishes it with
the same journalled swap as a build. An OUT that already holds partitions of the dataset is
a build, whose ``timeline/dataset=<d>/`` (with its ``build.json``) the partitions are
hashed against: the timeline is then kept when the new index gives the same timeline, and
the command is refused otherwise, so an ``index`` never leaves a built OUT failing
``verify``.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tsfreq.adapters import IndexOptions
from tsfreq.errors import OptionError
from tsfreq.io import output_errors
from tsfreq.manifests.builder import index_record_options
from tsfreq.manifests.layout import RELEASE_FILE, timeline_rel
from tsfreq.manifests.publish import PublishPlan, locked, new_stage, publish, recover
from tsfreq.records import IndexRecord, ReleaseRecord, read_record
from tsfreq.timeline import IndexResult, write_index


@dataclass
class IndexReport:
    """What :func:`index_into` did: the timeline's ``index.json`` record and notes for the user."""

    record: dict[str, Any]
    notes: list[str] = field(default_factory=list)
    kept: bool = False  # OUT already held a build of this very timeline: nothing was written


def _built_inputs(out: Path, dataset: str) -> dict[str, Any] | None:
    """The inputs ``release.json`` records for ``dataset`` (None: OUT holds no partition of it)."""
    path = out / RELEASE_FILE
    if not path.is_file():
        return None
    release = read_record(path, ReleaseRecord)
    meta = release.get("datasets", {}).get(dataset)
    return meta.get("inputs", {}) if isinstance(meta, dict) else None


def index_into(out: Path, result: IndexResult, options: IndexOptions, command: str = "index") -> IndexReport:
    """Publish ``result`` as ``out/timeline/dataset=<d>/`` (see the module docstring)."""
    out = Path(out)
    rel = timeline_rel(result.dataset)
    with locked(out, command) as lock:
        notes = [*lock.notes, *recover(out)]
        with output_errors(out, "indexing into"):
            stage = new_stage(out)
            try:
                record = write_index(result, stage / rel, index_record_options(options))
                built = _built_inputs(out, result.dataset)
                if built is not None:
                    same = (built.get("timeline_content_hash") == record["timeline_content_hash"]
                            and built.get("fingerprint") == record["fingerprint"])
                    if not same:
                        raise OptionError(
                            f"--out {out}: holds partitions of dataset {result.dataset!r} built from another "
                            f"timeline (content hash {str(built.get('timeline_content_hash'))[:12]}, this index gives "
                            f"{record['timeline_content_hash'][:12]}); replacing it would break that build: index "
                            "into another folder, or rebuild with `tsfreq build-manifest --reindex`")
                    existing = out / rel / "index.json"
                    notes.append(f"{out} already holds a build from this timeline; its {rel} is kept as it is")
                    kept = read_record(existing, IndexRecord) if existing.is_file() else record
                    return IndexReport(kept, notes, kept=True)
                publish(out, stage, PublishPlan(moves=(rel,)))
            finally:
                shutil.rmtree(stage, ignore_errors=True)
    return IndexReport(record, notes)
