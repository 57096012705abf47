"""``tsfreq stats`` over Waymo-scale manifests, as a whole command, against a scan of the columns it reads.

The manifests: a synthetic Waymo-like timeline of 2,000 scenes x 20 s at 10 Hz x 8
cameras (embedded 4 Hz past and future, no global pose, as the Waymo adapter writes it;
frame times jittered by up to 0.5 ms, 0.5 % of frames missing and 0.2 % missing a camera,
so that gaps are irregular and anchors are dropped) goes through Sample_f, Valid_m and
assemble for e2edriver at 2, 4, 6, 8 and 10 Hz, a chunk of scenes at a time, into a
manifest folder with sidecars and release.json. It is built once and reused (``--work``).

Every side is a whole process, run in paired rounds (order rotating each round), medians and
[min-max] over rounds:

* ``command``: ``tsfreq stats OUT --json`` from interpreter start to exit;
* ``in_process``: ``open_stats`` (file sha256 checks, views) + ``compute_stats``, timed inside
  its process after imports (reported with its open / compute split);
* ``floor``: DuckDB scanning every column of the manifest and dropped files that ``stats.sql``
  names (each value hashed, nothing computed): the least any statistic over them must read;
* extras, labelled: ``count(*)`` over the same files (DuckDB answers it from the Parquet
  footers alone, so it reads almost nothing: not a floor), the sha256 of the same files (what
  the open step's file checks cost at least), and ``python -c 'import tsfreq.cli'`` (start-up).

Run: python benchmarks/bench_stats.py [--scenes 2000] [--rounds 3] [--work DIR] [--quick]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (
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
    tsfreq_argv,
)

HZ = (2.0, 4.0, 6.0, 8.0, 10.0)
ROLES = ("front", "front_left", "front_right", "side_left", "side_right", "rear_left", "rear", "rear_right")
NAMES = ("FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT", "REAR_LEFT", "REAR", "REAR_RIGHT")
GENERATOR_VERSION = 2  # 2: the layout of tsfreq.manifests.layout (keys in the path only, _ files)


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
    from tsfreq.hashing import HASH_VERSION, content_hash_parquet
    from tsfreq.io import PartitionWriter, atomic_write_json, file_sha256
    from tsfreq.manifests.assemble import assemble
    from tsfreq.manifests.builder import write_release
    from tsfreq.manifests.contracts import resolve_contracts
    from tsfreq.manifests.layout import (
        DROPPED_FILE,
        DROPPED_STORED,
        MANIFEST_FILE,
        MANIFEST_STORED,
        PARQUET_FILES,
        SIDECAR_FILE,
        partition_path,
    )
    from tsfreq.manifests.sampling import build_frame_index, canonical_hz, sample_anchors
    from tsfreq.manifests.validity import evaluate_frames
    from tsfreq.schema import MANIFEST_SCHEMA_VERSION, TIMELINE_SCHEMA_VERSION

    contract = resolve_contracts(["e2edriver"])[0]
    rels = {hz: partition_path("waymo", contract.name, "train", hz) for hz in HZ}
    writers = {hz: (PartitionWriter(out / rel / MANIFEST_FILE, MANIFEST_STORED),
                    PartitionWriter(out / rel / DROPPED_FILE, DROPPED_STORED)) for hz, rel in rels.items()}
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
        reasons = pq.read_table(folder / DROPPED_FILE, columns=["reason"])["reason"].value_counts().to_pylist()
        atomic_write_json(folder / SIDECAR_FILE, {
            "tsfreq_version": __version__, "manifest_schema_version": MANIFEST_SCHEMA_VERSION,
            "timeline_schema_version": TIMELINE_SCHEMA_VERSION,
            "partition": {"dataset": "waymo", "model": contract.name, "split": "train", "hz": canonical_hz(hz)},
            "rows": writers[hz][0].rows, "dropped_rows": writers[hz][1].rows,
            "dropped_by_reason": {r["values"]: r["counts"] for r in sorted(reasons, key=lambda r: r["values"])},
            "content_hash_version": HASH_VERSION, "content_hash": content_hash_parquet(folder / MANIFEST_FILE),
            "dropped_content_hash": content_hash_parquet(folder / DROPPED_FILE),
            "files": {name: file_sha256(folder / name) for name in PARQUET_FILES},
            "options": {"benchmark": "bench_stats"}, "contract": contract.as_record(), "inputs": inputs,
        })
    write_release(out)
    return {"frames": frames, "manifest_rows": sum(w[0].rows for w in writers.values()),
            "dropped_rows": sum(w[1].rows for w in writers.values())}


def measure_stats(out: Path) -> dict[str, float]:
    """Timed in this process: open_stats (file checks, views) and the full stats view."""
    from tsfreq.manifests.stats import compute_stats, open_stats

    start = time.perf_counter()
    con = open_stats(out)
    opened = time.perf_counter()
    table = compute_stats(con)
    done = time.perf_counter()
    return {"seconds": done - start, "open_seconds": opened - start, "compute_seconds": done - opened,
            "rows": table.num_rows}


def _files(out: Path, name: str) -> str:
    from tsfreq.manifests.layout import RELEASE_FILE

    release = json.loads((out / RELEASE_FILE).read_text())
    return "[" + ", ".join(f"'{out / p['path'] / name}'" for p in release["partitions"]) + "]"


def stats_columns() -> dict[str, list[str]]:
    """Columns of the manifest and dropped schemas that stats.sql names (comments left out), per file.

    The partition keys come from the path (hive partitioning), as ``open_stats`` reads them;
    the other columns from the files (:data:`~tsfreq.manifests.layout.MANIFEST_STORED`,
    :data:`~tsfreq.manifests.layout.DROPPED_STORED`). A name in the SQL is not proof the column
    is read, so the scan over them is, if anything, a slightly high floor; it never leaves out
    a column the statistics need.
    """
    import re

    from tsfreq.manifests.layout import DROPPED_FILE, DROPPED_STORED, KEYS, MANIFEST_FILE, MANIFEST_STORED
    from tsfreq.manifests.stats import stats_sql

    words = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", re.sub(r"--[^\n]*", "", stats_sql())))
    keys = [k for k in KEYS if k in words]
    return {MANIFEST_FILE: keys + [c for c in MANIFEST_STORED.names if c in words],
            DROPPED_FILE: keys + [c for c in DROPPED_STORED.names if c in words]}


def measure_scan(out: Path) -> dict[str, Any]:
    """Timed: one pass over every manifest and dropped column stats.sql names (values hashed, no statistic)."""
    import duckdb

    columns = stats_columns()
    con = duckdb.connect(":memory:")
    start = time.perf_counter()
    for name, names in columns.items():
        hashed = ", ".join(f'max(hash("{c}"))' for c in names)
        con.execute(f"SELECT count(*), {hashed} FROM read_parquet({_files(out, name)}, hive_partitioning = true)"
                    ).fetchone()
    return {"seconds": time.perf_counter() - start, "columns": columns}


def measure_count(out: Path) -> dict[str, float]:
    """Timed: a bare DuckDB count(*) over the same manifest and dropped files (footers only)."""
    import duckdb

    from tsfreq.manifests.layout import DROPPED_FILE, MANIFEST_FILE

    con = duckdb.connect(":memory:")
    start = time.perf_counter()
    rows = con.execute(
        f"SELECT (SELECT count(*) FROM read_parquet({_files(out, MANIFEST_FILE)}, hive_partitioning = true))"
        f" + (SELECT count(*) FROM read_parquet({_files(out, DROPPED_FILE)}, hive_partitioning = true))"
    ).fetchone()
    return {"seconds": time.perf_counter() - start, "rows": rows[0] if rows else 0}


def measure_sha256(out: Path) -> dict[str, float]:
    """Timed: sha256 of every manifest and dropped file (the least the open step's file checks cost)."""
    from tsfreq.io import file_sha256

    files = sorted(out.rglob("*.parquet"))
    start = time.perf_counter()
    for path in files:
        file_sha256(path)
    return {"seconds": time.perf_counter() - start, "files": len(files)}


MEASURES = {"stats": measure_stats, "count": measure_count, "scan": measure_scan, "sha256": measure_sha256}


def prepared_folder(work: Path, scenes: int, chunk_scenes: int) -> tuple[Path, dict[str, Any], bool]:
    """The manifest folder for these parameters, built (in a child process) unless a complete one is there."""
    params = {"generator": GENERATOR_VERSION, "scenes": scenes, "hz": list(HZ)}
    key = hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:12]
    out = work / f"waymo-{scenes}-{key}"
    marker = out / ".bench-complete.json"
    if marker.is_file():
        return out, json.loads(marker.read_text()), False
    if out.exists():
        shutil.rmtree(out)
    run_process([sys.executable, __file__, "--child", "build", "--work", str(out), "--scenes", str(scenes),
                 "--chunk-scenes", str(chunk_scenes)])
    return out, json.loads(marker.read_text()), True


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--scenes", type=int, default=2000)
    parser.add_argument("--rounds", "--runs", type=int, default=3, dest="rounds")
    parser.add_argument("--chunk-scenes", type=int, default=250)
    parser.add_argument("--quick", action="store_true", help="smoke run: 200 scenes, 2 rounds")
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "tsfreq-bench-stats")
    parser.add_argument("--child", choices=[*sorted(MEASURES), "build"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child == "build":
        built = build_folder(args.work, args.scenes, args.chunk_scenes)
        (args.work / ".bench-complete.json").write_text(json.dumps(built))
        return
    if args.child:
        print(json.dumps({**MEASURES[args.child](args.work), "peak_rss_mib": peak_rss_mib()}))
        return
    if args.quick:
        args.scenes, args.rounds = 200, 2

    t0 = time.perf_counter()
    out, built, fresh = prepared_folder(args.work, args.scenes, args.chunk_scenes)
    build_s = time.perf_counter() - t0
    size_mib = sum(p.stat().st_size for p in out.rglob("*.parquet")) / 2**20
    env = child_env()

    def child(kind: str) -> Callable[[], dict[str, Any]]:
        def side() -> dict[str, Any]:
            run = run_process([sys.executable, __file__, "--child", kind, "--work", str(out)], env=env)
            return {**run.record(), **run.last_json()}
        return side

    def command() -> dict[str, Any]:
        run = run_process(tsfreq_argv("stats", str(out), "--json"), env=env)
        return {**run.record(), "rows": len(json.loads(run.stdout))}

    def startup() -> dict[str, Any]:
        return run_process(python_argv("import tsfreq.cli"), env=env).record()

    runs = paired_rounds({"command": command, "in_process": child("stats"), "floor": child("scan"),
                          "count": child("count"), "sha256": child("sha256"), "startup": startup},
                         args.rounds, log_stderr)

    def w(kind: str, key: str = "process_seconds") -> dict[str, Any]:
        return field_spread(runs[kind], key)

    to_floor = paired_ratios(runs["command"], runs["floor"], "process_seconds")
    to_floor_in = paired_ratios(runs["in_process"], runs["floor"], "seconds")
    to_count = paired_ratios(runs["in_process"], runs["count"], "seconds")
    print(f"manifests: {args.scenes} scenes, {built['frames']} frames x 8 cameras -> e2edriver at "
          f"{', '.join(f'{h:g}' for h in HZ)} Hz: {built['manifest_rows']} anchors, {built['dropped_rows']} dropped, "
          f"{size_mib:.0f} MiB of Parquet ({'built' if fresh else 'reused'}, {build_s:.0f} s) in {out}")
    print(f"median [min-max] of {args.rounds} paired rounds, every side its own process")
    print(f"{'':52}{'process wall s':>22}{'in-process s':>22}{'peak RSS MiB':>20}")
    rows = [
        ("tsfreq stats --json (whole command)", "command", False),
        ("stats in process: open + every statistic", "in_process", True),
        ("floor: scan of the columns stats.sql names", "floor", True),
        ("extra: count(*) (Parquet footers only, not a floor)", "count", True),
        ("extra: sha256 of the same files", "sha256", True),
        ("extra: python -c 'import tsfreq.cli'", "startup", False),
    ]
    for label, kind, inner in rows:
        print(f"{label:52}{fmt_spread(w(kind)):>22}{fmt_spread(w(kind, 'seconds')) if inner else '':>22}"
              f"{fmt_spread(w(kind, 'peak_rss_mib'), digits=0):>20}")
    print(f"  in process: open (file sha256 checks + views) {fmt_spread(w('in_process', 'open_seconds'))} s, "
          f"every statistic {fmt_spread(w('in_process', 'compute_seconds'))} s")
    print(f"ratio to the column-scan floor: whole processes {fmt_spread(to_floor)}, in process "
          f"{fmt_spread(to_floor_in)}; to footer-only count(*) (in process): {fmt_spread(to_count, digits=0)}")
    emit(
        "stats",
        {
            "scenes": args.scenes,
            "frames": built["frames"],
            "frequencies_hz": list(HZ),
            "manifest_rows": built["manifest_rows"],
            "dropped_rows": built["dropped_rows"],
            "parquet_mib": round(size_mib, 1),
            "rounds": args.rounds,
            "floor_columns": runs["floor"][0]["columns"],
            "command_process_s": w("command"),
            "command_peak_rss_mib": field_spread(runs["command"], "peak_rss_mib", 1),
            "stats_in_process_s": w("in_process", "seconds"),
            "stats_open_s": w("in_process", "open_seconds"),
            "stats_compute_s": w("in_process", "compute_seconds"),
            "stats_peak_rss_mib": field_spread(runs["in_process"], "peak_rss_mib", 1),
            "floor_scan_process_s": w("floor"),
            "floor_scan_in_process_s": w("floor", "seconds"),
            "floor_scan_peak_rss_mib": field_spread(runs["floor"], "peak_rss_mib", 1),
            "extra_footer_count_in_process_s": field_spread(runs["count"], "seconds", 4),
            "extra_sha256_in_process_s": w("sha256", "seconds"),
            "startup_import_tsfreq_cli_s": w("startup"),
            "ratio_to_floor": to_floor["median"],
            "ratio_to_floor_whole_process": to_floor,
            "ratio_to_floor_in_process": to_floor_in,
            "extra_ratio_to_footer_count": to_count,
        },
        quick=args.quick,
    )


if __name__ == "__main__":
    main()
