"""build-manifest as a library call: timeline -> Sample_f -> Valid_m -> partitions.

The train split is built at every requested frequency; the val split once, at the
highest frequency (or ``val_hz``), so every training frequency is evaluated on the same
anchors. Everything is computed and written into a staging folder first; partitions
replace earlier ones in ``out`` only when the whole build has succeeded.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from tsfreq import __version__
from tsfreq.adapters import IndexOptions, dataset_info, index_dataset
from tsfreq.errors import OptionError
from tsfreq.hashing import content_hash_parquet
from tsfreq.io import PartitionWriter, atomic_write_json, file_sha256, replace_dir, staging_dir
from tsfreq.manifests.assemble import assemble
from tsfreq.manifests.contracts import Contract, resolve_contracts
from tsfreq.manifests.sampling import (
    DEFAULT_TOLERANCE_FACTOR,
    build_frame_index,
    canonical_hz,
    check_frequency,
    phase_offsets,
    sample_anchors,
)
from tsfreq.manifests.validity import evaluate_frames
from tsfreq.schema import DROPPED, MANIFEST, MANIFEST_SCHEMA_VERSION, TIMELINE_SCHEMA_VERSION
from tsfreq.timeline import native_rate_hz, timeline_dir, write_index

TRAIN, VAL = "train", "val"


def parse_hz(text: str) -> list[float]:
    """``2,4,8``, ``7.5`` and the range form ``2,4,...,20`` (step from the first two)."""
    parts = [p.strip() for p in text.split(",") if p.strip()]
    values: list[float] = []
    for i, part in enumerate(parts):
        if part in ("...", "…"):
            if len(values) < 2 or i != len(parts) - 2:
                raise OptionError(f"--hz {text!r}: the range form is 'a,b,...,z' (two values, '...', a last value)")
            continue
        try:
            values.append(float(part))
        except ValueError:
            raise OptionError(f"--hz {text!r}: {part!r} is not a number") from None
    if "..." in parts or "…" in parts:
        first, second, last = values[0], values[1], values[-1]
        step = second - first
        if step <= 0 or last < second:
            raise OptionError(f"--hz {text!r}: the range must increase")
        count = int(round((last - first) / step))
        if abs(first + count * step - last) > 1e-9:
            raise OptionError(f"--hz {text!r}: {last:g} is not reached in steps of {step:g} from {first:g}")
        values = [round(first + k * step, 9) for k in range(count + 1)]
    if not values:
        raise OptionError("--hz: no frequency given")
    for hz in values:
        if not np.isfinite(hz) or hz <= 0:
            raise OptionError(f"--hz: {hz:g} is not a positive frequency")
    return sorted(set(values))


@dataclass
class BuildOptions:
    dataset: str
    hz: list[float]
    out: Path
    root: Path | None = None  # None: the bundled sample
    models: list[str] | None = None
    phase_s: float = 0.0
    phases: int = 1
    val_hz: float | None = None
    tolerance_factor: float = DEFAULT_TOLERANCE_FACTOR
    contracts_file: Path | None = None
    index: IndexOptions = field(default_factory=IndexOptions)
    chunk_frames: int = 50_000  # scenes are processed in chunks of about this many frames

    def as_record(self) -> dict[str, Any]:
        """The options that define the build (no absolute paths)."""
        return {
            "dataset": self.dataset,
            "hz": [canonical_hz(h) for h in self.hz],
            "models": self.models,
            "phase_s": self.phase_s,
            "phases": self.phases,
            "val_hz": canonical_hz(self.val_hz) if self.val_hz else None,
            "tolerance_factor": self.tolerance_factor,
            "contracts_file": self.contracts_file.name if self.contracts_file else None,
            "source": "bundled-sample" if self.root is None else "root",
            "index": self.index.as_record(),
        }


@dataclass
class PartitionSummary:
    path: str
    dataset: str
    model: str
    split: str
    hz: str
    rows: int
    dropped_rows: int
    content_hash: str
    dropped_by_reason: dict[str, int]


@dataclass
class BuildReport:
    out: Path
    dataset: str
    native_hz: float
    frames: int
    scenes: int
    skipped: dict[str, int]
    partitions: list[PartitionSummary]


def partition_path(dataset: str, model: str, split: str, hz: float) -> str:
    return f"dataset={dataset}/model={model}/split={split}/hz={canonical_hz(hz)}"


def _resolve_root(options: BuildOptions) -> Path:
    if options.root is not None:
        return options.root
    from tsfreq.sample_data import bundled_root

    return bundled_root(options.dataset)


def _split_plan(options: BuildOptions) -> dict[str, list[float]]:
    val_hz = options.val_hz if options.val_hz is not None else max(options.hz)
    return {TRAIN: list(options.hz), VAL: [val_hz]}


def build_manifests(options: BuildOptions, progress: Any = None) -> BuildReport:
    """Build every partition of one dataset into ``options.out`` (see module docstring)."""
    info = dataset_info(options.dataset)
    contracts = resolve_contracts(options.models, options.contracts_file)
    if options.phases < 1:
        raise OptionError(f"--phases: {options.phases} must be at least 1")
    if not options.hz:
        raise OptionError("--hz: no frequency given")
    root = _resolve_root(options)
    result = index_dataset(options.dataset, root, options.index)
    timeline = result.timeline
    native = native_rate_hz(timeline)
    plan = _split_plan(options)
    for hz in sorted({h for hzs in plan.values() for h in hzs}):
        check_frequency(hz, native, options.dataset)
        phase_offsets(hz, options.phase_s, options.phases)

    out = Path(options.out)
    summaries: list[PartitionSummary] = []
    with staging_dir(out) as stage:
        index_record = write_index(result, stage / "timeline", {"index": options.index.as_record()})
        atomic_write_json(stage / "timeline" / "build.json", options.as_record())
        inputs = {
            "dataset": options.dataset,
            "fingerprint": result.fingerprint,
            "timeline_content_hash": index_record["timeline_content_hash"],
        }
        writers: dict[str, tuple[PartitionWriter, PartitionWriter]] = {}
        partitions: list[tuple[str, Contract, float, str]] = []
        for split, hz_list in plan.items():
            for contract in contracts:
                for hz in hz_list:
                    rel = partition_path(options.dataset, contract.name, split, hz)
                    folder = stage / "partitions" / rel
                    writers[rel] = (
                        PartitionWriter(folder / "manifest.parquet", MANIFEST),
                        PartitionWriter(folder / "dropped.parquet", DROPPED),
                    )
                    partitions.append((rel, contract, hz, split))
        try:
            splits = pl.from_arrow(timeline.select(["split"]))
            assert isinstance(splits, pl.DataFrame)
            for split, hz_list in plan.items():
                split_tl = timeline.filter(pa.array((splits["split"] == split).to_numpy()))
                for chunk in scene_chunks(split_tl, options.chunk_frames):
                    _build_chunk(chunk, split, hz_list, contracts, options, result.camera_roles or info.camera_roles, result.poses, writers)
        finally:
            for manifest_writer, dropped_writer in writers.values():
                manifest_writer.close()
                dropped_writer.close()
        for rel, contract, hz, split in partitions:
            summary = _finish_partition(stage / "partitions" / rel, rel, options, contract, hz, split, inputs)
            summaries.append(summary)
            if progress is not None:
                progress(summary)
        _publish(stage, out, options.dataset)
    write_release(out)
    return BuildReport(
        out=out,
        dataset=options.dataset,
        native_hz=native,
        frames=timeline.num_rows,
        scenes=index_record["scenes"],
        skipped=dict(result.skipped),
        partitions=summaries,
    )


def scene_chunks(timeline: pa.Table, max_frames: int) -> list[pa.Table]:
    """Contiguous slices of whole scenes with at most ``max_frames`` frames (one scene may exceed it).

    Sample_f and Valid_m act on each scene independently, so chunking changes neither
    which anchors are kept nor their content; it bounds memory for datasets of any size.
    """
    if timeline.num_rows == 0:
        return []
    scenes = pl.from_arrow(timeline.select(["scene_id"]))
    assert isinstance(scenes, pl.DataFrame)
    sizes = scenes.group_by("scene_id", maintain_order=True).len()["len"].to_numpy()
    chunks, start, length = [], 0, 0
    for size in sizes.tolist():
        if length and length + size > max_frames:
            chunks.append(timeline.slice(start, length))
            start, length = start + length, 0
        length += size
    chunks.append(timeline.slice(start, length))
    return chunks


def iter_scene_chunks_parquet(path: Path, max_frames: int) -> Iterator[pa.Table]:
    """Whole-scene chunks of a timeline.parquet read row group by row group.

    The timeline is sorted by scene, so a scene straddling a row-group boundary is carried
    over to the next chunk; memory stays at about one chunk plus one row group.
    """
    parquet = pq.ParquetFile(path)
    pending: list[pa.Table] = []
    pending_rows = 0
    for group in range(parquet.num_row_groups):
        pending.append(parquet.read_row_group(group))
        pending_rows += pending[-1].num_rows
        if pending_rows < max_frames:
            continue
        table = pa.concat_tables(pending)
        last_scene = table["scene_id"][-1]
        tail_start = int(pc.index(table["scene_id"], last_scene).as_py())
        if tail_start == 0:  # one scene fills the whole buffer: keep reading
            continue
        yield from scene_chunks(table.slice(0, tail_start), max_frames)
        pending, pending_rows = [table.slice(tail_start)], table.num_rows - tail_start
    if pending_rows:
        yield from scene_chunks(pa.concat_tables(pending), max_frames)


def _build_chunk(
    chunk: pa.Table, split: str, hz_list: list[float], contracts: list[Contract], options: BuildOptions,
    rig: tuple[str, ...], poses: pa.Table | None, writers: dict[str, tuple[PartitionWriter, PartitionWriter]],
) -> None:
    frame_df = pl.from_arrow(chunk.select(["scene_id", "frame", "t_us"]))
    assert isinstance(frame_df, pl.DataFrame)
    index = build_frame_index(frame_df, options.tolerance_factor)
    sampled = {}
    for hz in hz_list:
        parts = [
            sample_anchors(index, hz, phase, replica)
            for replica, phase in enumerate(phase_offsets(hz, options.phase_s, options.phases))
        ]
        sampled[hz] = (pl.concat([p[0] for p in parts]), pl.concat([p[1] for p in parts]))
    for contract in contracts:
        validity = evaluate_frames(chunk, index, contract, rig, poses)
        for hz in hz_list:
            anchors, dropped_grid = sampled[hz]
            manifest, dropped = assemble(chunk, anchors, dropped_grid, validity, contract.name, split, chunk["dataset"][0].as_py() if chunk.num_rows else options.dataset)
            manifest_writer, dropped_writer = writers[partition_path(options.dataset, contract.name, split, hz)]
            manifest_writer.write(manifest)
            dropped_writer.write(dropped)


def _finish_partition(
    folder: Path, rel: str, options: BuildOptions, contract: Contract, hz: float, split: str, inputs: dict[str, Any],
) -> PartitionSummary:
    dropped = pq.read_table(folder / "dropped.parquet", columns=["reason"])
    reasons = pl.from_arrow(dropped)
    assert isinstance(reasons, pl.DataFrame)
    by_reason = {r: int(c) for r, c in reasons.group_by("reason").len().sort("reason").iter_rows()}
    rows = pq.ParquetFile(folder / "manifest.parquet").metadata.num_rows
    mhash = content_hash_parquet(folder / "manifest.parquet")
    record = {
        "tsfreq_version": __version__,
        "manifest_schema_version": MANIFEST_SCHEMA_VERSION,
        "timeline_schema_version": TIMELINE_SCHEMA_VERSION,
        "partition": {"dataset": options.dataset, "model": contract.name, "split": split, "hz": canonical_hz(hz)},
        "rows": rows,
        "dropped_rows": dropped.num_rows,
        "dropped_by_reason": by_reason,
        "content_hash": mhash,
        "dropped_content_hash": content_hash_parquet(folder / "dropped.parquet"),
        "files": {
            "manifest.parquet": file_sha256(folder / "manifest.parquet"),
            "dropped.parquet": file_sha256(folder / "dropped.parquet"),
        },
        "options": options.as_record(),
        "contract": contract.as_record(),
        "inputs": inputs,
    }
    atomic_write_json(folder / "manifest.json", record)
    return PartitionSummary(rel, options.dataset, contract.name, split, canonical_hz(hz), rows,
                            dropped.num_rows, mhash, by_reason)


def _publish(stage: Path, out: Path, dataset: str) -> None:
    """Replace this dataset's timeline and partitions in ``out`` with the staged ones."""
    import shutil

    replace_dir(stage / "timeline", timeline_dir(out, dataset))
    old = out / f"dataset={dataset}"
    if old.exists():
        shutil.rmtree(old)
    replace_dir(stage / "partitions" / f"dataset={dataset}", old)


