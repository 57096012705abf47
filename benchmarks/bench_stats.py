"""``tsfreq stats`` over Waymo-scale manifests against a bare DuckDB ``count(*)``.

The manifests: a synthetic Waymo-like timeline of 2,000 scenes x 20 s at 10 Hz x 8
cameras (embedded 4 Hz past and future, no global pose, as the Waymo adapter writes it;
frame times jittered by up to 0.5 ms, 0.5 % of frames missing and 0.2 % missing a camera,
so that gaps are irregular and anchors are dropped) goes through Sample_f, Valid_m and
assemble for e2edriver at 2, 4, 6, 8 and 10 Hz, a chunk of scenes at a time, into a
manifest folder with sidecars and release.json. It is built once and reused (``--work``).

Timed, each in its own subprocess so that peak RSS is its own, medians over ``--runs``:
``stats`` (open: the file sha256 checks and the views; then every statistic), the floor
(``SELECT count(*)`` over the same manifest and dropped files, which DuckDB answers from
the Parquet footers) and, for scale, a scan of the columns the statistics read.

Run: python benchmarks/bench_stats.py [--scenes 2000] [--runs 3] [--work DIR]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, median

HZ = (2.0, 4.0, 6.0, 8.0, 10.0)
ROLES = ("front", "front_left", "front_right", "side_left", "side_right", "rear_left", "rear", "rear_right")
NAMES = ("FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT", "REAR_LEFT", "REAR", "REAR_RIGHT")
GENERATOR_VERSION = 1


def synthetic_timeline(first_scene: int, scenes: int, seconds: float = 20.0, rate: float = 10.0,
                       seed: int = 0) -> pa.Table:
    """Scenes ``first_scene ..`` of a Waymo-like timeline in the TIMELINE schema, vectorised.

    Deterministic per scene range (the seed mixes in ``first_scene``), so chunks generated
    separately form one reproducible dataset.
    """
    from tsfreq.schema import CAMERA, TIMELINE, TRAJECTORY_POINT

    rng = np.random.default_rng([seed, first_scene])
    per = int(seconds * rate)
    period_us = int(1e6 / rate)
    scene_of = np.repeat(np.arange(scenes), per)
    step = np.tile(np.arange(per), scenes)
    jitter = rng.integers(-500, 501, scenes * per)
    jitter[step == 0] = 0
    t_us = (first_scene + scene_of).astype(np.int64) * 100_000_000 + step * period_us + jitter
    keep = (rng.random(scenes * per) >= 0.005) | (step == 0) | (step == per - 1)  # a few frames never arrived
    scene_of, t_us = scene_of[keep], t_us[keep]
    n = len(t_us)
    starts = np.searchsorted(scene_of, np.arange(scenes))
    frame = (np.arange(n) - starts[scene_of]).astype(np.int32)
    names = np.array([f"seg{first_scene + i:05d}" for i in range(scenes)], dtype=object)
    scene_id = pa.DictionaryArray.from_arrays(pa.array(scene_of.astype(np.int32)), pa.array(names)).cast(pa.string())
    cruise = rng.uniform(1.0, 12.0, scenes)[scene_of]
    speed = np.abs(cruise + 1.5 * np.sin((t_us % 100_000_000) / 3e6 + scene_of))

    # eight cameras per frame; a frame missing a camera lacks side_left
    lacks = rng.random(n) < 0.002
    present = np.ones((n, len(ROLES)), bool)
    present[lacks, ROLES.index("side_left")] = False
    frame_of_cam = np.repeat(np.arange(n), len(ROLES))[present.ravel()]
    role_of_cam = np.tile(np.arange(len(ROLES)), n)[present.ravel()]
    shards = np.array([f"training/segment-{first_scene + i:05d}.tfrecord" for i in range(scenes)], dtype=object)
    uri = pa.DictionaryArray.from_arrays(pa.array(scene_of[frame_of_cam].astype(np.int32)), pa.array(shards))
    cams = pa.StructArray.from_arrays(
        [
            pa.array(np.array(NAMES, dtype=object)[role_of_cam]),
            pa.array(np.array(ROLES, dtype=object)[role_of_cam]),
            uri.cast(pa.string()),
            pa.array(t_us[frame_of_cam] + 20 * role_of_cam),
            pa.array(np.where(role_of_cam < 3, 1920, 1920).astype(np.int32)),
            pa.array(np.where(role_of_cam < 3, 1280, 886).astype(np.int32)),
            pa.array(np.arange(len(frame_of_cam), dtype=np.int64) * 250_000),
            pa.array(rng.integers(150_000, 250_000, len(frame_of_cam))),
        ],
        fields=list(CAMERA),
    )
    offsets = np.concatenate([[0], np.cumsum(present.sum(axis=1))]).astype(np.int32)
    cameras = pa.ListArray.from_arrays(pa.array(offsets), cams)

    def trajectory(dts: np.ndarray) -> pa.ListArray:
        k = len(dts)
        dt = np.tile(dts, n)
        v = np.repeat(speed, k)
        curve = np.repeat(rng.normal(0, 0.02, scenes)[scene_of], k)
        values = [dt, v * dt, curve * (v * dt) ** 2, 2 * curve * v * dt, v, 2 * curve * v * v * dt,
                  np.zeros(n * k), 2 * curve * v * v]
        struct = pa.StructArray.from_arrays([pa.array(a) for a in values], fields=list(TRAJECTORY_POINT))
        return pa.ListArray.from_arrays(pa.array(np.arange(n + 1, dtype=np.int32) * k), struct)

    null_f64 = pa.nulls(n, pa.float64())
    table = pa.table(
        {
            "dataset": pa.array(["waymo"] * n),
            "split": pa.array(["train"] * n),
            "scene_id": scene_id,
            "frame": pa.array(frame),
            "t_us": pa.array(t_us),
            "source_id": pa.nulls(n, pa.string()),
            "cameras": cameras,
            "speed": pa.array(speed),
            "vx": pa.array(speed),
            "vy": pa.array(np.zeros(n)),
            "ax": pa.array(np.zeros(n)),
            "ay": pa.array(np.zeros(n)),
            "x": null_f64,
            "y": null_f64,
            "yaw": null_f64,
            "command": pa.array(np.where(scene_of % 3 == 0, "left", "straight").astype(object)),
            "command_source": pa.array(["wod_intent"] * n),
            "past": trajectory(np.arange(-15, 1) * 0.25),
            "future": trajectory(np.arange(1, 21) * 0.25),
            "calibrations": pa.nulls(n, TIMELINE.field("calibrations").type),
        }
    )
    return table.cast(TIMELINE)


def build_folder(out: Path, scenes: int, chunk_scenes: int) -> dict[str, Any]:
    """Manifests of the synthetic timeline for e2edriver at :data:`HZ`, as build-manifest lays them out."""
    import polars as pl
    import pyarrow.parquet as pq

    from tsfreq import __version__
    from tsfreq.adapters import ADAPTERS
    from tsfreq.hashing import content_hash_parquet
    from tsfreq.io import PartitionWriter, atomic_write_json, file_sha256
    from tsfreq.manifests.assemble import assemble
    from tsfreq.manifests.builder import partition_path, write_release
    from tsfreq.manifests.contracts import resolve_contracts
    from tsfreq.manifests.sampling import build_frame_index, canonical_hz, sample_anchors
    from tsfreq.manifests.validity import evaluate_frames
    from tsfreq.schema import DROPPED, MANIFEST, MANIFEST_SCHEMA_VERSION, TIMELINE_SCHEMA_VERSION

    contract = resolve_contracts(["e2edriver"])[0]
    rels = {hz: partition_path("waymo", contract.name, "train", hz) for hz in HZ}
    writers = {hz: (PartitionWriter(out / rel / "manifest.parquet", MANIFEST),
                    PartitionWriter(out / rel / "dropped.parquet", DROPPED)) for hz, rel in rels.items()}
    frames = 0
    for first in range(0, scenes, chunk_scenes):
        chunk = synthetic_timeline(first, min(chunk_scenes, scenes - first))
        frames += chunk.num_rows
        frame_df = pl.from_arrow(chunk.select(["scene_id", "frame", "t_us"]))
        assert isinstance(frame_df, pl.DataFrame)
        index = build_frame_index(frame_df)
        validity = evaluate_frames(chunk, index, contract, ADAPTERS["waymo"].camera_roles, None)
        for hz in HZ:
            anchors, dropped_grid = sample_anchors(index, hz)
            manifest, dropped = assemble(chunk, anchors, dropped_grid, validity, contract.name, "train", "waymo")
            writers[hz][0].write(manifest)
            writers[hz][1].write(dropped)
    for manifest_writer, dropped_writer in writers.values():
        manifest_writer.close()
        dropped_writer.close()
    inputs = {"dataset": "waymo", "fingerprint": {"synthetic": f"bench_stats v{GENERATOR_VERSION}, {scenes} scenes"},
              "timeline_content_hash": None}
    for hz, rel in rels.items():
        folder = out / rel
        reasons = pq.read_table(folder / "dropped.parquet", columns=["reason"])["reason"].value_counts().to_pylist()
        atomic_write_json(folder / "manifest.json", {
            "tsfreq_version": __version__, "manifest_schema_version": MANIFEST_SCHEMA_VERSION,
            "timeline_schema_version": TIMELINE_SCHEMA_VERSION,
            "partition": {"dataset": "waymo", "model": contract.name, "split": "train", "hz": canonical_hz(hz)},
            "rows": writers[hz][0].rows, "dropped_rows": writers[hz][1].rows,
            "dropped_by_reason": {r["values"]: r["counts"] for r in sorted(reasons, key=lambda r: r["values"])},
            "content_hash": content_hash_parquet(folder / "manifest.parquet"),
            "dropped_content_hash": content_hash_parquet(folder / "dropped.parquet"),
            "files": {name: file_sha256(folder / name) for name in ("manifest.parquet", "dropped.parquet")},
            "options": {"benchmark": "bench_stats"}, "contract": contract.as_record(), "inputs": inputs,
        })
    write_release(out)
    return {"frames": frames, "manifest_rows": sum(w[0].rows for w in writers.values()),
            "dropped_rows": sum(w[1].rows for w in writers.values())}


def peak_rss_mib() -> float:
    """This process's own peak RSS, MiB: VmHWM, since Linux carries ``ru_maxrss`` over fork + exec
    (a child of a large parent would report the parent's peak)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure_stats(out: Path) -> dict[str, float]:
    """Timed in this process: open_stats (file checks, views) and the full stats view."""
    from tsfreq.manifests.stats import compute_stats, open_stats

    start = time.perf_counter()
    con = open_stats(out)
    opened = time.perf_counter()
    table = compute_stats(con)
    done = time.perf_counter()
    return {"seconds": done - start, "open_seconds": opened - start, "compute_seconds": done - opened,
            "rows": table.num_rows, "peak_rss_mib": peak_rss_mib()}


def _files(out: Path, name: str) -> str:
    release = json.loads((out / "release.json").read_text())
    return "[" + ", ".join(f"'{out / p['path'] / name}'" for p in release["partitions"]) + "]"


def measure_count(out: Path) -> dict[str, float]:
    """Timed: a bare DuckDB count(*) over the same manifest and dropped files."""
    import duckdb

    con = duckdb.connect(":memory:")
    start = time.perf_counter()
    rows = con.execute(
        f"SELECT (SELECT count(*) FROM read_parquet({_files(out, 'manifest.parquet')}, hive_partitioning = true))"
        f" + (SELECT count(*) FROM read_parquet({_files(out, 'dropped.parquet')}, hive_partitioning = true))"
    ).fetchone()
    return {"seconds": time.perf_counter() - start, "rows": rows[0] if rows else 0, "peak_rss_mib": peak_rss_mib()}


def measure_scan(out: Path) -> dict[str, float]:
    """Timed: one pass over every manifest column the statistics read (no statistic computed)."""
    import duckdb

    con = duckdb.connect(":memory:")
    start = time.perf_counter()
    con.execute(
        "SELECT count(*), max(scene_id), sum(replica), sum(t_us), sum(frame), sum(snap_error_us), sum(speed), "
        "sum(x), sum(y), sum(len(context_frames)), sum(len(future)) "
        f"FROM read_parquet({_files(out, 'manifest.parquet')}, hive_partitioning = true)"
    ).fetchone()
    return {"seconds": time.perf_counter() - start, "peak_rss_mib": peak_rss_mib()}


MEASURES = {"stats": measure_stats, "count": measure_count, "scan": measure_scan}


def _child(kind: str, out: Path) -> dict[str, float]:
    done = subprocess.run([sys.executable, __file__, "--child", kind, "--work", str(out)],
                          capture_output=True, text=True, check=True)
    result: dict[str, float] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def prepared_folder(work: Path, scenes: int, chunk_scenes: int) -> tuple[Path, dict[str, Any], bool]:
    """The manifest folder for these parameters, built unless a complete one is already there."""
    params = {"generator": GENERATOR_VERSION, "scenes": scenes, "hz": list(HZ)}
    key = hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:12]
    out = work / f"waymo-{scenes}-{key}"
    marker = out / ".bench-complete.json"
    if marker.is_file():
        return out, json.loads(marker.read_text()), False
    if out.exists():
        shutil.rmtree(out)
    built = build_folder(out, scenes, chunk_scenes)
    marker.write_text(json.dumps(built))
    return out, built, True


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--scenes", type=int, default=2000)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--chunk-scenes", type=int, default=250)
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "tsfreq-bench-stats")
    parser.add_argument("--child", choices=sorted(MEASURES))
    args = parser.parse_args()
    if args.child:
        print(json.dumps(MEASURES[args.child](args.work)))
        return

    t0 = time.perf_counter()
    out, built, fresh = prepared_folder(args.work, args.scenes, args.chunk_scenes)
    build_s = time.perf_counter() - t0
    size_mib = sum(p.stat().st_size for p in out.rglob("*.parquet")) / 2**20
    runs: dict[str, list[dict[str, float]]] = {kind: [] for kind in MEASURES}
    for _ in range(args.runs):
        for kind in MEASURES:
            runs[kind].append(_child(kind, out))

    def med(kind: str, key: str) -> float:
        return median([r[key] for r in runs[kind]])

    stats_s, count_s, scan_s = med("stats", "seconds"), med("count", "seconds"), med("scan", "seconds")
    print(f"manifests: {args.scenes} scenes, {built['frames']} frames x 8 cameras -> e2edriver at "
          f"{', '.join(f'{h:g}' for h in HZ)} Hz: {built['manifest_rows']} anchors, {built['dropped_rows']} dropped, "
          f"{size_mib:.0f} MiB of Parquet ({'built' if fresh else 'reused'}, {build_s:.0f} s) in {out}")
    print(f"medians of {args.runs} runs, each in its own process")
    print(f"{'':40}{'wall s':>10}{'peak RSS MiB':>15}")
    rows = [
        ("stats (total)", stats_s, med("stats", "peak_rss_mib")),
        ("  open: file sha256 checks + views", med("stats", "open_seconds"), None),
        ("  every statistic (stats view)", med("stats", "compute_seconds"), None),
        ("floor: DuckDB count(*) (footers only)", count_s, med("count", "peak_rss_mib")),
        ("scan of the columns stats reads", scan_s, med("scan", "peak_rss_mib")),
    ]
    for label, seconds, rss in rows:
        print(f"{label:40}{seconds:>10.3f}{'' if rss is None else f'{rss:.0f}':>15}")
    print(f"ratio to count(*): {stats_s / count_s:.0f}; ratio to the column scan: {stats_s / scan_s:.2f}")
    emit(
        "stats",
        {
            "scenes": args.scenes,
            "frames": built["frames"],
            "frequencies_hz": list(HZ),
            "manifest_rows": built["manifest_rows"],
            "dropped_rows": built["dropped_rows"],
            "parquet_mib": round(size_mib, 1),
            "runs": args.runs,
            "stats_seconds": round(stats_s, 3),
            "stats_open_seconds": round(med("stats", "open_seconds"), 3),
            "stats_compute_seconds": round(med("stats", "compute_seconds"), 3),
            "stats_peak_rss_mib": round(med("stats", "peak_rss_mib"), 1),
            "count_seconds": round(count_s, 4),
            "count_peak_rss_mib": round(med("count", "peak_rss_mib"), 1),
            "scan_seconds": round(scan_s, 3),
            "scan_peak_rss_mib": round(med("scan", "peak_rss_mib"), 1),
            "ratio_to_floor": round(stats_s / count_s, 1),
            "ratio_to_scan": round(stats_s / scan_s, 2),
        },
    )


if __name__ == "__main__":
    main()
