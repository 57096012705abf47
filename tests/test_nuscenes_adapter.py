"""nuScenes adapter: frames, gaps, poses, ego state, commands, splits, errors, and the devkit cross-check.

Everything reads the generated native layout (tsfreq.adapters.nuscenes_fixture), whose quirks
are the real ones: dropped sweeps, per-camera offsets, interleaved lidar/radar poses, a camera
missing for a stretch, CAN-bus files for some scenes only. Expectations are computed from the
raw JSON independently of the adapter (brute-force distance matrices, np.interp), and the
cross-check reads the same tables with nuscenes-devkit's own ``NuScenes`` class.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from lanes import examples

from tsfreq.adapters import IndexOptions, IndexResult, nuscenes, nuscenes_fixture
from tsfreq.adapters.base import digest_name, file_digest
from tsfreq.errors import InputError, OptionError
from tsfreq.hashing import content_hash
from tsfreq.schema import POSES, TIMELINE
from tsfreq.splits import default_splits

TOLERANCE_US = 1e6 / 24
ROLE_OF_CHANNEL = nuscenes.CHANNEL_ROLES


# --------------------------------------------------------------------------- fixtures and helpers


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return nuscenes_fixture.generate(tmp_path_factory.mktemp("nuscenes"))


@pytest.fixture(scope="module")
def indexed(root: Path) -> IndexResult:
    return nuscenes.index_dataset(root, IndexOptions())


@pytest.fixture(scope="module")
def plans() -> dict[str, nuscenes_fixture.ScenePlan]:
    return {p.name: p for p in nuscenes_fixture.plan_scenes(4, 15.0)}


def load(root: Path, table: str, version: str = "v1.0-mini") -> list[dict[str, Any]]:
    records: list[dict[str, Any]] = json.loads((root / version / f"{table}.json").read_text())
    return records


@pytest.fixture(scope="module")
def records(root: Path) -> pl.DataFrame:
    """Every sample_data record with its channel, modality, scene name and ego pose, from the raw JSON."""
    sensor = {s["token"]: s for s in load(root, "sensor")}
    channel = {c["token"]: sensor[c["sensor_token"]] for c in load(root, "calibrated_sensor")}
    scene_name = {s["token"]: s["name"] for s in load(root, "scene")}
    scene_of_sample = {s["token"]: scene_name[s["scene_token"]] for s in load(root, "sample")}
    pose = {p["token"]: p for p in load(root, "ego_pose")}
    rows = [
        {
            "token": r["token"],
            "scene": scene_of_sample[r["sample_token"]],
            "channel": channel[r["calibrated_sensor_token"]]["channel"],
            "modality": channel[r["calibrated_sensor_token"]]["modality"],
            "timestamp": r["timestamp"],
            "filename": r["filename"],
            "is_key_frame": r["is_key_frame"],
            "pose_t": pose[r["ego_pose_token"]]["timestamp"],
            "pose_x": pose[r["ego_pose_token"]]["translation"][0],
            "pose_y": pose[r["ego_pose_token"]]["translation"][1],
        }
        for r in load(root, "sample_data")
    ]
    return pl.DataFrame(rows)


def used_cameras(result: IndexResult) -> pl.DataFrame:
    """One row per camera image in the timeline: scene, frame, frame time and the camera's own fields."""
    frame = pl.DataFrame(pl.from_arrow(result.timeline.select(["scene_id", "frame", "t_us", "cameras"])))
    return frame.rename({"t_us": "frame_t"}).explode("cameras").unnest("cameras")


def copy_tables(root: Path, tmp_path: Path) -> Path:
    """A writable copy of the JSON tables only (the adapter never opens the images)."""
    target = tmp_path / "nuscenes"
    shutil.copytree(root / "v1.0-mini", target / "v1.0-mini")
    return target


