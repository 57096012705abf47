"""Assemble manifest and dropped tables from Sample_f anchors and Valid_m frame results.

The tables are in their stored schemas (:data:`~tsfreq.manifests.layout.MANIFEST_STORED`,
:data:`~tsfreq.manifests.layout.DROPPED_STORED`): the partition keys (dataset, model,
split, hz) are in the partition's path, not in its files.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from tsfreq.lazy import lazy_module
from tsfreq.manifests.layout import DROPPED_STORED, MANIFEST_STORED
from tsfreq.manifests.validity import FrameValidity

if TYPE_CHECKING:
    import polars as pl
else:
    pl = lazy_module("polars")  # imported on first use (start-up time)

_BASE_COLUMNS = (
    "dataset", "split", "scene_id", "frame", "t_us", "source_id", "command", "command_source",
    "speed", "vx", "vy", "ax", "ay", "x", "y", "yaw",
)


def assemble(
    timeline: pa.Table, anchors: pl.DataFrame, sampling_dropped: pl.DataFrame, validity: FrameValidity,
    model: str, split: str, dataset: str,
) -> tuple[pa.Table, pa.Table]:
    """(manifest, dropped) for one (model, split, hz) from anchors over ``timeline`` rows."""
    anchors = anchors.sort("scene_idx", "t_us", "replica")
    rows = anchors["row"].to_numpy().astype(np.int64)
    reasons = validity.reason[rows] if len(rows) else np.zeros(0, dtype=object)
    ok = validity.valid[rows] if len(rows) else np.zeros(0, dtype=bool)
    kept_rows = pa.array(rows[ok], pa.int64())
    kept = anchors.filter(pl.Series(ok))
    base = timeline.select(list(_BASE_COLUMNS)).take(kept_rows)
    content = validity.content.take(kept_rows)
    sample_id = pc.binary_join_element_wise(
        pa.array([dataset] * len(kept_rows), pa.string()), base["scene_id"], pc.cast(base["t_us"], pa.string()), "/"
    )
    columns: dict[str, pa.Array | pa.ChunkedArray] = {"sample_id": sample_id}
    for name in ("replica", "phase_s", "grid_t_us", "snap_error_us"):
        columns[name] = kept[name].to_arrow()
    for name in base.column_names:
        columns[name] = base[name]
    for name in content.column_names:
        columns[name] = content[name]
    manifest = pa.table({f.name: columns[f.name] for f in MANIFEST_STORED}).cast(MANIFEST_STORED)

    invalid = anchors.filter(pl.Series(~ok)).with_columns(
        reason=pl.Series(reasons[~ok].tolist(), dtype=pl.String),
        detail=pl.Series(validity.detail[rows[~ok]].tolist() if (~ok).any() else [], dtype=pl.String),
    )
    sampled = sampling_dropped.with_columns(
        detail=pl.when(pl.col("reason") == "no_native_frame")
        .then(pl.lit("no native frame within the snap tolerance"))
        .otherwise(pl.lit("frame already taken by an earlier grid point")),
    )
    cols = ["scene_idx", "scene_id", "grid_t_us", "frame", "t_us", "reason", "detail", "hz", "replica", "phase_s"]
    dropped_df = pl.concat([invalid.select(cols), sampled.select(cols)], how="vertical_relaxed").sort(
        "scene_idx", "grid_t_us", "replica"
    )
    dropped = pa.table(
        {
            "scene_id": dropped_df["scene_id"].to_arrow(),
            "replica": dropped_df["replica"].to_arrow(),
            "phase_s": dropped_df["phase_s"].to_arrow(),
            "grid_t_us": dropped_df["grid_t_us"].to_arrow(),
            "frame": dropped_df["frame"].to_arrow(),
            "t_us": dropped_df["t_us"].to_arrow(),
            "reason": dropped_df["reason"].to_arrow(),
            "detail": dropped_df["detail"].to_arrow(),
        }
    ).cast(DROPPED_STORED)
    return manifest, dropped
