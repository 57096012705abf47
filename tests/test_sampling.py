"""Sample_f: grid snapping, ties, gaps, stride equivalence, phases and frequency errors."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from lanes import examples

from tsfreq.errors import OptionError
from tsfreq.manifests.builder import parse_hz
from tsfreq.manifests.sampling import (
    build_frame_index,
    canonical_hz,
    check_frequency,
    phase_offsets,
    sample_anchors,
)


def frames_30fps(n: int, scenes: int = 1, missing: tuple[int, ...] = ()) -> pl.DataFrame:
    """Scenes at 30 fps on a millisecond clock (gaps of 33 and 34 ms)."""
    rows = []
    for s in range(scenes):
        t0 = 1_700_000_000_000_000 + s * 3_600_000_000
        for i in range(n):
            if i in missing:
                continue
            rows.append((f"s{s}", i, t0 + int(round(i * 1000 / 30)) * 1000))
    frame = pl.DataFrame(rows, schema={"scene_id": pl.String, "frame": pl.Int32, "t_us": pl.Int64}, orient="row")
    return frame.with_columns(frame=pl.int_range(pl.len()).over("scene_id").cast(pl.Int32))


@pytest.mark.parametrize("hz,stride", [(15, 2), (10, 3), (6, 5), (5, 6), (3, 10), (2, 15), (30, 1)])
def test_integer_ratio_equals_plain_stride_selection(hz: float, stride: int) -> None:
    frames = frames_30fps(300, scenes=3)
    anchors, dropped = sample_anchors(build_frame_index(frames), hz)
    assert dropped.height == 0
    for scene, group in anchors.group_by("scene_id"):
        expected = frames.filter(pl.col("scene_id") == scene[0])["frame"].to_list()[::stride]
        assert group.sort("t_us")["frame"].to_list() == expected


def test_midway_grid_points_snap_to_the_earlier_frame() -> None:
    frames = frames_30fps(31)
    anchors, _ = sample_anchors(build_frame_index(frames), 20)
    # grid at 0, 50, 100, ... ms; 50 ms lies midway between 33 and 67 ms frames
    assert anchors["frame"].to_list()[:5] == [0, 1, 3, 4, 6]
    gaps = np.diff(anchors["t_us"].to_numpy())
    assert abs(gaps.mean() - 50_000) < 1_000


def test_grid_point_in_a_missing_frame_gap_is_dropped_with_a_reason() -> None:
    frames = frames_30fps(60, missing=(30,))  # frame 30 at 1.000 s is missing
    anchors, dropped = sample_anchors(build_frame_index(frames), 10)
    assert dropped["reason"].to_list() == ["no_native_frame"]
    assert dropped["grid_t_us"][0] - frames["t_us"][0] == 1_000_000
    assert 30 not in anchors["frame"].to_list()
    # the frames either side of the hole are 66 ms apart: no neighbour is borrowed
    assert not set(anchors["t_us"].to_list()) & {int(frames["t_us"][0]) + 967_000, int(frames["t_us"][0]) + 1_033_000}


def test_no_frame_is_used_twice() -> None:
    frames = frames_30fps(300, missing=tuple(range(100, 140, 2)))
    anchors, dropped = sample_anchors(build_frame_index(frames), 29)
    assert anchors["row"].n_unique() == anchors.height
    assert set(dropped["reason"].unique()) <= {"no_native_frame", "duplicate_snap"}


@settings(max_examples=examples(40), deadline=None)
@given(
    hz=st.sampled_from([2.0, 3.0, 4.0, 6.0, 7.5, 8.0, 10.0, 12.0, 15.0, 18.0, 20.0]),
    n=st.integers(min_value=61, max_value=400),
    phase_frac=st.floats(min_value=0.0, max_value=0.99),
)
def test_anchors_follow_the_grid_within_tolerance(hz: float, n: int, phase_frac: float) -> None:
    frames = frames_30fps(n)
    phase = phase_frac / hz
    anchors, dropped = sample_anchors(build_frame_index(frames), hz, phase_s=phase)
    assert (anchors["snap_error_us"].abs() <= 0.55 * 33_000).all()
    assert anchors.height + dropped.height == int(((frames["t_us"][-1] - frames["t_us"][0]) / 1e6 - phase) * hz + 1e-9) + 1
    t = anchors["t_us"].to_numpy()
    assert (np.diff(t) > 0).all()
    if len(t) > 4:
        assert abs(np.diff(t).mean() - 1e6 / hz) / (1e6 / hz) < 0.05


def test_phases_build_shifted_replicas() -> None:
    offsets = phase_offsets(10, 0.0, 3)
    assert offsets == pytest.approx([0.0, 1 / 30, 2 / 30])
    frames = frames_30fps(90)
    index = build_frame_index(frames)
    replicas = [sample_anchors(index, 10, p, r)[0]["frame"].to_list() for r, p in enumerate(offsets)]
    assert replicas[0][:3] == [0, 3, 6] and replicas[1][:3] == [1, 4, 7] and replicas[2][:3] == [2, 5, 8]


@pytest.mark.parametrize("hz", [0.0, -2.0, float("nan")])
def test_non_positive_frequency_is_an_error(hz: float) -> None:
    with pytest.raises(OptionError, match="not a positive frequency"):
        check_frequency(hz, 30.0, "pave")


def test_frequency_above_the_native_rate_is_an_error() -> None:
    with pytest.raises(OptionError, match="above the native camera rate"):
        check_frequency(50.0, 30.3, "pave")
    check_frequency(30.0, 30.3, "pave")


def test_hz_lists_ranges_and_floats() -> None:
    assert parse_hz("2,4,...,20") == [2, 4, 6, 8, 10, 12, 14, 16, 18, 20]
    assert parse_hz("7.5") == [7.5]
    assert parse_hz("8,2,4") == [2, 4, 8]
    assert parse_hz("2.5,5,...,10") == [2.5, 5, 7.5, 10]
    for bad in ("", "a,b", "2,...,20", "2,4,...,19", "0"):
        with pytest.raises(OptionError):
            parse_hz(bad)


def test_frequencies_are_written_canonically() -> None:
    assert [canonical_hz(h) for h in (2.0, 7.5, 12.25, 10.0)] == ["2", "7.5", "12.25", "10"]