def rewrite(root: Path, table: str, edit: Any) -> None:
    path = root / "v1.0-mini" / f"{table}.json"
    records = json.loads(path.read_text())
    edit(records)
    path.write_text(json.dumps(records, indent=0))


def reference_matches(front: np.ndarray, other: np.ndarray, tolerance: float) -> dict[int, int]:
    """Brute-force mutual-nearest matching (front index -> other index), from a full distance matrix."""
    if len(front) == 0 or len(other) == 0:
        return {}
    distance = np.abs(front[:, None].astype(float) - other[None, :].astype(float))
    nearest_other = distance.argmin(axis=1)
    nearest_front = distance.argmin(axis=0)
    return {
        f: int(o)
        for f, o in enumerate(nearest_other)
        if nearest_front[o] == f and distance[f, o] <= tolerance
    }


# --------------------------------------------------------------------------- schema and frames


def test_timeline_and_poses_follow_the_schemas(indexed: IndexResult) -> None:
    assert indexed.timeline.schema.equals(TIMELINE)
    assert indexed.poses is not None and indexed.poses.schema.equals(POSES)
    timeline = pl.DataFrame(pl.from_arrow(indexed.timeline))
    assert timeline["dataset"].unique().to_list() == ["nuscenes"]
    assert (
        timeline["past"].null_count() == timeline.height
        and timeline["future"].null_count() == timeline.height
    )
    assert timeline.group_by("scene_id").agg(ok=(pl.col("frame") == pl.int_range(pl.len())).all())["ok"].all()


def test_one_frame_per_cam_front_record_at_its_own_time(indexed: IndexResult, records: pl.DataFrame) -> None:
    front = records.filter(pl.col("channel") == "CAM_FRONT").sort("scene", "timestamp")
    timeline = pl.DataFrame(pl.from_arrow(indexed.timeline.select(["scene_id", "t_us", "source_id"])))
    assert timeline["t_us"].to_list() == front["timestamp"].to_list()
    assert timeline["source_id"].to_list() == front["token"].to_list()
    assert timeline["scene_id"].to_list() == front["scene"].to_list()


def test_cameras_join_one_to_one_without_borrowing(indexed: IndexResult, records: pl.DataFrame) -> None:
    """Each image is used at most once, keeps its own timestamp and is the mutually nearest record."""
    used = used_cameras(indexed)
    assert used["uri"].is_unique().all()
    by_file = dict(zip(records["filename"], records["timestamp"], strict=True))
    assert [by_file[u] for u in used["uri"]] == used["t_us"].to_list()
    assert (used["role"] == used["name"].replace_strict(ROLE_OF_CHANNEL)).all()
    # the six cameras fire within 25 ms of CAM_FRONT (+-1 ms jitter): nothing from the next cycle
    assert ((used["t_us"] - used["frame_t"]).abs() <= 27_000).all()
    for (scene, channel), group in records.filter(pl.col("modality") == "camera").group_by(
        ["scene", "channel"]
    ):
        if channel == "CAM_FRONT":
            continue
        front = records.filter((pl.col("scene") == scene) & (pl.col("channel") == "CAM_FRONT")).sort(
            "timestamp"
        )
        other = group.sort("timestamp")
        expected = reference_matches(
            front["timestamp"].to_numpy(), other["timestamp"].to_numpy(), TOLERANCE_US
        )
        mine = used.filter((pl.col("scene_id") == scene) & (pl.col("name") == channel))
        assert sorted(mine["uri"]) == sorted(other["filename"][i] for i in expected.values())
        assert sorted(mine["frame"]) == sorted(expected)


def test_skipped_counts_every_orphaned_record_and_incomplete_frame(
    indexed: IndexResult, records: pl.DataFrame
) -> None:
    used = used_cameras(indexed)
    for channel, role in ROLE_OF_CHANNEL.items():
        if role == "front":
            continue
        total = records.filter(pl.col("channel") == channel).height
        matched = used.filter(pl.col("role") == role).height
        assert indexed.skipped.get(f"camera_records_unmatched_{role}", 0) == total - matched
        assert indexed.skipped.get(f"frames_missing_{role}", 0) == indexed.timeline.num_rows - matched
    incomplete = used.group_by("scene_id", "frame").len().filter(pl.col("len") < 6).height
    assert indexed.skipped["frames_missing_camera"] == incomplete