_PARTITION = re.compile(r"^dataset=[^/]+/model=[^/]+/split=[^/]+/hz=[^/]+$")


def list_partitions(out: Path) -> list[str]:
    """Partition folders under ``out`` (relative paths), sorted with frequencies in numeric order."""
    found = []
    for sidecar in out.glob("dataset=*/model=*/split=*/hz=*/manifest.json"):
        rel = sidecar.parent.relative_to(out).as_posix()
        if _PARTITION.match(rel):
            found.append(rel)

    def key(rel: str) -> tuple[str, float]:
        head, hz = rel.rsplit("/hz=", 1)
        try:
            return head, float(hz)
        except ValueError:
            return head, float("inf")

    return sorted(found, key=key)


def write_release(out: Path) -> dict[str, Any]:
    """Rewrite ``out/release.json`` from every partition sidecar present in ``out``."""
    import json

    partitions = []
    datasets: dict[str, Any] = {}
    for rel in list_partitions(out):
        sidecar_path = out / rel / "manifest.json"
        sidecar = json.loads(sidecar_path.read_text())
        partitions.append(
            {
                "path": rel,
                **sidecar["partition"],
                "rows": sidecar["rows"],
                "dropped_rows": sidecar["dropped_rows"],
                "content_hash": sidecar["content_hash"],
                "dropped_content_hash": sidecar["dropped_content_hash"],
                "files": {**sidecar["files"], "manifest.json": file_sha256(sidecar_path)},
            }
        )
        name = sidecar["partition"]["dataset"]
        if name not in datasets:
            build_path = timeline_dir(out, name) / "build.json"
            datasets[name] = {
                "inputs": sidecar["inputs"],
                "build": json.loads(build_path.read_text()) if build_path.is_file() else None,
            }
    release = {
        "tsfreq_version": __version__,
        "manifest_schema_version": MANIFEST_SCHEMA_VERSION,
        "datasets": datasets,
        "partitions": partitions,
    }
    atomic_write_json(out / "release.json", release)
    return release
