"""nuScenes indexing at trainval scale: tsfreq's adapter against nuscenes-devkit, same tables, same run.

Generates trainval-scale native tables (850 scenes of ~20 s: ~2.6 M sample_data and as many
ego_pose records, ~1.3 GB + 0.5 GB of JSON, CAN-bus files for half the scenes, no images) with
``tsfreq.adapters.nuscenes_fixture.generate_trainval``, then measures, each in its own
subprocess so that peak RSS is the process's own (``wait4`` rusage):

* ``ours``: ``tsfreq.adapters.nuscenes.index_dataset`` (timeline + dense poses + fingerprint);
* ``devkit``: ``NuScenes(version, dataroot)`` loading the tables, then walking every scene's six
  camera chains from the first sample through ``next``, fetching each record's ego pose and
  calibrated sensor, the way users collect camera sweeps;
* ``devkit_no_thp``: the same with transparent huge pages off for the process, which tsfreq's
  adapter does for itself (see ``_without_transparent_huge_pages``): the comparison on equal terms;
* ``floor``: DuckDB scanning just the needed columns of sample_data and ego_pose (no joins), the
  cost of reading the JSON at all.

Runs alternate (ours, devkit, devkit_no_thp, floor, ...) and figures are medians over ``--runs``. Work time is
measured inside each child, after its imports. Targets (issue 3): ours at least 5x faster than
the devkit's load + walk, with at most a third of its peak memory. Prints a table, then one JSON
line, also written to benchmarks/results/nuscenes_index.json.

    python benchmarks/bench_nuscenes_index.py [--runs 3] [--data DIR] [--keep]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # run from a checkout without installing
RESULTS = HERE / "results" / "nuscenes_index.json"
VERSION = "v1.0-trainval"
CAMERAS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")
TARGET_SPEEDUP = 5.0
TARGET_MEMORY_RATIO = 1 / 3


def child_ours(root: Path) -> dict[str, Any]:
    from tsfreq.adapters import IndexOptions
    from tsfreq.adapters.nuscenes import index_dataset

    start = time.perf_counter()
    result = index_dataset(root, IndexOptions())
    seconds = time.perf_counter() - start
    return {
        "seconds": seconds,
        "frames": result.timeline.num_rows,
        "poses": result.poses.num_rows if result.poses is not None else 0,
        "camera_records": int(sum(result.timeline["cameras"].combine_chunks().value_lengths().to_numpy())),
    }


def child_devkit(root: Path) -> dict[str, Any]:
    """The devkit as users run it."""
    return devkit_load_and_walk(root)


def child_devkit_no_thp(root: Path) -> dict[str, Any]:
    """The devkit on equal terms: transparent huge pages off, as tsfreq's adapter sets for itself."""
    import ctypes

    ctypes.CDLL(None).prctl(41, 1, 0, 0, 0)  # PR_SET_THP_DISABLE
    return devkit_load_and_walk(root)


def devkit_load_and_walk(root: Path) -> dict[str, Any]:
    os.environ.setdefault("MPLBACKEND", "Agg")
    from nuscenes.nuscenes import NuScenes

    start = time.perf_counter()
    nusc = NuScenes(version=VERSION, dataroot=str(root), verbose=False)
    loaded = time.perf_counter() - start
    walked = 0
    for scene in nusc.scene:
        sample = nusc.get("sample", scene["first_sample_token"])
        for channel in CAMERAS:
            token = sample["data"].get(channel)
            while token:
                record = nusc.get("sample_data", token)
                pose = nusc.get("ego_pose", record["ego_pose_token"])
                calibration = nusc.get("calibrated_sensor", record["calibrated_sensor_token"])
                _ = (
                    record["timestamp"],
                    record["filename"],
                    pose["translation"],
                    calibration["camera_intrinsic"],
                )
                walked += 1
                token = record["next"]
    return {"seconds": time.perf_counter() - start, "load_seconds": loaded, "camera_records_walked": walked}


