"""Sample_f: anchors spaced 1/f s along each scene timeline, vectorised over all scenes.

Per scene the grid is ``t0 + phase + k / f`` for k = 0, 1, ... up to the scene's last
frame. Each grid point snaps to the nearest native frame (ties to the earlier frame)
within a tolerance of ``tolerance_factor`` x the scene's median native gap. The default
0.55 lets a grid point midway between two frames still snap (20 Hz on 30 Hz data puts
every other grid point there) while one in the middle of a missing frame does not. Grid
points with no frame within the tolerance are dropped as ``no_native_frame``; a frame
reached by two grid points keeps the first and drops the second as ``duplicate_snap``.

The same nearest-frame rule (:func:`snap_times`) resolves context frames in Valid_m, so
an anchor and its context are found the same way at every frequency.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from tsfreq.errors import OptionError
from tsfreq.lazy import lazy_module

if TYPE_CHECKING:
    import polars as pl
else:
    pl = lazy_module("polars")  # imported on first use (start-up time)

DEFAULT_TOLERANCE_FACTOR = 0.55
NATIVE_RATE_SLACK = 1.02  # millisecond clocks make 30 fps read as up to ~30.3 Hz


@dataclass(frozen=True)
class FrameIndex:
    """The frames of one split, with per-scene extents and snap tolerances.

    ``frames``: row (position in the split's timeline), scene_idx, scene_id, frame, t_us.
    ``scenes``: scene_idx, scene_id, t0, t1, median_gap_us, tolerance_us.
    """

    frames: pl.DataFrame
    scenes: pl.DataFrame
    span_us: int  # width of one scene's slot in the composite snapping key


def build_frame_index(timeline: pl.DataFrame, tolerance_factor: float = DEFAULT_TOLERANCE_FACTOR) -> FrameIndex:
    """Index ``timeline`` (columns scene_id, frame, t_us; any row order) for snapping."""
    if not 0 < tolerance_factor < 1:
        raise OptionError(f"--tolerance: {tolerance_factor} must be in (0, 1) times the native gap")
    frames = timeline.select("scene_id", "frame", "t_us").with_row_index("row").sort("scene_id", "t_us")
    scenes = (
        frames.group_by("scene_id", maintain_order=True)
        .agg(
            t0=pl.col("t_us").first(),
            t1=pl.col("t_us").last(),
            median_gap_us=pl.col("t_us").diff().median().fill_null(0.0),
        )
        .with_row_index("scene_idx")
        .with_columns(tolerance_us=pl.col("median_gap_us") * tolerance_factor)
    )
    frames = frames.join(scenes.select("scene_id", "scene_idx", "t0"), on="scene_id", how="left")
    longest = int(scenes.select((pl.col("t1") - pl.col("t0")).max()).item() or 0) if scenes.height else 0
    return FrameIndex(frames.drop("t0"), scenes, span_us=longest)


def snap_times(index: FrameIndex, queries: pl.DataFrame, margin_us: int) -> pl.DataFrame:
    """Snap query times to the nearest frame of their own scene.

    ``queries`` has ``scene_idx`` and ``q_t_us`` (plus any passthrough columns) and keeps
    its row order. Adds ``row``, ``frame``, ``t_us`` (null where no frame lies within the
    scene's tolerance) and ``snap_error_us`` (frame time minus query time). ``margin_us``
    bounds how far outside its scene's extent any query may fall.
    """
    slot = index.span_us + 2 * margin_us + 1
    scene_t0 = index.scenes.select("scene_idx", "t0", "t1", "tolerance_us")
    frames = (
        index.frames.join(scene_t0.select("scene_idx", "t0"), on="scene_idx")
        .with_columns(key=pl.col("scene_idx").cast(pl.Int64) * slot + (pl.col("t_us") - pl.col("t0")) + margin_us)
        .select("key", "row", "frame", "t_us", f_scene=pl.col("scene_idx"))
        .sort("key")
    )
    q = (
        queries.with_row_index("_q")
        .join(scene_t0, on="scene_idx", how="left")
        .with_columns(
            key=pl.col("scene_idx").cast(pl.Int64) * slot + (pl.col("q_t_us") - pl.col("t0")) + margin_us
        )
        .sort("key")
    )
    prev = frames.rename({c: f"p_{c}" for c in frames.columns if c != "key"}).with_columns(p_key=pl.col("key"))
    nxt = frames.rename({c: f"n_{c}" for c in frames.columns if c != "key"}).with_columns(n_key=pl.col("key"))
    joined = q.join_asof(prev, on="key", strategy="backward").join_asof(nxt, on="key", strategy="forward")
    d_prev = pl.when(pl.col("p_f_scene") == pl.col("scene_idx")).then(pl.col("q_t_us") - pl.col("p_t_us"))
    d_next = pl.when(pl.col("n_f_scene") == pl.col("scene_idx")).then(pl.col("n_t_us") - pl.col("q_t_us"))
    joined = joined.with_columns(d_prev=d_prev, d_next=d_next)
    take_prev = pl.col("d_prev").is_not_null() & (pl.col("d_next").is_null() | (pl.col("d_prev") <= pl.col("d_next")))
    take_next = pl.col("d_next").is_not_null() & ~take_prev
    dist = pl.when(take_prev).then(pl.col("d_prev")).when(take_next).then(pl.col("d_next"))
    within = dist.is_not_null() & (dist.cast(pl.Float64) <= pl.col("tolerance_us"))

    def pick(name: str) -> pl.Expr:
        chosen = pl.when(take_prev).then(pl.col(f"p_{name}")).otherwise(pl.col(f"n_{name}"))
        return pl.when(within).then(chosen)

    out = joined.with_columns(
        row=pick("row"), frame=pick("frame"), t_us=pick("t_us")
    ).with_columns(snap_error_us=pl.col("t_us") - pl.col("q_t_us"))
    keep = [c for c in queries.columns if c not in ("row", "frame", "t_us", "snap_error_us")]
    return out.sort("_q").select(*keep, "row", "frame", "t_us", "snap_error_us", "t0", "t1", "tolerance_us")


def canonical_hz(hz: float) -> str:
    """Frequencies as written in partition names: ``2``, ``7.5``, ``12.25``."""
    text = f"{round(hz, 6):.6f}".rstrip("0").rstrip(".")
    return text


def check_frequency(hz: float, native_hz: float, dataset: str) -> None:
    if not math.isfinite(hz) or hz <= 0:
        raise OptionError(f"--hz: {hz:g} is not a positive frequency")
    if math.isfinite(native_hz) and hz > native_hz * NATIVE_RATE_SLACK:
        raise OptionError(
            f"--hz: {canonical_hz(hz)} Hz is above the native camera rate of {dataset} "
            f"({native_hz:.2f} Hz from the median frame gap); choose at most {math.floor(native_hz * NATIVE_RATE_SLACK)}"
        )


def sample_anchors(
    index: FrameIndex, hz: float, phase_s: float = 0.0, replica: int = 0
) -> tuple[pl.DataFrame, pl.DataFrame]:
    """Sample_f for one frequency and phase: (anchors, dropped grid points).

    anchors: scene_idx, scene_id, row, frame, t_us, grid_t_us, snap_error_us, hz, replica, phase_s.
    dropped: scene_idx, scene_id, grid_t_us, frame, t_us, reason, hz, replica, phase_s.
    """
    if hz <= 0:
        raise OptionError(f"--hz: {hz:g} is not a positive frequency")
    period_us = 1e6 / hz
    if not 0 <= phase_s * 1e6 < period_us + 1e-6:
        raise OptionError(f"--phase: {phase_s:g} s must lie in [0, 1/f) = [0, {1 / hz:g}) s")
    phase_us = phase_s * 1e6
    grid = (
        index.scenes.with_columns(
            n_k=((pl.col("t1") - pl.col("t0") - phase_us) / period_us + 1e-9).floor().cast(pl.Int64) + 1
        )
        .filter(pl.col("n_k") > 0)
        .with_columns(k=pl.int_ranges(0, pl.col("n_k")))
        .explode("k")
        .with_columns(
            q_t_us=(pl.col("t0") + (phase_us + pl.col("k").cast(pl.Float64) * period_us).round(0).cast(pl.Int64))
        )
        .select("scene_idx", "scene_id", "k", "q_t_us")
    )
    snapped = snap_times(index, grid, margin_us=int(period_us) + 1)
    tag = {"hz": pl.lit(hz, pl.Float64), "replica": pl.lit(replica, pl.Int16), "phase_s": pl.lit(phase_s, pl.Float64)}
    snapped = snapped.rename({"q_t_us": "grid_t_us"}).with_columns(**tag)
    missing = snapped.filter(pl.col("row").is_null()).with_columns(reason=pl.lit("no_native_frame"))
    found = snapped.filter(pl.col("row").is_not_null()).with_columns(
        duplicate=pl.col("row").is_duplicated() & (pl.int_range(pl.len()).over("row") > 0)
    )
    duplicate = found.filter(pl.col("duplicate")).with_columns(reason=pl.lit("duplicate_snap"))
    anchors = found.filter(~pl.col("duplicate")).select(
        "scene_idx", "scene_id", "row", "frame", "t_us", "grid_t_us", "snap_error_us", "hz", "replica", "phase_s"
    )
    dropped = pl.concat(
        [
            d.select("scene_idx", "scene_id", "grid_t_us", "frame", "t_us", "reason", "hz", "replica", "phase_s")
            for d in (missing, duplicate)
        ]
    ).sort("scene_idx", "grid_t_us")
    return anchors, dropped


def phase_offsets(hz: float, phase_s: float, phases: int) -> list[float]:
    """``phases`` evenly spaced grid offsets starting at ``phase_s`` (replicas 0..N-1)."""
    if phases < 1:
        raise OptionError(f"--phases: {phases} must be at least 1")
    period = 1.0 / hz
    if not 0 <= phase_s < period:
        raise OptionError(f"--phase: {phase_s:g} s must lie in [0, 1/f) = [0, {period:g}) s")
    return [round((phase_s + k * period / phases) % period, 9) for k in range(phases)]
