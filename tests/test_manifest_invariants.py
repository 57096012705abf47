"""The invariants that define a correct sweep, checked on the bundled PAVE sample."""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest

from tsfreq.manifests.builder import BuildOptions, build_manifests, parse_hz
from tsfreq.manifests.verify import verify_hashes, verify_rebuild
from tsfreq.schema import GRID_COLUMNS


def read(out: Path, model: str, split: str, hz: str, name: str = "manifest") -> pl.DataFrame:
    frame = pl.from_arrow(pq.read_table(out / f"dataset=pave/model={model}/split={split}/hz={hz}/{name}.parquet"))
    assert isinstance(frame, pl.DataFrame)
    return frame


MODELS = ("e2edriver", "bev-e2edriver", "tiny-ssr", "autovla")
HZ = [str(h) for h in range(2, 21, 2)]


@pytest.mark.parametrize("model", MODELS)
def test_an_anchor_kept_at_two_frequencies_has_the_same_row(pave_build, model: str) -> None:  # type: ignore[no-untyped-def]
    out = pave_build.out
    tables = {hz: read(out, model, "train", hz).drop(list(GRID_COLUMNS), strict=False) for hz in HZ}
    compared = 0
    for a, b in itertools.combinations(HZ, 2):
        common = tables[a].join(tables[b].select("sample_id"), on="sample_id").sort("sample_id")
        other = tables[b].join(tables[a].select("sample_id"), on="sample_id").sort("sample_id")
        assert common.height > 0
        assert common.to_dicts() == other.to_dicts(), f"{model}: {a} Hz vs {b} Hz"
        compared += common.height
    assert compared > 100


def test_context_frames_are_fixed_windows_in_absolute_time(pave_build) -> None:  # type: ignore[no-untyped-def]
    frame = read(pave_build.out, "autovla", "train", "20")
    # each context frame lies within the snap tolerance of anchor + offset, and no frame is repeated
    rows = frame.select("sample_id", "t_us", "context_frames").to_dicts()
    for row in rows:
        times = [c["t_us"] for c in row["context_frames"]]
        assert len(set(times)) == len(times) == 4
        for c in row["context_frames"]:
            assert abs(c["t_us"] - (row["t_us"] + c["offset_s"] * 1e6)) <= 0.55 * 34_000
            assert [cam["role"] for cam in c["cameras"]] == ["front", "front_left", "front_right"]


def test_history_and_future_are_at_the_contract_steps(pave_build) -> None:  # type: ignore[no-untyped-def]
    frame = read(pave_build.out, "e2edriver", "train", "10")
    row = frame.row(0, named=True)
    assert [p["dt_s"] for p in row["history"]] == pytest.approx([-3.75 + 0.25 * i for i in range(16)])
    assert [p["dt_s"] for p in row["future"]] == pytest.approx([0.25 * (i + 1) for i in range(20)])
    assert abs(row["history"][-1]["x"]) < 0.5 and abs(row["history"][-1]["y"]) < 0.5


def test_realised_mean_gap_is_within_2_percent_of_one_over_f(pave_build) -> None:  # type: ignore[no-untyped-def]
    from tsfreq.adapters import index_dataset
    from tsfreq.manifests.sampling import build_frame_index, sample_anchors

    timeline = pl.from_arrow(index_dataset("pave", _root(pave_build)).timeline.select(["scene_id", "frame", "t_us"]))
    assert isinstance(timeline, pl.DataFrame)
    index = build_frame_index(timeline)
    for hz in range(2, 21):
        anchors, _ = sample_anchors(index, float(hz))
        gaps = anchors.sort("scene_id", "t_us").select(pl.col("t_us").diff().over("scene_id")).drop_nulls()
        mean_gap = float(gaps.to_series().mean())  # type: ignore[arg-type]
        assert abs(mean_gap - 1e6 / hz) / (1e6 / hz) < 0.02, (hz, mean_gap)


def _root(report) -> Path:  # type: ignore[no-untyped-def]
    from tsfreq.sample_data import bundled_root

    return bundled_root("pave")


def test_validation_anchors_are_built_once_at_the_highest_frequency(pave_build) -> None:  # type: ignore[no-untyped-def]
    vals = sorted(p.path for p in pave_build.partitions if p.split == "val")
    assert vals == sorted(f"dataset=pave/model={m}/split=val/hz=20" for m in MODELS)
    val = read(pave_build.out, "e2edriver", "val", "20")
    train = read(pave_build.out, "e2edriver", "train", "20")
    assert not set(val["scene_id"]) & set(train["scene_id"])