def child_floor(root: Path) -> dict[str, Any]:
    import duckdb

    tables = root / VERSION
    start = time.perf_counter()
    con = duckdb.connect()
    rows = {}
    for name, columns in (
        (
            "sample_data",
            "token: 'VARCHAR', sample_token: 'VARCHAR', ego_pose_token: 'VARCHAR', "
            "calibrated_sensor_token: 'VARCHAR', timestamp: 'BIGINT', filename: 'VARCHAR', "
            "width: 'INTEGER', height: 'INTEGER'",
        ),
        ("ego_pose", "token: 'VARCHAR', timestamp: 'BIGINT', translation: 'DOUBLE[]', rotation: 'DOUBLE[]'"),
    ):
        query = f"SELECT * FROM read_json('{tables / (name + '.json')}', format = 'array', columns = {{{columns}}})"
        rows[name] = con.sql(query).to_arrow_table().num_rows
    return {"seconds": time.perf_counter() - start, **rows}


CHILDREN = {
    "ours": child_ours,
    "devkit": child_devkit,
    "devkit_no_thp": child_devkit_no_thp,
    "floor": child_floor,
}


def run_child(kind: str, root: Path) -> dict[str, Any]:
    """Run one measurement in a fresh interpreter; adds its peak RSS and whole-process wall time."""
    start = time.perf_counter()
    process = subprocess.Popen(
        [sys.executable, __file__, "--child", kind, "--data", str(root)],
        stdout=subprocess.PIPE,
        env={**os.environ, "MPLBACKEND": "Agg"},
    )
    assert process.stdout is not None
    output = process.stdout.read()
    _, status, usage = os.wait4(process.pid, 0)
    process.returncode = os.waitstatus_to_exitcode(status)
    if process.returncode != 0:
        raise SystemExit(f"child {kind} failed with exit code {process.returncode}")
    record = json.loads(output.decode().strip().splitlines()[-1])
    record["peak_rss_gib"] = usage.ru_maxrss * 1024 / 2**30  # Linux reports KiB
    record["process_seconds"] = time.perf_counter() - start
    record["cpu_seconds"] = usage.ru_utime + usage.ru_stime  # whole process, imports included
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument(
        "--data", type=Path, help="existing generated root (default: generate into a temp dir)"
    )
    parser.add_argument("--keep", action="store_true", help="keep the generated tables")
    parser.add_argument("--child", choices=sorted(CHILDREN), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(CHILDREN[args.child](args.data)))
        return

    from tsfreq.adapters.nuscenes_fixture import generate_trainval

    scratch = None
    root = args.data
    if root is None or not (root / VERSION / "sample_data.json").is_file():
        scratch = Path(tempfile.mkdtemp(prefix="tsfreq-bench-nuscenes-"))
        root = root or scratch / "nuscenes"
        started = time.perf_counter()
        generate_trainval(root)
        print(f"generated {root} in {time.perf_counter() - started:.0f} s", file=sys.stderr)
    try:
        measured = measure(root, args.runs)
    finally:
        if scratch is not None and not args.keep:
            shutil.rmtree(scratch, ignore_errors=True)
    report(measured)


def measure(root: Path, runs: int) -> dict[str, Any]:
    tables = root / VERSION
    samples: dict[str, list[dict[str, Any]]] = {kind: [] for kind in CHILDREN}
    for run in range(runs):
        for kind in CHILDREN:
            samples[kind].append(run_child(kind, root))
            print(f"run {run + 1}/{runs} {kind}: {samples[kind][-1]['seconds']:.2f} s", file=sys.stderr)
    counts = {name: samples["floor"][0][name] for name in ("sample_data", "ego_pose")}
    return {
        "counts": counts,
        "bytes": {name: (tables / f"{name}.json").stat().st_size for name in ("sample_data", "ego_pose")},
        "samples": samples,
    }


def median(samples: list[dict[str, Any]], key: str) -> float:
    return float(statistics.median(s[key] for s in samples))