def test_dropped_sweeps_stay_real_gaps(indexed: IndexResult, records: pl.DataFrame) -> None:
    """A dropped CAM_FRONT sweep is a ~167 ms gap in the timeline, never filled at the nominal rate."""
    timeline = pl.DataFrame(pl.from_arrow(indexed.timeline.select(["scene_id", "t_us"])))
    gaps = timeline.select(gap=pl.col("t_us").diff().over("scene_id")).drop_nulls()["gap"].to_numpy()
    period = 1e6 / 12
    assert np.all(np.abs(gaps / period - np.round(gaps / period)) < 0.05)
    assert (np.round(gaps / period) >= 2).sum() >= 1, "the fixture should drop some CAM_FRONT sweeps"
    # between two keyframes there are sometimes 4 sweeps instead of 5, per camera
    front = records.filter(pl.col("channel") == "CAM_FRONT").sort("scene", "timestamp")
    runs = (
        front.with_columns(key=pl.col("is_key_frame").cum_sum().over("scene")).group_by("scene", "key").len()
    )
    assert {5, 6} <= set(runs["len"].to_list())


def test_missing_camera_stretch_leaves_that_camera_absent(
    indexed: IndexResult, plans: dict[str, Any]
) -> None:
    plan = next(p for p in plans.values() if p.missing_camera)
    channel, start, end = plan.missing_camera
    used = used_cameras(indexed).filter(pl.col("scene_id") == plan.name)
    inside = used.filter(pl.col("frame_t").is_between(start + 30_000, end - 30_000))
    assert inside.height and not (inside["name"] == channel).any()
    outside = used.filter(pl.col("frame_t") < start - 30_000)
    share = (outside["name"] == channel).sum() / outside["frame"].n_unique()
    assert share > 0.9


def test_calibrations_come_from_calibrated_sensor(indexed: IndexResult, root: Path) -> None:
    row = indexed.timeline.slice(0, 1).to_pylist()[0]
    cameras, calibrations = row["cameras"], row["calibrations"]
    assert [c["role"] for c in calibrations] == [c["role"] for c in cameras]
    front_record = next(r for r in load(root, "sample_data") if r["token"] == row["source_id"])
    native = next(
        c for c in load(root, "calibrated_sensor") if c["token"] == front_record["calibrated_sensor_token"]
    )
    front = calibrations[0]
    assert front["intrinsic"] == [v for line in native["camera_intrinsic"] for v in line]
    assert front["distortion"] == []
    extrinsic = np.array(front["extrinsic"]).reshape(4, 4)
    assert np.allclose(extrinsic[:3, 3], native["translation"])
    assert np.allclose(extrinsic[3], [0, 0, 0, 1])
    rotation = extrinsic[:3, :3]
    assert np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    assert rotation[:, 2] @ np.array([1.0, 0.0, 0.0]) > 0.99  # CAM_FRONT's optical axis looks forward
    assert (front["width"], front["height"]) == (front_record["width"], front_record["height"])


# --------------------------------------------------------------------------- poses, ego state, command