def test_missing_frames_become_dropped_anchors_never_duplicates(pave_build) -> None:  # type: ignore[no-untyped-def]
    for hz in HZ:
        manifest = read(pave_build.out, "e2edriver", "train", hz)
        dropped = read(pave_build.out, "e2edriver", "train", hz, "_dropped")
        assert manifest["sample_id"].n_unique() == manifest.height
        assert dropped["reason"].null_count() == 0
        kept_frames = set(zip(manifest["scene_id"], manifest["frame"], strict=True))
        dropped_frames = set(zip(dropped["scene_id"], dropped["frame"], strict=True))
        assert not kept_frames & dropped_frames
    reasons = set(read(pave_build.out, "tiny-ssr", "train", "20", "_dropped")["reason"])
    assert {"missing_camera", "context_out_of_scene", "recon_out_of_scene"} <= reasons


def test_every_camera_image_of_a_kept_anchor_exists(pave_build) -> None:  # type: ignore[no-untyped-def]
    root = _root(pave_build)
    frame = read(pave_build.out, "tiny-ssr", "train", "10")
    uris = (
        frame.select(pl.col("context_frames").explode()).unnest("context_frames")
        .select(pl.col("cameras").explode()).unnest("cameras")["uri"].unique()
    )
    assert uris.len() > 0
    assert all((root / u).is_file() for u in uris)


def test_rebuild_is_byte_identical(pave_build, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    again = build_manifests(BuildOptions("pave", parse_hz("2,4,...,20"), tmp_path, root=_root(pave_build)))
    for a, b in zip(pave_build.partitions, again.partitions, strict=True):
        assert a.content_hash == b.content_hash
        for name in ("manifest.parquet", "_dropped.parquet", "_manifest.json"):
            assert (pave_build.out / a.path / name).read_bytes() == (tmp_path / b.path / name).read_bytes()
    assert (pave_build.out / "release.json").read_bytes() == (tmp_path / "release.json").read_bytes()


def test_verify_catches_a_single_changed_byte(pave_build, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "copy"
    shutil.copytree(pave_build.out, out)
    assert verify_hashes(out).ok
    rng = np.random.default_rng(0)
    for name in ("manifest.parquet", "_dropped.parquet", "_manifest.json"):
        victim = out / "dataset=pave/model=autovla/split=train/hz=8" / name
        original = victim.read_bytes()
        data = bytearray(original)
        pos = int(rng.integers(0, len(data)))
        data[pos] ^= 0x01
        victim.write_bytes(bytes(data))
        report = verify_hashes(out)
        assert not report.ok and any("model=autovla/split=train/hz=8" in f for f in report.failures), name
        # a changed sidecar value that release.json copies also makes release.json disagree with it
        assert all("model=autovla/split=train/hz=8" in f or f.startswith("release.json: differs from what")
                   for f in report.failures), (name, report.failures)
        victim.write_bytes(original)
    assert verify_hashes(out).ok


def test_verify_rebuild_from_recorded_options(pave_build, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "small"
    build_manifests(BuildOptions("pave", [4.0, 8.0], out, models=["autovla"]))
    report = verify_rebuild(out)
    assert report.ok, report.failures
    sidecar = out / "dataset=pave/model=autovla/split=train/hz=4/_manifest.json"
    record = json.loads(sidecar.read_text())
    assert record["rows"] > 0 and record["options"]["source"] == "bundled-sample"


def test_a_failed_build_leaves_no_partial_output(tmp_path: Path) -> None:
    from tsfreq.errors import OptionError

    out = tmp_path / "out"
    with pytest.raises(OptionError):
        build_manifests(BuildOptions("pave", [2.0, 50.0], out))
    assert not out.exists() or not any(p for p in out.iterdir() if not p.name.startswith("."))


def test_processing_scenes_in_chunks_changes_no_content_hash(pave_build, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    small = build_manifests(BuildOptions("pave", [4.0, 20.0], tmp_path, root=_root(pave_build), chunk_frames=100))
    whole = {p.path: p.content_hash for p in pave_build.partitions}
    for part in small.partitions:
        if part.path in whole:
            assert part.content_hash == whole[part.path], part.path


def test_streaming_a_timeline_file_by_scene_chunks_keeps_scenes_whole(tmp_path: Path) -> None:
    import pyarrow as pa

    from tsfreq.manifests.builder import iter_scene_chunks_parquet

    scene = [f"s{i:02d}" for i in range(7) for _ in range(37 + i)]
    table = pa.table({"scene_id": scene, "t_us": list(range(len(scene)))})
    pq.write_table(table, tmp_path / "t.parquet", row_group_size=25)
    chunks = list(iter_scene_chunks_parquet(tmp_path / "t.parquet", 60))
    assert pa.concat_tables(chunks).equals(table)
    seen: set[str] = set()
    for chunk in chunks:
        names = set(chunk["scene_id"].to_pylist())
        assert not names & seen
        seen |= names
