"""Sample_f + Valid_m at Waymo scale against the I/O floor.

A synthetic timeline of 2,000 scenes x 20 s at 10 Hz x 8 cameras, with embedded 4 Hz
past (16) and future (20) states, goes through Sample_f and Valid_m for e2edriver at
2, 4, 6, 8 and 10 Hz, writing each manifest and dropped table to Parquet. The floor is
reading the same timeline and writing the same (precomputed) tables without computing
them. Each side runs in its own subprocess so that peak RSS is its own; the reported
figures are medians over ``--runs`` runs.

Run: python benchmarks/bench_core.py [--scenes 2000] [--runs 3]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, median, peak_rss_mib

HZ = (2.0, 4.0, 6.0, 8.0, 10.0)
ROLES = ("front", "front_left", "front_right", "side_left", "side_right", "rear_left", "rear", "rear_right")
NAMES = ("FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT", "REAR_LEFT", "REAR", "REAR_RIGHT")


def synthetic_timeline(scenes: int, seconds: float = 20.0, rate: float = 10.0) -> pa.Table:
    """A Waymo-like timeline built with vectorised NumPy/Arrow (no per-row Python)."""
    from tsfreq.schema import CALIBRATION, CAMERA, TIMELINE, TRAJECTORY_POINT

    per = int(seconds * rate)
    n = scenes * per
    rng = np.random.default_rng(0)
    scene_idx = np.repeat(np.arange(scenes), per)
    frame = np.tile(np.arange(per), scenes)
    t_us = frame.astype(np.int64) * 100_000
    scene_names = np.array([f"seq{i:05d}" for i in range(scenes)], dtype=object)
    scene_id = pa.DictionaryArray.from_arrays(pa.array(scene_idx.astype(np.int32)), pa.array(scene_names)).cast(
        pa.string()
    )
    speed = np.abs(8 + 3 * np.sin(frame / 30.0 + scene_idx)) + rng.normal(0, 0.1, n)

    n_cam = n * len(ROLES)
    shard = np.array([f"shards/shard-{i:05d}.tfrecord" for i in range(256)], dtype=object)
    uri = pa.DictionaryArray.from_arrays(pa.array((scene_idx % 256).repeat(8).astype(np.int32)), pa.array(shard))
    cams = pa.StructArray.from_arrays(
        [
            pa.array(np.tile(np.array(NAMES, dtype=object), n)),
            pa.array(np.tile(np.array(ROLES, dtype=object), n)),
            uri.cast(pa.string()),
            pa.array(np.repeat(t_us, 8)),
            pa.array(np.full(n_cam, 972, np.int32)),
            pa.array(np.full(n_cam, 1079, np.int32)),
            pa.array(np.arange(n_cam, dtype=np.int64) * 200_000),
            pa.array(np.full(n_cam, 180_000, np.int64)),
        ],
        fields=list(CAMERA),
    )
    cameras = pa.ListArray.from_arrays(pa.array(np.arange(n + 1, dtype=np.int32) * 8), cams)

    def trajectory(dts: np.ndarray) -> pa.ListArray:
        k = len(dts)
        dt = np.tile(dts, n)
        v = np.repeat(speed, k)
        values = [dt, v * dt, 0.02 * dt**2, 0.001 * dt, v, np.zeros(n * k), np.zeros(n * k), np.zeros(n * k)]
        struct = pa.StructArray.from_arrays([pa.array(a) for a in values], fields=list(TRAJECTORY_POINT))
        return pa.ListArray.from_arrays(pa.array(np.arange(n + 1, dtype=np.int32) * k), struct)

    calib_one = {"name": "FRONT", "role": "front", "width": 972, "height": 1079,
                 "intrinsic": [1000.0, 0, 486, 0, 1000.0, 540, 0, 0, 1], "distortion": [0.0] * 5,
                 "extrinsic": [1.0, 0, 0, 1.5, 0, 1, 0, 0, 0, 0, 1, 2, 0, 0, 0, 1]}
    calib_struct = pa.array([dict(calib_one, name=nm, role=r) for nm, r in zip(NAMES, ROLES, strict=True)], CALIBRATION)
    calibrations = pa.ListArray.from_arrays(
        pa.array(np.arange(n + 1, dtype=np.int32) * 8), calib_struct.take(pa.array(np.tile(np.arange(8), n)))
    )
    table = pa.table(
        {
            "dataset": pa.array(["waymo"] * n),
            "split": pa.array(["train"] * n),
            "scene_id": scene_id,
            "frame": pa.array(frame.astype(np.int32)),
            "t_us": pa.array(t_us),
            "source_id": pa.array(np.char.add(np.repeat(scene_names.astype(str), per), "-").astype(object)),
            "cameras": cameras,
            "speed": pa.array(speed),
            "vx": pa.array(speed),
            "vy": pa.array(np.zeros(n)),
            "ax": pa.array(np.zeros(n)),
            "ay": pa.array(np.zeros(n)),
            "x": pa.nulls(n, pa.float64()),
            "y": pa.nulls(n, pa.float64()),
            "yaw": pa.nulls(n, pa.float64()),
            "command": pa.array(np.where(scene_idx % 3 == 0, "left", "straight").astype(object)),
            "command_source": pa.array(["wod_intent"] * n),
            "past": trajectory(np.arange(-15, 1) * 0.25),
            "future": trajectory(np.arange(1, 21) * 0.25),
            "calibrations": calibrations,
        }
    )
    return table.cast(TIMELINE)


def run_pipeline(timeline_path: Path, out: Path) -> dict[str, float]:
    """Timed: stream the timeline by whole-scene chunks; per chunk Sample_f for each f, Valid_m, assemble, write."""
    import polars as pl

    from tsfreq.adapters import ADAPTERS
    from tsfreq.io import PartitionWriter
    from tsfreq.manifests.assemble import assemble
    from tsfreq.manifests.builder import iter_scene_chunks_parquet
    from tsfreq.manifests.contracts import resolve_contracts
    from tsfreq.manifests.sampling import build_frame_index, sample_anchors
    from tsfreq.manifests.validity import evaluate_frames
    from tsfreq.schema import DROPPED, MANIFEST

    start = time.perf_counter()
    contract = resolve_contracts(["e2edriver"])[0]
    writers = {
        hz: (PartitionWriter(out / f"hz={hz:g}" / "manifest.parquet", MANIFEST),
             PartitionWriter(out / f"hz={hz:g}" / "dropped.parquet", DROPPED))
        for hz in HZ
    }
    for chunk in iter_scene_chunks_parquet(timeline_path, 50_000):
        frames = pl.from_arrow(chunk.select(["scene_id", "frame", "t_us"]))
        assert isinstance(frames, pl.DataFrame)
        index = build_frame_index(frames)
        validity = evaluate_frames(chunk, index, contract, ADAPTERS["waymo"].camera_roles, None)
        for hz in HZ:
            anchors, dropped_grid = sample_anchors(index, hz)
            manifest, dropped = assemble(chunk, anchors, dropped_grid, validity, "e2edriver", "train", "waymo")
            writers[hz][0].write(manifest)
            writers[hz][1].write(dropped)
    rows = 0
    for manifest_writer, dropped_writer in writers.values():
        manifest_writer.close()
        dropped_writer.close()
        rows += manifest_writer.rows
    return {"seconds": time.perf_counter() - start, "rows": rows, "peak_rss_mib": peak_rss_mib()}


def run_floor(timeline_path: Path, produced: Path, out: Path) -> dict[str, float]:
    """Timed: read the same timeline and write the same tables, precomputed (loaded untimed)."""
    from tsfreq.io import PartitionWriter

    tables = {p.relative_to(produced): pq.read_table(p) for p in sorted(produced.rglob("*.parquet"))}
    start = time.perf_counter()
    pq.read_table(timeline_path)
    for rel, table in tables.items():
        writer = PartitionWriter(out / rel, table.schema)
        writer.write(table)
        writer.close()
    return {"seconds": time.perf_counter() - start, "peak_rss_mib": peak_rss_mib()}


def _child(args: list[str]) -> dict[str, float]:
    done = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True, check=True)
    result: dict[str, float] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=2000)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--child", choices=["pipeline", "floor"])
    parser.add_argument("--timeline", type=Path)
    parser.add_argument("--produced", type=Path)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    if args.child == "pipeline":
        print(json.dumps(run_pipeline(args.timeline, args.out)))
        return
    if args.child == "floor":
        print(json.dumps(run_floor(args.timeline, args.produced, args.out)))
        return

    with tempfile.TemporaryDirectory(prefix="tsfreq-bench-core-") as scratch:
        tmp = Path(scratch)
        t0 = time.perf_counter()
        timeline = synthetic_timeline(args.scenes)
        from tsfreq.io import write_parquet

        write_parquet(tmp / "timeline.parquet", timeline)  # as `tsfreq index` writes it
        frames = timeline.num_rows
        del timeline
        gen_s = time.perf_counter() - t0
        pipeline, floor = [], []
        for run in range(args.runs):
            pipeline.append(_child(["--child", "pipeline", "--timeline", str(tmp / "timeline.parquet"),
                                    "--out", str(tmp / f"pipe{run}")]))
            floor.append(_child(["--child", "floor", "--timeline", str(tmp / "timeline.parquet"),
                                 "--produced", str(tmp / "pipe0"), "--out", str(tmp / f"floor{run}")]))
        pipe_s = median([p["seconds"] for p in pipeline])
        floor_s = median([f["seconds"] for f in floor])
        pipe_rss = median([p["peak_rss_mib"] for p in pipeline])
        floor_rss = median([f["peak_rss_mib"] for f in floor])
        size_mib = (tmp / "timeline.parquet").stat().st_size / 2**20
    print(f"timeline: {args.scenes} scenes, {frames} frames x 8 cameras ({size_mib:.0f} MiB), generated in {gen_s:.1f} s")
    print(f"{'':28}{'wall s':>10}{'peak RSS MiB':>15}")
    print(f"{'Sample_f + Valid_m + write':28}{pipe_s:>10.2f}{pipe_rss:>15.0f}")
    print(f"{'I/O floor (read + write)':28}{floor_s:>10.2f}{floor_rss:>15.0f}")
    print(f"ratio to floor: {pipe_s / floor_s:.2f} (target <= 3); manifest rows over 5 frequencies: {pipeline[0]['rows']:.0f}")
    emit(
        "core",
        {
            "scenes": args.scenes,
            "frames": frames,
            "frequencies_hz": list(HZ),
            "runs": args.runs,
            "pipeline_seconds": round(pipe_s, 3),
            "floor_seconds": round(floor_s, 3),
            "pipeline_peak_rss_mib": round(pipe_rss, 1),
            "floor_peak_rss_mib": round(floor_rss, 1),
            "manifest_rows": int(pipeline[0]["rows"]),
            "ratio_to_floor": round(pipe_s / floor_s, 3),
        },
    )


if __name__ == "__main__":
    main()