def test_pose_table_is_the_dense_track_of_every_sensor(indexed: IndexResult, records: pl.DataFrame) -> None:
    poses = pl.DataFrame(pl.from_arrow(indexed.poses))
    expected = records.select("scene", "pose_t").unique().sort("scene", "pose_t")
    assert poses.select("scene_id", "t_us").rows() == expected.rows()
    assert poses.height == records.height - indexed.skipped.get("ego_pose_duplicate_time", 0)
    # lidar (20 Hz) + 5 radars (13 Hz) + 6 cameras (12 Hz): ~155 poses a second, far above the camera rate
    rate = poses.group_by("scene_id").agg(hz=pl.len() / ((pl.max("t_us") - pl.min("t_us")) / 1e6))
    assert (rate["hz"] > 140).all()
    lidar = records.filter(pl.col("channel") == "LIDAR_TOP").select("scene", "pose_t", "pose_x")
    joined = lidar.join(poses, left_on=["scene", "pose_t"], right_on=["scene_id", "t_us"])
    assert joined.height == lidar.height and np.allclose(joined["pose_x"], joined["x"])


def test_frame_pose_is_the_cam_front_records_own(indexed: IndexResult, records: pl.DataFrame) -> None:
    front = records.filter(pl.col("channel") == "CAM_FRONT").sort("scene", "timestamp")
    timeline = pl.DataFrame(pl.from_arrow(indexed.timeline.select(["x", "y"])))
    assert np.array_equal(timeline["x"].to_numpy(), front["pose_x"].to_numpy())
    assert np.array_equal(timeline["y"].to_numpy(), front["pose_y"].to_numpy())


def test_ego_state_from_can_bus_where_present_else_from_poses(
    indexed: IndexResult, root: Path, plans: dict[str, nuscenes_fixture.ScenePlan]
) -> None:
    timeline = pl.DataFrame(pl.from_arrow(indexed.timeline))
    for name, plan in plans.items():
        frames = timeline.filter(pl.col("scene_id") == name)
        t = frames["t_us"].to_numpy()
        vx, vy, ax = (frames[c].to_numpy() for c in ("vx", "vy", "ax"))
        assert np.allclose(frames["speed"].to_numpy(), np.hypot(vx, vy))
        if plan.has_can_bus:
            can = json.loads((root / "can_bus" / f"{name}_pose.json").read_text())
            utime = np.array([m["utime"] for m in can])
            assert np.allclose(vx, np.interp(t, utime, [m["vel"][0] for m in can]), atol=1e-9)
            assert np.allclose(ax, np.interp(t, utime, [m["accel"][0] for m in can]), atol=1e-9)
        else:
            assert not (root / "can_bus" / f"{name}_pose.json").exists()
            truth = nuscenes_fixture.EgoMotion(plan, 0)
            speed, accel, _ = truth.ego_state(t)
            assert np.max(np.abs(vx - speed)) < 0.05
            assert np.max(np.abs(vy)) < 0.05
            assert np.median(np.abs(ax - accel)) < 0.1
    assert "CAN-bus pose messages for 2 of 4 scenes" in " ".join(indexed.notes)


def test_malformed_can_messages_are_counted_and_left_out(root: Path, tmp_path: Path) -> None:
    copy = copy_tables(root, tmp_path)
    shutil.copytree(root / "can_bus", copy / "can_bus")
    path = copy / "can_bus" / "scene-0001_pose.json"
    messages = json.loads(path.read_text())
    for message in messages[10:13]:
        message["vel"] = [1.0]
    path.write_text(json.dumps(messages))
    result = nuscenes.index_dataset(copy, IndexOptions())
    assert result.skipped["can_messages_malformed"] == 3
    assert np.isfinite(result.timeline["vx"].to_numpy()).all()


