"""The PAVE reader against the native-layout fixture and against malformed inputs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from tsfreq.adapters import IndexOptions, index_dataset
from tsfreq.adapters.pave_fixture import DRIVES
from tsfreq.errors import InputError
from tsfreq.jpeg import jpeg_file_size as jpeg_size


@pytest.fixture(scope="module")
def timeline(pave_root: Path) -> pl.DataFrame:
    frame = pl.from_arrow(index_dataset("pave", pave_root).timeline)
    assert isinstance(frame, pl.DataFrame)
    return frame


def test_drives_are_recovered_by_time_continuity_and_the_long_gap_splits_one(timeline: pl.DataFrame) -> None:
    # four drives, one of which has a 1.5 s hole: five scenes
    assert timeline["scene_id"].n_unique() == len(DRIVES) + 1


def test_millisecond_clock_gives_33_and_34_ms_gaps(timeline: pl.DataFrame) -> None:
    gaps = timeline.select(pl.col("t_us").diff().over("scene_id")).drop_nulls().to_series()
    common = set(gaps.value_counts().filter(pl.col("count") > 10)["t_us"].to_list())
    assert common == {33_000, 34_000}


def test_frames_numbered_in_time_order(timeline: pl.DataFrame) -> None:
    check = timeline.group_by("scene_id").agg(
        ok=(pl.col("frame").diff().drop_nulls() == 1).all() & (pl.col("t_us").diff().drop_nulls() > 0).all()
    )
    assert check["ok"].all()


def test_both_key_layouts_give_commands(timeline: pl.DataFrame) -> None:
    assert set(timeline["command"].unique()) == {"straight", "left", "right"}
    assert (timeline["command_source"] == "driver_intent").all()


def test_missing_image_files_leave_the_camera_out_and_are_counted(pave_root: Path) -> None:
    result = index_dataset("pave", pave_root)
    assert result.skipped["image_file_missing"] > 0
    data = json.loads((pave_root / "data.json").read_bytes())
    listed = sum(len(g["frames"]) for g in data)
    present = sum(len(c) for c in result.timeline["cameras"].to_pylist())
    assert listed - present == result.skipped["image_file_missing"]


def test_camera_entries_point_at_real_jpegs(timeline: pl.DataFrame, pave_root: Path) -> None:
    cams = timeline.select(pl.col("cameras").explode()).unnest("cameras")
    assert set(cams["role"].unique()) == {"front", "front_tele", "front_left", "front_right"}
    row = cams.row(0, named=True)
    assert jpeg_size(pave_root / row["uri"]) == (row["width"], row["height"])


def test_trajectory_is_split_at_the_frame_and_heading_is_relative(timeline: pl.DataFrame) -> None:
    row = timeline.row(40, named=True)
    past = [p["dt_s"] for p in row["past"]]
    future = [p["dt_s"] for p in row["future"]]
    assert max(past) <= 0 < min(future)
    assert past == sorted(past) and future == sorted(future)
    nearest = min(row["past"] + row["future"], key=lambda p: abs(p["dt_s"]))
    assert abs(nearest["heading"]) < 0.05
    assert abs(nearest["x"]) < 1.0


def test_ego_state_is_the_trajectory_at_the_frame_time(timeline: pl.DataFrame) -> None:
    speed = timeline["speed"].to_numpy()
    assert np.isfinite(speed).all()
    assert 4.0 < float(np.median(speed)) < 16.0


def _copy(root: Path, tmp: Path) -> Path:
    dst = tmp / "PAVE_copy"
    shutil.copytree(root, dst)
    return dst


def test_malformed_json_names_the_file(pave_root: Path, tmp_path: Path) -> None:
    root = tmp_path / "bad"
    root.mkdir()
    (root / "data.json").write_text('[{"framegroup_id": "a", ')
    with pytest.raises(InputError, match=r"data\.json: not valid JSON"):
        index_dataset("pave", root)


def test_record_with_bad_timestamp_names_the_record(pave_root: Path, tmp_path: Path) -> None:
    root = tmp_path / "bad"
    root.mkdir()
    records = json.loads((pave_root / "data.json").read_bytes())[:3]
    records[2]["timestamp"] = "noon"
    (root / "data.json").write_text(json.dumps(records))
    with pytest.raises(InputError, match=r"record 2 \(framegroup_id=.*timestamp"):
        index_dataset("pave", root)


def test_record_missing_frames_is_an_error(pave_root: Path, tmp_path: Path) -> None:
    root = tmp_path / "bad"
    root.mkdir()
    records = json.loads((pave_root / "data.json").read_bytes())[:2]
    del records[1]["frames"]
    (root / "data.json").write_text(json.dumps(records))
    with pytest.raises(InputError, match=r"record 1 .*missing 'frames'"):
        index_dataset("pave", root)


@pytest.mark.parametrize("name", ["../escape.jpg", "/etc/passwd", "images/../../x.jpg"])
def test_image_names_that_escape_the_root_are_rejected(pave_root: Path, tmp_path: Path, name: str) -> None:
    root = tmp_path / "bad"
    root.mkdir()
    records = json.loads((pave_root / "data.json").read_bytes())[:2]
    records[0]["frames"][0]["image_name"] = name
    (root / "data.json").write_text(json.dumps(records))
    with pytest.raises(InputError, match="escapes the dataset root"):
        index_dataset("pave", root)


def test_missing_root_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="dataset root not found"):
        index_dataset("pave", tmp_path / "nope")


def test_gap_threshold_option_changes_drive_recovery(pave_root: Path) -> None:
    loose = index_dataset("pave", pave_root, IndexOptions(extra={"gap_s": 5.0})).timeline
    tight = index_dataset("pave", pave_root, IndexOptions(extra={"gap_s": 0.05})).timeline
    assert len(set(loose["scene_id"].to_pylist())) == len(DRIVES)
    assert len(set(tight["scene_id"].to_pylist())) > len(DRIVES) + 1


def test_split_file_assigns_and_counts_unlisted(pave_root: Path, tmp_path: Path) -> None:
    scenes = sorted(set(index_dataset("pave", pave_root).timeline["scene_id"].to_pylist()))
    split_file = tmp_path / "splits.json"
    split_file.write_text(json.dumps({"train": scenes[:3], "val": scenes[3:4]}))
    result = index_dataset("pave", pave_root, IndexOptions(split_file=split_file))
    assert result.skipped["scenes_not_in_split_file"] == len(scenes) - 4
    got = dict(zip(result.timeline["scene_id"].to_pylist(), result.timeline["split"].to_pylist(), strict=True))
    assert {got[s] for s in scenes[:3]} == {"train"} and got[scenes[3]] == "val"