def report(measured: dict[str, Any]) -> None:
    samples = measured["samples"]
    ours_s, devkit_s = median(samples["ours"], "seconds"), median(samples["devkit"], "seconds")
    devkit_load_s, floor_s = median(samples["devkit"], "load_seconds"), median(samples["floor"], "seconds")
    fair_s, fair_rss = (
        median(samples["devkit_no_thp"], "seconds"),
        median(samples["devkit_no_thp"], "peak_rss_gib"),
    )
    ours_rss, devkit_rss = median(samples["ours"], "peak_rss_gib"), median(samples["devkit"], "peak_rss_gib")
    ours_cpu, devkit_cpu = median(samples["ours"], "cpu_seconds"), median(samples["devkit"], "cpu_seconds")
    # each round runs ours and the devkit back to back: the per-round ratio is the least exposed to
    # other load on a shared machine
    rounds = [d["seconds"] / o["seconds"] for o, d in zip(samples["ours"], samples["devkit"], strict=True)]
    floor_rss = median(samples["floor"], "peak_rss_gib")
    speedup, memory_ratio = devkit_s / ours_s, ours_rss / devkit_rss
    rows = [
        ("tsfreq index_dataset", ours_s, ours_rss),
        ("devkit load", devkit_load_s, devkit_rss),
        ("devkit load + camera walk", devkit_s, devkit_rss),
        ("devkit load + walk, THP off like ours", fair_s, fair_rss),
        ("floor: DuckDB scan of used columns", floor_s, floor_rss),
    ]
    print(
        f"nuScenes trainval-scale indexing: {measured['counts']['sample_data']:,} sample_data "
        f"({measured['bytes']['sample_data'] / 1e9:.2f} GB), {measured['counts']['ego_pose']:,} ego_pose "
        f"({measured['bytes']['ego_pose'] / 1e9:.2f} GB); medians of {len(samples['ours'])} runs"
    )
    print(f"{'':38} {'seconds':>9} {'peak RSS GiB':>13}")
    for name, seconds, rss in rows:
        print(f"{name:38} {seconds:9.2f} {rss:13.2f}")
    print(f"speedup vs devkit load + walk: {speedup:.1f}x (target >= {TARGET_SPEEDUP:g}x)")
    print(
        f"  per round: {', '.join(f'{r:.1f}x' for r in rounds)}; in CPU seconds: {devkit_cpu / ours_cpu:.1f}x"
    )
    print(f"memory vs devkit: {memory_ratio:.2f} (target <= {TARGET_MEMORY_RATIO:.2f})")
    print(f"tsfreq over the DuckDB scan floor: {ours_s / floor_s:.2f}x")
    result = {
        "benchmark": "nuscenes_index",
        "scenes": 850,
        "sample_data": measured["counts"]["sample_data"],
        "ego_pose": measured["counts"]["ego_pose"],
        "sample_data_json_bytes": measured["bytes"]["sample_data"],
        "ego_pose_json_bytes": measured["bytes"]["ego_pose"],
        "runs": len(samples["ours"]),
        "ours_s": round(ours_s, 3),
        "devkit_load_s": round(devkit_load_s, 3),
        "devkit_load_walk_s": round(devkit_s, 3),
        "floor_s": round(floor_s, 3),
        "ours_peak_rss_gib": round(ours_rss, 3),
        "devkit_peak_rss_gib": round(devkit_rss, 3),
        "speedup_vs_devkit": round(speedup, 2),
        "speedup_per_round": [round(r, 2) for r in rounds],
        "devkit_no_thp_load_walk_s": round(fair_s, 3),
        "speedup_vs_devkit_no_thp": round(fair_s / ours_s, 2),
        "ours_cpu_s": round(ours_cpu, 3),
        "devkit_cpu_s": round(devkit_cpu, 3),
        "cpu_speedup_vs_devkit": round(devkit_cpu / ours_cpu, 2),
        "memory_ratio_vs_devkit": round(memory_ratio, 3),
        "ratio_to_floor": round(ours_s / floor_s, 2),
        "target_speedup": TARGET_SPEEDUP,
        "target_memory_ratio": round(TARGET_MEMORY_RATIO, 3),
        "meets_targets": bool(speedup >= TARGET_SPEEDUP and memory_ratio <= TARGET_MEMORY_RATIO),
        "all_runs": {
            kind: [{k: round(v, 3) if isinstance(v, float) else v for k, v in s.items()} for s in runs]
            for kind, runs in samples.items()
        },
        "cpus": os.cpu_count(),
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