def test_command_follows_the_future_lateral_offset(
    indexed: IndexResult, plans: dict[str, nuscenes_fixture.ScenePlan]
) -> None:
    timeline = pl.DataFrame(pl.from_arrow(indexed.timeline))
    assert timeline["command_source"].unique().to_list() == ["future_lateral_2m_3s"]
    poses = pl.DataFrame(pl.from_arrow(indexed.poses))
    for name, plan in plans.items():
        frames = timeline.filter(pl.col("scene_id") == name)
        track = poses.filter(pl.col("scene_id") == name)
        future = frames["t_us"].to_numpy() + 3_000_000
        known = future <= track["t_us"].max()
        fx = np.interp(future, track["t_us"].to_numpy(), track["x"].to_numpy())
        fy = np.interp(future, track["t_us"].to_numpy(), track["y"].to_numpy())
        x, y, yaw = (frames[c].to_numpy() for c in ("x", "y", "yaw"))
        lateral = np.cos(yaw) * (fy - y) - np.sin(yaw) * (fx - x)
        expected = np.where(lateral >= 2, "left", np.where(lateral <= -2, "right", "straight"))
        expected = np.where(known, expected, "unknown")
        assert frames["command"].to_list() == expected.tolist()
        commands = set(frames["command"])
        assert "unknown" in commands
        if plan.manoeuvre == "straight":
            assert commands == {"straight", "unknown"}
        else:
            assert plan.manoeuvre in commands


def test_command_horizon_and_threshold_are_options(root: Path, indexed: IndexResult) -> None:
    wide = nuscenes.index_dataset(
        root, IndexOptions(extra={"command_threshold_m": 1000, "command_horizon_s": 1})
    )
    commands = set(wide.timeline["command"].to_pylist())
    assert commands == {"straight", "unknown"}
    assert set(wide.timeline["command_source"].to_pylist()) == {"future_lateral_1000m_1s"}
    unknown = wide.timeline["command"].to_pylist().count("unknown")
    assert unknown < indexed.timeline["command"].to_pylist().count("unknown")


def test_group_tolerance_is_an_option(root: Path, indexed: IndexResult) -> None:
    tight = nuscenes.index_dataset(root, IndexOptions(extra={"group_tolerance_s": 0.005}))
    assert tight.skipped["frames_missing_camera"] > indexed.skipped["frames_missing_camera"]
    assert used_cameras(tight).filter((pl.col("t_us") - pl.col("frame_t")).abs() > 5_000).height == 0
    wide = nuscenes.index_dataset(root, IndexOptions(extra={"group_tolerance_s": 0.08}))
    assert used_cameras(wide)["uri"].is_unique().all()  # still one-to-one: mutual nearest records only


@pytest.mark.parametrize("extra", [{"group_tolerance_s": 0}, {"command_horizon_s": "soon"}])
def test_bad_options_are_refused(root: Path, extra: dict[str, Any]) -> None:
    with pytest.raises(OptionError, match=next(iter(extra))):
        nuscenes.index_dataset(root, IndexOptions(extra=extra))


# --------------------------------------------------------------------------- splits and fingerprint


def test_default_splits_are_the_cores(indexed: IndexResult) -> None:
    frame = pl.DataFrame(pl.from_arrow(indexed.timeline.select(["scene_id", "split"]))).unique()
    assert dict(frame.rows()) == default_splits(frame["scene_id"].to_list())


def test_split_file_assigns_scenes_and_counts_unlisted_ones(root: Path, tmp_path: Path) -> None:
    split_file = tmp_path / "splits.json"
    split_file.write_text(json.dumps({"train": ["scene-0001", "scene-0002"], "val": ["scene-0003"]}))
    result = nuscenes.index_dataset(root, IndexOptions(split_file=split_file))
    frame = (
        pl.DataFrame(pl.from_arrow(result.timeline.select(["scene_id", "split"]))).unique().sort("scene_id")
    )
    assert frame.rows() == [("scene-0001", "train"), ("scene-0002", "train"), ("scene-0003", "val")]
    assert result.skipped["scenes_not_in_split_file"] == 1
    assert result.skipped["frames_not_in_split_file"] > 100
    assert result.poses is not None and "scene-0004" not in set(result.poses["scene_id"].to_pylist())


