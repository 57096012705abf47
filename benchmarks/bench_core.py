"""Manifest building at Waymo scale: operators, whole builds and whole commands against honest floors.

Part A, the operators at scale. A synthetic timeline of ``--scenes`` scenes x 20 s at 10 Hz
x 8 cameras (embedded 4 Hz past and future; 500 scenes by default, 2,000 is WOD-E2E scale)
goes through Sample_f and Valid_m for e2edriver at 2, 4, 6, 8 and 10 Hz, a chunk of scenes
at a time, each manifest and dropped table written to Parquet and then hashed (content hash
+ file sha256, as build-manifest does). Reported split: read / compute / encode / hash.

Part B, the whole build on native input. WOD-E2E fixture shards (``--sequences`` 20 s
sequences, small JPEGs) through ``build_manifests`` (indexing, timeline + poses write and
hashing, the operators, partition hashing, sidecars, release.json), in process with its
phases timed by wrapping the library functions it calls, and as the whole command
``tsfreq build-manifest`` from interpreter start to exit.

Floors, each named for what it is and run in the same paired rounds (order rotating each
round; every side its own process, medians and [min-max]):

* ``copy``: a raw read of the same input bytes (timeline.parquet, or the shards) and a write
  of the same output bytes (the files the pipeline produced, loaded untimed): the I/O floor;
* ``encode``: Parquet encoding of the same output rows (loaded untimed), with the timeline
  decoded in part A: what writing these tables costs with no computation at all.

The output for the floors comes from one untimed warm-up run. Ratios are medians of per-round
ratios. Default run: a few minutes on 2 cores; ``--quick`` for a smoke run.

Run: python benchmarks/bench_core.py [--scenes 500] [--sequences 40] [--rounds 3] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parent.parent))  # run from a checkout without installing
from _common import (
    CallTimer,
    child_env,
    emit,
    field_spread,
    fmt_spread,
    log_stderr,
    paired_ratios,
    paired_rounds,
    peak_rss_mib,
    python_argv,
    run_process,
    spread,
    tsfreq_argv,
)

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


def run_pipeline(timeline_path: Path, out: Path) -> dict[str, Any]:
    """Timed: stream the timeline by whole-scene chunks; Sample_f per f, Valid_m, assemble, encode; then hash."""
    import polars as pl

    from tsfreq.adapters import ADAPTERS
    from tsfreq.hashing import content_hash_parquet
    from tsfreq.io import PartitionWriter, file_sha256
    from tsfreq.manifests.assemble import assemble
    from tsfreq.manifests.builder import DEFAULT_CHUNK_FRAMES, iter_scene_chunks_parquet
    from tsfreq.manifests.contracts import resolve_contracts
    from tsfreq.manifests.layout import (
        DROPPED_FILE,
        DROPPED_STORED,
        MANIFEST_FILE,
        MANIFEST_STORED,
        partition_path,
    )
    from tsfreq.manifests.sampling import build_frame_index, sample_anchors
    from tsfreq.manifests.validity import evaluate_frames

    phase = dict.fromkeys(("read", "compute", "encode", "hash"), 0.0)
    start = time.perf_counter()
    contract = resolve_contracts(["e2edriver"])[0]
    writers = {
        hz: (PartitionWriter(out / partition_path("waymo", "e2edriver", "train", hz) / MANIFEST_FILE, MANIFEST_STORED),
             PartitionWriter(out / partition_path("waymo", "e2edriver", "train", hz) / DROPPED_FILE, DROPPED_STORED))
        for hz in HZ
    }
    chunks = iter_scene_chunks_parquet(timeline_path, DEFAULT_CHUNK_FRAMES)
    while True:
        mark = time.perf_counter()
        chunk = next(chunks, None)
        phase["read"] += time.perf_counter() - mark
        if chunk is None:
            break
        mark = time.perf_counter()
        frames = pl.from_arrow(chunk.select(["scene_id", "frame", "t_us"]))
        assert isinstance(frames, pl.DataFrame)
        index = build_frame_index(frames)
        validity = evaluate_frames(chunk, index, contract, ADAPTERS["waymo"].camera_roles, None)
        for hz in HZ:
            anchors, dropped_grid = sample_anchors(index, hz)
            manifest, dropped = assemble(chunk, anchors, dropped_grid, validity, "e2edriver", "train", "waymo")
            encode = time.perf_counter()
            phase["compute"] += encode - mark
            writers[hz][0].write(manifest)
            writers[hz][1].write(dropped)
            mark = time.perf_counter()
            phase["encode"] += mark - encode
    rows = 0
    mark = time.perf_counter()
    for manifest_writer, dropped_writer in writers.values():
        manifest_writer.close()
        dropped_writer.close()
        rows += manifest_writer.rows
    phase["encode"] += time.perf_counter() - mark
    mark = time.perf_counter()
    for path in sorted(out.rglob("*.parquet")):
        content_hash_parquet(path)
        file_sha256(path)
    phase["hash"] += time.perf_counter() - mark
    return {"seconds": time.perf_counter() - start, "rows": rows,
            **{f"{k}_seconds": v for k, v in phase.items()}}


def run_build(root: Path, out: Path) -> dict[str, Any]:
    """Timed: build_manifests on WOD-E2E shards, its phases timed by wrapping the functions it calls."""
    start = time.perf_counter()
    import tsfreq.io
    import tsfreq.manifests.builder
    from tsfreq.manifests.builder import BuildOptions, build_manifests

    imported = time.perf_counter()
    timer = (
        CallTimer()
        .wrap("tsfreq.manifests.builder", "index_dataset", "index (adapter: read shards, build timeline)")
        .wrap("tsfreq.manifests.builder", "write_index", "timeline + poses write, content hash, sha256")
        .wrap("tsfreq.manifests.builder", "_write_chunk", "operators per chunk (compute + encode calls)")
        .wrap("tsfreq.io", "PartitionWriter.write", "Parquet encode: PartitionWriter.write (full row groups)")
        .wrap("tsfreq.manifests.builder", "close_writers", "Parquet encode: close_writers (last row groups, footers)")
        .wrap("tsfreq.manifests.builder", "_finish_partition", "finish partitions (reasons, hashes, sidecars)")
        .wrap("tsfreq.manifests.builder", "content_hash_parquet", "partition content hashing")
        .wrap("tsfreq.manifests.builder", "file_sha256", "partition file sha256")
        .wrap("tsfreq.manifests.builder", "release_record", "release.json record (reads every sidecar, sha256)")
        .wrap("tsfreq.manifests.builder", "publish", "publish (lock held: swap stage into OUT)")
    )
    with timer.active():
        report = build_manifests(BuildOptions("waymo", list(HZ), out, root=root, models=["e2edriver"]))
    return {"seconds": time.perf_counter() - imported, "import_seconds": imported - start,
            "anchors": sum(p.rows for p in report.partitions), "frames": report.frames,
            "phases": timer.record(), "module": tsfreq.io.__name__}


def manifest_bytes_per_anchor(produced: Path) -> float:
    """manifest.parquet bytes over anchors, over all partitions (e2edriver only here)."""
    from tsfreq.manifests.layout import MANIFEST_FILE

    files = sorted(produced.rglob(MANIFEST_FILE))
    rows = sum(pq.ParquetFile(f).metadata.num_rows for f in files)
    return round(sum(f.stat().st_size for f in files) / rows, 1) if rows else float("nan")


def produced_files(produced: Path) -> list[Path]:
    return sorted(p for p in produced.rglob("*") if p.is_file())


def run_copy(inputs: list[Path], produced: Path, out: Path) -> dict[str, Any]:
    """Timed: read the same input bytes and write the same output bytes (loaded untimed), nothing else."""
    blobs = {p.relative_to(produced): p.read_bytes() for p in produced_files(produced)}
    start = time.perf_counter()
    read = 0
    for path in inputs:
        with open(path, "rb") as handle:
            while chunk := handle.read(1 << 22):
                read += len(chunk)
    for rel, blob in blobs.items():
        target = out / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(blob)
    return {"seconds": time.perf_counter() - start, "bytes_read": read,
            "bytes_written": sum(len(b) for b in blobs.values())}


def run_encode(decode: list[Path], produced: Path, out: Path) -> dict[str, Any]:
    """Timed: decode ``decode`` (Parquet) and encode the same output rows (loaded untimed) as tsfreq writes them."""
    from tsfreq.io import PartitionWriter

    tables = {p.relative_to(produced): pq.read_table(p) for p in produced_files(produced) if p.suffix == ".parquet"}
    start = time.perf_counter()
    for path in decode:
        pq.read_table(path)
    for rel, table in tables.items():
        writer = PartitionWriter(out / rel, table.schema)
        writer.write(table)
        writer.close()
    return {"seconds": time.perf_counter() - start, "rows": sum(t.num_rows for t in tables.values())}


# --------------------------------------------------------------------------- the run


def child_main(args: argparse.Namespace) -> None:
    inputs = [Path(p) for p in args.inputs.split(os.pathsep)] if args.inputs else []
    if args.child == "timeline":
        from tsfreq.io import write_parquet

        timeline = synthetic_timeline(args.scenes)
        write_parquet(args.out, timeline)  # as `tsfreq index` writes it
        result = {"frames": timeline.num_rows}
    elif args.child == "pipeline":
        result = run_pipeline(args.timeline, args.out)
    elif args.child == "build":
        result = run_build(args.root, args.out)
    elif args.child == "copy":
        result = run_copy(inputs, args.produced, args.out)
    elif args.child == "encode":
        result = run_encode(inputs if args.decode else [], args.produced, args.out)
    else:
        raise SystemExit(f"unknown child {args.child}")
    print(json.dumps({**result, "peak_rss_mib": peak_rss_mib()}))


def self_argv(*args: str) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), *args]


def side(argv_for: Callable[[Path], list[str]], scratch: Path, name: str, env: dict[str, str],
         parse_json: bool = True) -> Callable[[], dict[str, Any]]:
    """A paired-round side: run ``argv_for(out)`` as a whole process into a fresh folder, then remove it."""
    def run() -> dict[str, Any]:
        out = Path(tempfile.mkdtemp(prefix=f"{name}-", dir=scratch))
        try:
            process = run_process(argv_for(out), env=env)
        finally:
            shutil.rmtree(out, ignore_errors=True)
        return {**process.record(), **(process.last_json() if parse_json else {})}
    return run


def part_a(tmp: Path, scenes: int, rounds: int) -> dict[str, Any]:
    env = child_env()
    t0 = time.perf_counter()
    timeline_path = tmp / "timeline.parquet"
    # generated in a child, so that this process stays small (see ProcessRun.own_peak_rss_mib)
    frames = run_process(self_argv("--child", "timeline", "--scenes", str(scenes), "--out", str(timeline_path)),
                         env=env).last_json()["frames"]
    gen_s = time.perf_counter() - t0
    produced = tmp / "produced-a"
    warm = run_process(self_argv("--child", "pipeline", "--timeline", str(timeline_path), "--out", str(produced)),
                       env=env)
    rows = warm.last_json()["rows"]
    inputs = str(timeline_path)
    runs = paired_rounds({
        "pipeline": side(lambda o: self_argv("--child", "pipeline", "--timeline", inputs, "--out", str(o)),
                         tmp, "pipe", env),
        "copy": side(lambda o: self_argv("--child", "copy", "--inputs", inputs, "--produced", str(produced),
                                         "--out", str(o)), tmp, "copy", env),
        "encode": side(lambda o: self_argv("--child", "encode", "--inputs", inputs, "--decode", "--produced",
                                           str(produced), "--out", str(o)), tmp, "encode", env),
    }, rounds, log_stderr)
    size_mib = timeline_path.stat().st_size / 2**20
    out_mib = sum(p.stat().st_size for p in produced_files(produced)) / 2**20
    per_anchor = manifest_bytes_per_anchor(produced)
    shutil.rmtree(produced, ignore_errors=True)
    return {
        "scenes": scenes, "frames": frames, "manifest_rows": rows, "timeline_mib": round(size_mib, 1),
        "manifest_bytes_per_anchor": per_anchor,
        "output_mib": round(out_mib, 1), "generated_seconds": round(gen_s, 1), "rounds": rounds,
        "pipeline_in_process_s": field_spread(runs["pipeline"], "seconds"),
        "pipeline_process_s": field_spread(runs["pipeline"], "process_seconds"),
        **{f"pipeline_{k}_s": field_spread(runs["pipeline"], f"{k}_seconds") for k in ("read", "compute", "encode",
                                                                                          "hash")},
        "pipeline_peak_rss_mib": field_spread(runs["pipeline"], "peak_rss_mib", 1),
        "floor_copy_in_process_s": field_spread(runs["copy"], "seconds"),
        "floor_encode_in_process_s": field_spread(runs["encode"], "seconds"),
        "floor_encode_peak_rss_mib": field_spread(runs["encode"], "peak_rss_mib", 1),
        "ratio_to_copy_floor": paired_ratios(runs["pipeline"], runs["copy"], "seconds"),
        "ratio_to_encode_floor": paired_ratios(runs["pipeline"], runs["encode"], "seconds"),
        "all_runs": runs,
    }


def part_b(tmp: Path, sequences: int, rounds: int) -> dict[str, Any]:
    from tsfreq.sample_data import waymo as waymo_fixture

    env = child_env()
    t0 = time.perf_counter()
    root = waymo_fixture.generate(tmp / "waymo", sequences=sequences, seconds=20.0, shards=8)
    gen_s = time.perf_counter() - t0
    shards = sorted(p for p in root.rglob("*") if p.is_file())
    inputs = os.pathsep.join(str(p) for p in shards)
    produced = tmp / "produced-b"
    warm = run_process(self_argv("--child", "build", "--root", str(root), "--out", str(produced)), env=env).last_json()
    hz = ",".join(f"{h:g}" for h in HZ)
    runs = paired_rounds({
        "command": side(lambda o: tsfreq_argv("build-manifest", "--dataset", "waymo", "--root", str(root), "--model",
                                              "e2edriver", "--hz", hz, "--out", str(o), "--json"),
                        tmp, "cmd", env, parse_json=False),
        "in_process": side(lambda o: self_argv("--child", "build", "--root", str(root), "--out", str(o)),
                           tmp, "build", env),
        "copy": side(lambda o: self_argv("--child", "copy", "--inputs", inputs, "--produced", str(produced),
                                         "--out", str(o)), tmp, "copy", env),
        "encode": side(lambda o: self_argv("--child", "encode", "--produced", str(produced), "--out", str(o)),
                       tmp, "encode", env),
        "startup": side(lambda o: python_argv("import tsfreq.cli"), tmp, "startup", env, parse_json=False),
    }, rounds, log_stderr)
    phases: dict[str, list[float]] = {}
    for run in runs["in_process"]:
        for label, seconds in run["phases"]["seconds"].items():
            phases.setdefault(label, []).append(seconds)
    shard_mib = sum(p.stat().st_size for p in shards) / 2**20
    out_mib = sum(p.stat().st_size for p in produced_files(produced)) / 2**20
    per_anchor = manifest_bytes_per_anchor(produced)
    shutil.rmtree(produced, ignore_errors=True)
    return {
        "manifest_bytes_per_anchor": per_anchor, "sequences": sequences, "frames": warm["frames"], "anchors": warm["anchors"], "shard_mib": round(shard_mib, 1),
        "output_mib": round(out_mib, 1), "generated_seconds": round(gen_s, 1), "rounds": rounds,
        "command_process_s": field_spread(runs["command"], "process_seconds"),
        "command_cpu_s": field_spread(runs["command"], "cpu_seconds"),
        "command_peak_rss_mib": field_spread(runs["command"], "peak_rss_mib", 1),
        "build_in_process_s": field_spread(runs["in_process"], "seconds"),
        "build_imports_s": field_spread(runs["in_process"], "import_seconds"),
        "build_phases_s": {label: spread(values) for label, values in phases.items()},
        "missing_hooks": runs["in_process"][0]["phases"]["missing_hooks"],
        "uncalled_hooks": runs["in_process"][0]["phases"].get("uncalled_hooks", []),
        "floor_copy_process_s": field_spread(runs["copy"], "process_seconds"),
        "floor_copy_in_process_s": field_spread(runs["copy"], "seconds"),
        "floor_encode_in_process_s": field_spread(runs["encode"], "seconds"),
        "startup_import_tsfreq_cli_s": field_spread(runs["startup"], "process_seconds"),
        "command_ratio_to_copy_floor_whole_process": paired_ratios(runs["command"], runs["copy"], "process_seconds"),
        "build_ratio_to_copy_floor": paired_ratios(runs["in_process"], runs["copy"], "seconds"),
        "build_ratio_to_encode_floor": paired_ratios(runs["in_process"], runs["encode"], "seconds"),
        "all_runs": runs,
    }


def report(a: dict[str, Any] | None, b: dict[str, Any] | None) -> None:
    if a is not None:
        print(f"A. operators: synthetic timeline, {a['scenes']} scenes, {a['frames']:,} frames x 8 cameras "
              f"({a['timeline_mib']:.0f} MiB) -> e2edriver at {', '.join(f'{h:g}' for h in HZ)} Hz, "
              f"{a['manifest_rows']:,} anchors ({a['output_mib']:.0f} MiB); median [min-max] of {a['rounds']} rounds")
        print(f"{'':58}{'in-process s':>22}{'process s':>22}")
        print(f"{'Sample_f + Valid_m + assemble + encode + hash':58}{fmt_spread(a['pipeline_in_process_s']):>22}"
              f"{fmt_spread(a['pipeline_process_s']):>22}")
        for phase in ("read", "compute", "encode", "hash"):
            print(f"{'  ' + phase:58}{fmt_spread(a[f'pipeline_{phase}_s']):>22}")
        print(f"{'floor: raw read + copy of the same bytes':58}{fmt_spread(a['floor_copy_in_process_s']):>22}")
        print(f"{'floor: decode timeline + encode the same rows':58}{fmt_spread(a['floor_encode_in_process_s']):>22}")
        print(f"ratio to the copy floor {fmt_spread(a['ratio_to_copy_floor'], digits=1)}; to the encode floor "
              f"{fmt_spread(a['ratio_to_encode_floor'])}; manifest bytes per anchor {a['manifest_bytes_per_anchor']:.0f}")
    if b is not None:
        print(f"\nB. whole build: WOD-E2E fixture, {b['sequences']} sequences, {b['frames']:,} records "
              f"({b['shard_mib']:.0f} MiB of shards) -> {b['anchors']:,} anchors ({b['output_mib']:.0f} MiB); "
              f"median [min-max] of {b['rounds']} rounds")
        print(f"{'tsfreq build-manifest (whole command)':58}{fmt_spread(b['command_process_s']):>22}  process s, "
              f"peak RSS {b['command_peak_rss_mib']['median']:.0f} MiB")
        print(f"{'build_manifests in process':58}{fmt_spread(b['build_in_process_s']):>22}  "
              f"(after {b['build_imports_s']['median']:.2f} s of imports)")
        for label, values in b["build_phases_s"].items():
            print(f"{'  ' + label:58}{fmt_spread(values):>22}")
        if b["missing_hooks"]:
            print(f"  not timed (functions no longer there): {', '.join(b['missing_hooks'])}")
        if b.get("uncalled_hooks"):
            print(f"  wrapped but never called (a stale hook): {', '.join(b['uncalled_hooks'])}")
        print(f"{'floor: raw read of the shards + copy of the output':58}{fmt_spread(b['floor_copy_in_process_s']):>22}")
        print(f"{'floor: encode of the same output rows':58}{fmt_spread(b['floor_encode_in_process_s']):>22}")
        print(f"{'start-up: python -c import tsfreq.cli':58}{fmt_spread(b['startup_import_tsfreq_cli_s']):>22}")
        print(f"in process: ratio to the copy floor {fmt_spread(b['build_ratio_to_copy_floor'], digits=1)}, to the "
              f"encode floor {fmt_spread(b['build_ratio_to_encode_floor'])}; manifest bytes per anchor "
              f"{b['manifest_bytes_per_anchor']:.0f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--scenes", type=int, default=500, help="part A: synthetic scenes (2000 = WOD-E2E scale)")
    parser.add_argument("--sequences", type=int, default=40, help="part B: 20 s WOD-E2E fixture sequences")
    parser.add_argument("--rounds", "--runs", type=int, default=3, dest="rounds")
    parser.add_argument("--part", choices=["a", "b", "both"], default="both")
    parser.add_argument("--quick", action="store_true", help="smoke run: 50 scenes, 4 sequences, 2 rounds")
    parser.add_argument("--child", choices=["timeline", "pipeline", "build", "copy", "encode"], help=argparse.SUPPRESS)
    parser.add_argument("--timeline", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--root", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--inputs", help=argparse.SUPPRESS)
    parser.add_argument("--decode", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--produced", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child_main(args)
        return
    if args.quick:
        args.scenes, args.sequences, args.rounds = 50, 4, 2
    with tempfile.TemporaryDirectory(prefix="tsfreq-bench-core-") as scratch:
        tmp = Path(scratch)
        a = part_a(tmp, args.scenes, args.rounds) if args.part in ("a", "both") else None
        b = part_b(tmp, args.sequences, args.rounds) if args.part in ("b", "both") else None
    report(a, b)
    figures: dict[str, Any] = {"frequencies_hz": list(HZ), "operators": a, "whole_build": b}
    if a is not None:
        figures["ratio_to_floor"] = a["ratio_to_encode_floor"]["median"]
        figures["ratio_to_copy_floor"] = a["ratio_to_copy_floor"]["median"]
    emit("core", figures, quick=args.quick)


if __name__ == "__main__":
    main()