def test_fingerprint_names_sizes_and_hashes_without_absolute_paths(indexed: IndexResult, root: Path) -> None:
    fingerprint = indexed.fingerprint
    assert str(root) not in json.dumps(fingerprint)
    table = fingerprint["tables"]["v1.0-mini/sample_data.json"]
    assert table["bytes"] == (root / "v1.0-mini" / "sample_data.json").stat().st_size
    algorithm = digest_name()
    assert set(table) == {"bytes", algorithm}
    assert table[algorithm] == file_digest(root / "v1.0-mini" / "sample_data.json")
    assert len(table[algorithm]) == 64
    assert fingerprint["can_bus"]["files"] == 2


def test_the_string_join_fallback_gives_the_same_timeline(
    root: Path, indexed: IndexResult, monkeypatch: pytest.MonkeyPatch
) -> None:
    """After a (vanishingly rare) 64-bit hash collision the adapter joins on the token strings."""

    def collide(probe: np.ndarray, build: np.ndarray) -> np.ndarray:
        raise nuscenes._HashCollision

    monkeypatch.setattr(nuscenes, "_row_index_hashed", collide)
    again = nuscenes.index_dataset(root, IndexOptions())
    assert content_hash(again.timeline) == content_hash(indexed.timeline)
    assert again.poses is not None and indexed.poses is not None
    assert content_hash(again.poses) == content_hash(indexed.poses)


# --------------------------------------------------------------------------- errors


def test_truncated_table_names_the_file(root: Path, tmp_path: Path) -> None:
    copy = copy_tables(root, tmp_path)
    path = copy / "v1.0-mini" / "sample_data.json"
    path.write_bytes(path.read_bytes()[:5000])
    with pytest.raises(InputError, match=r"sample_data\.json") as error:
        nuscenes.index_dataset(copy, IndexOptions())
    assert error.value.exit_code == 2


def test_record_missing_a_field_is_named(root: Path, tmp_path: Path) -> None:
    copy = copy_tables(root, tmp_path)
    victim: dict[str, Any] = {}

    def drop_pose_token(records: list[dict[str, Any]]) -> None:
        victim.update(records[100])
        del records[100]["ego_pose_token"]

    rewrite(copy, "sample_data", drop_pose_token)
    with pytest.raises(
        InputError, match=rf"sample_data\.json: record '{victim['token']}' lacks 'ego_pose_token'"
    ):
        nuscenes.index_dataset(copy, IndexOptions())


def test_dangling_reference_names_both_records(root: Path, tmp_path: Path) -> None:
    copy = copy_tables(root, tmp_path)
    victim: dict[str, Any] = {}

    def dangle(records: list[dict[str, Any]]) -> None:
        victim.update(records[7])
        records[7]["calibrated_sensor_token"] = "f" * 32

    rewrite(copy, "sample_data", dangle)
    with pytest.raises(
        InputError, match=rf"record '{victim['token']}' has calibrated_sensor_token 'f{{32}}'"
    ):
        nuscenes.index_dataset(copy, IndexOptions())


def test_repeated_token_is_refused(root: Path, tmp_path: Path) -> None:
    copy = copy_tables(root, tmp_path)
    rewrite(copy, "ego_pose", lambda records: records.append(dict(records[3])))
    with pytest.raises(
        InputError, match=r"ego_pose\.json: token '[0-9a-f]{32}' is used by more than one record"
    ):
        nuscenes.index_dataset(copy, IndexOptions())


def test_bad_translation_is_refused(root: Path, tmp_path: Path) -> None:
    copy = copy_tables(root, tmp_path)
    rewrite(copy, "ego_pose", lambda records: records[5].update(translation=[1.0, 2.0]))
    with pytest.raises(
        InputError, match=r"ego_pose\.json: record '[0-9a-f]{32}' lacks a 3-number 'translation'"
    ):
        nuscenes.index_dataset(copy, IndexOptions())


@pytest.mark.parametrize(
    "name",
    [
        "../../etc/passwd.jpg",
        "/abs/CAM_FRONT.jpg",
        "samples/../../x.jpg",
        "C:/x.jpg",
        "samples\\..\\x.jpg",
        "",
    ],
)
def test_file_names_escaping_the_root_are_refused(root: Path, tmp_path: Path, name: str) -> None:
    copy = copy_tables(root, tmp_path)

    def escape(records: list[dict[str, Any]]) -> None:
        camera = next(r for r in records if r["filename"].startswith("samples/CAM_FRONT/"))
        camera["filename"] = name

    rewrite(copy, "sample_data", escape)
    with pytest.raises(InputError, match="not a relative path inside the dataset root"):
        nuscenes.index_dataset(copy, IndexOptions())


def test_version_folder_is_found_or_chosen(root: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not a nuScenes root"):
        nuscenes.index_dataset(tmp_path, IndexOptions())
    copy = copy_tables(root, tmp_path)
    shutil.copytree(copy / "v1.0-mini", copy / "v1.0-test")
    with pytest.raises(InputError, match=r"several nuScenes versions \(v1\.0-mini, v1\.0-test\)"):
        nuscenes.index_dataset(copy, IndexOptions())
    chosen = nuscenes.index_dataset(copy, IndexOptions(extra={"version": "mini"}))
    assert chosen.fingerprint["version"] == "v1.0-mini"


# --------------------------------------------------------------------------- fixture and matching properties


def test_fixture_is_deterministic(tmp_path: Path) -> None:
    def digest(folder: Path) -> dict[str, bytes]:
        return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}

    first = nuscenes_fixture.generate(tmp_path / "a", scenes=2, scene_seconds=3.0)
    second = nuscenes_fixture.generate(tmp_path / "b", scenes=2, scene_seconds=3.0)
    assert digest(first) == digest(second)
    jpeg = next(first.glob("samples/CAM_FRONT/*.jpg")).read_bytes()
    assert jpeg[:2] == b"\xff\xd8"


@settings(max_examples=examples(60), deadline=None)
@given(
    st.lists(st.integers(0, 3_000_000), min_size=1, max_size=40, unique=True),
    st.lists(st.integers(0, 3_000_000), min_size=0, max_size=40, unique=True),
    st.integers(1_000, 120_000),
)
def test_mutual_nearest_matching_is_one_to_one(front: list[int], other: list[int], tolerance_us: int) -> None:
    """Against the brute-force reference, for arbitrary timestamps and tolerances."""
    front_t, other_t = np.sort(np.array(front, np.int64)), np.sort(np.array(other, np.int64))
    t = np.concatenate([front_t, other_t])
    role = np.r_[np.zeros(len(front_t), np.int64), np.ones(len(other_t), np.int64)]
    clock = nuscenes._SceneClock(np.array([0], np.int64))
    cameras = nuscenes._Cameras(
        role=role,
        scene=np.zeros(len(t), np.int64),
        t=t,
        key=clock.key(np.zeros(len(t), np.int64), t),
        cs_row=np.zeros(len(t), np.int64),
        row=np.arange(len(t)),
        x=np.zeros(len(t)),
        y=np.zeros(len(t)),
        yaw=np.zeros(len(t)),
    )
    skipped: dict[str, int] = {}
    frames = nuscenes._group_frames(cameras, tolerance_us / 1e6, skipped)
    members = frames.member_camera[cameras.role[frames.member_camera] == 1]
    assert len(set(members.tolist())) == len(members)
    found = {
        int(f): int(c) - len(front_t) for f, c in zip(frames.member_frame, frames.member_camera, strict=True)
    }
    found = {f: c for f, c in found.items() if c >= 0}
    expected = reference_matches(front_t, other_t, tolerance_us)
    if len(set(np.abs(front_t[:, None] - other_t[None, :]).ravel().tolist())) == front_t.size * other_t.size:
        assert found == expected  # without distance ties the two must agree exactly
    assert all(abs(front_t[f] - other_t[c]) <= tolerance_us for f, c in found.items())
    assert skipped["camera_records_unmatched_front_left"] == len(other_t) - len(found)


# --------------------------------------------------------------------------- the devkit's reading


def test_devkit_reads_the_same_records_timestamps_and_poses(
    root: Path, indexed: IndexResult, monkeypatch: pytest.MonkeyPatch
) -> None:
    """nuscenes-devkit's NuScenes class, walking each scene's sensor chains, agrees with the timeline."""
    monkeypatch.setenv("MPLBACKEND", "Agg")
    devkit = pytest.importorskip("nuscenes.nuscenes", reason="nuscenes-devkit not installed")
    nusc = devkit.NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)
    walked = []
    for scene in nusc.scene:
        sample = nusc.get("sample", scene["first_sample_token"])
        for channel, token in sample["data"].items():
            while token:
                record = nusc.get("sample_data", token)
                pose = nusc.get("ego_pose", record["ego_pose_token"])
                w, x, y, z = pose["rotation"]
                walked.append(
                    {
                        "scene": scene["name"],
                        "channel": channel,
                        "filename": record["filename"],
                        "timestamp": record["timestamp"],
                        "pose_t": pose["timestamp"],
                        "pose_x": pose["translation"][0],
                        "pose_y": pose["translation"][1],
                        "pose_yaw": math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)),
                    }
                )
                token = record["next"]
    devkit_records = pl.DataFrame(walked)
    assert devkit_records.height == len(nusc.sample_data)  # the chains reach every record

    cameras = devkit_records.filter(pl.col("channel").is_in(list(ROLE_OF_CHANNEL)))
    used = used_cameras(indexed).join(
        cameras, left_on=["scene_id", "name", "uri"], right_on=["scene", "channel", "filename"], how="left"
    )
    assert used["timestamp"].null_count() == 0  # every image in the timeline is a devkit camera record
    assert (used["timestamp"] == used["t_us"]).all()
    unmatched = sum(v for k, v in indexed.skipped.items() if k.startswith("camera_records_unmatched_"))
    assert cameras.height == used.height + unmatched
    front = cameras.filter(pl.col("channel") == "CAM_FRONT").sort("scene", "timestamp")
    timeline = pl.DataFrame(pl.from_arrow(indexed.timeline.select(["scene_id", "t_us", "x", "y", "yaw"])))
    assert timeline["t_us"].to_list() == front["timestamp"].to_list()
    assert np.allclose(timeline["yaw"].to_numpy(), front["pose_yaw"].to_numpy(), atol=1e-9)
    assert np.array_equal(timeline["x"].to_numpy(), front["pose_x"].to_numpy())

    poses = pl.DataFrame(pl.from_arrow(indexed.poses))
    dense = devkit_records.select("scene", "pose_t", "pose_x", "pose_y", "pose_yaw").unique(
        ["scene", "pose_t"]
    )
    joined = dense.join(poses, left_on=["scene", "pose_t"], right_on=["scene_id", "t_us"], how="full")
    assert joined.height == poses.height == dense.height
    assert np.allclose(joined["pose_x"], joined["x"]) and np.allclose(joined["pose_y"], joined["y"])
    assert np.allclose(np.cos(joined["pose_yaw"] - joined["yaw"]), 1.0)


def test_transparent_huge_pages_setting_is_restored_after_indexing(root: Path) -> None:
    prctl = nuscenes._prctl()
    if prctl is None:
        pytest.skip("prctl is Linux-only")
    before = prctl(42, 0, 0, 0, 0)  # PR_GET_THP_DISABLE
    with nuscenes._without_transparent_huge_pages():
        assert prctl(42, 0, 0, 0, 0) in (1, before)
    nuscenes.index_dataset(root, IndexOptions())
    assert prctl(42, 0, 0, 0, 0) == before


def test_devkit_install_script_installs_without_the_numpy_pin() -> None:
    script = Path(__file__).resolve().parents[1] / "scripts" / "install_nuscenes_devkit.sh"
    text = script.read_text()
    assert "--no-deps" in text and "import nuscenes.nuscenes" in text
