"""nuScenes indexing as a whole command: ``tsfreq index`` against nuscenes-devkit, paired, at 85 and 850 scenes.

Tables come from ``tsfreq.sample_data.nuscenes.generate`` (scenes of 20.5 s, the
trainval layout, no images): 850 scenes is trainval scale (~2.6 M sample_data and as many
ego_pose records, ~1.9 GB of JSON), 85 a tenth of it. They are generated once (in a child
process) and reused from ``--work``. Every side is a whole process, from interpreter start to
exit, run in paired rounds (order rotating each round; see ``_common.paired_rounds``):

* ``tsfreq``: ``tsfreq index --dataset nuscenes --root R --out O`` (imports, JSON scans,
  timeline and poses, their Parquet write, content hashes, input digest, index.json);
* ``devkit``: ``NuScenes(version, dataroot)`` loading the tables, then a walk of every scene's
  six camera sweep chains from the first sample through ``next``, fetching each record's ego
  pose and calibrated sensor: what a user of the devkit runs to collect camera sweeps;
* ``floor``: DuckDB ``read_json`` of only the needed columns of sample_data and ego_pose, the
  two files at once on two connections (DuckDB parses one JSON array on one thread): the
  cost of reading the JSON at all, named for what it is.

Figures: medians and [min-max] over rounds of the whole-process wall time, CPU time and peak
RSS of the process tree; speed and memory ratios are medians of per-round ratios. Each child
also reports its in-process time (after imports). Then one further in-process run breaks the
tsfreq command down (imports, read phase = JSON scans with the input digest beside them,
compute, timeline + poses Parquet write, content hashing, output sha256, and the input digest
alone on one core) by timing the library functions it calls (``_common.CallTimer``).

Targets (issue 14): tsfreq at least 5x faster than the devkit's load + walk and at most a
third of its peak memory, as whole commands. Default: 85 and 850 scenes, 3 rounds (about
5-6 minutes on an idle 2-core machine once the tables exist, the devkit is most of it;
generating them takes another 1-2 minutes the first time); ``--quick``: 85 scenes, 2 rounds.
``--devkit-no-thp`` adds the devkit with transparent huge pages off for its process, as
tsfreq's adapter sets for itself: the comparison on equal terms, beside the one users get.

    python benchmarks/bench_nuscenes_index.py [--scenes 85,850] [--rounds 3] [--work DIR] [--quick]
                                              [--devkit-no-thp]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(1, str(HERE.parent))  # run from a checkout without installing
from _common import (  # noqa: E402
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
    tsfreq_argv,
)

VERSION = "v1.0-trainval"
SCENE_SECONDS = 20.5
CAMERAS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")
TARGET_SPEEDUP = 5.0
TARGET_MEMORY_RATIO = 1 / 3
GENERATOR_VERSION = 1
READ_PHASE = "read: JSON scans, small tables, CAN, input digest beside"
FLOOR_COLUMNS = {
    "sample_data": (
        "token: 'VARCHAR', sample_token: 'VARCHAR', ego_pose_token: 'VARCHAR', "
        "calibrated_sensor_token: 'VARCHAR', timestamp: 'BIGINT', filename: 'VARCHAR', "
        "width: 'INTEGER', height: 'INTEGER'"
    ),
    "ego_pose": "token: 'VARCHAR', timestamp: 'BIGINT', translation: 'DOUBLE[]', rotation: 'DOUBLE[]'",
}


# --------------------------------------------------------------------------- children (one process each)


def child_generate(root: Path, scenes: int) -> dict[str, Any]:
    from tsfreq.sample_data.nuscenes import generate

    start = time.perf_counter()
    generate(root, scenes=scenes, scene_seconds=SCENE_SECONDS, images=False, image_size=(1600, 900),
             version=VERSION)
    return {"seconds": time.perf_counter() - start}


def child_devkit(root: Path) -> dict[str, Any]:
    """The devkit as users run it: load the tables, walk the six camera chains of every scene."""
    start = time.perf_counter()
    from nuscenes.nuscenes import NuScenes

    imported = time.perf_counter()
    nusc = NuScenes(version=VERSION, dataroot=str(root), verbose=False)
    loaded = time.perf_counter()
    walked = 0
    for scene in nusc.scene:
        sample = nusc.get("sample", scene["first_sample_token"])
        for channel in CAMERAS:
            token = sample["data"].get(channel)
            while token:
                record = nusc.get("sample_data", token)
                pose = nusc.get("ego_pose", record["ego_pose_token"])
                calibration = nusc.get("calibrated_sensor", record["calibrated_sensor_token"])
                _ = (record["timestamp"], record["filename"], pose["translation"], calibration["camera_intrinsic"])
                walked += 1
                token = record["next"]
    done = time.perf_counter()
    return {"import_seconds": imported - start, "load_seconds": loaded - imported, "walk_seconds": done - loaded,
            "seconds": done - imported, "camera_records_walked": walked}


def child_devkit_no_thp(root: Path) -> dict[str, Any]:
    """The devkit with transparent huge pages off for the process (PR_SET_THP_DISABLE), as tsfreq does."""
    import ctypes

    ctypes.CDLL(None).prctl(41, 1, 0, 0, 0)
    return child_devkit(root)


def _scan(path: Path, columns: str) -> tuple[int, float]:
    import duckdb

    start = time.perf_counter()
    con = duckdb.connect(config={"threads": 1})
    try:
        query = f"SELECT * FROM read_json('{path}', format = 'array', columns = {{{columns}}})"
        rows = con.sql(query).to_arrow_table().num_rows
    finally:
        con.close()
    return rows, time.perf_counter() - start


def child_floor(root: Path) -> dict[str, Any]:
    """DuckDB read_json of the needed columns of both big tables, concurrently, to Arrow."""
    import duckdb  # noqa: F401  (imported before the clock starts, as the other sides' imports are)

    tables = root / VERSION
    start = time.perf_counter()
    found: dict[str, tuple[int, float]] = {}

    def scan(name: str) -> None:
        found[name] = _scan(tables / f"{name}.json", FLOOR_COLUMNS[name])

    threads = [threading.Thread(target=scan, args=(name,)) for name in FLOOR_COLUMNS]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    seconds = time.perf_counter() - start
    return {"seconds": seconds, **{name: rows for name, (rows, _) in found.items()},
            **{f"{name}_seconds": s for name, (_, s) in found.items()}}


def child_breakdown(root: Path, out: Path) -> dict[str, Any]:
    """The ``tsfreq index`` command in this process, its phases timed by wrapping library functions.

    As the console script does (``tsfreq.cli.run``), pyarrow is kept from importing pandas;
    this process then exits the ordinary way (with teardown), which the timed command skips.
    """
    start = time.perf_counter()
    import tsfreq.cli

    tsfreq.cli.pyarrow_without_pandas()
    import tsfreq.adapters.nuscenes
    import tsfreq.hashing
    import tsfreq.io
    import tsfreq.timeline
    from tsfreq.adapters.base import digest_name, file_digest

    imported = time.perf_counter()
    timer = (
        CallTimer()
        .wrap("tsfreq.adapters.nuscenes", "index_dataset", "index_dataset (read + compute)")
        .wrap("tsfreq.adapters.nuscenes", "_read_inputs", READ_PHASE)
        .wrap("tsfreq.adapters.nuscenes", "_scan", "JSON scans, summed over tables (the two big ones run at once)")
        .wrap("tsfreq.adapters.nuscenes", "_read_can", "CAN-bus files")
        .wrap("tsfreq.adapters.nuscenes", "file_digest", "input digest, summed over files (beside the scans)")
        .wrap("tsfreq.timeline", "write_index", "write step (all of it, wall)")
        .wrap("tsfreq.timeline", "write_parquet", "timeline + poses Parquet write (summed over 2 threads)")
        .wrap("tsfreq.timeline", "content_hash", "content hashing, timeline + poses (summed over 2 threads)")
        .wrap("tsfreq.timeline", "file_sha256", "output file sha256")
    )
    with timer.active():
        tsfreq.cli.app(["index", "--dataset", "nuscenes", "--root", str(root), "--out", str(out)],
                       standalone_mode=False)
    command = time.perf_counter() - imported
    inputs = sorted((root / VERSION).glob("*.json")) + sorted((root / "can_bus").glob("*.json"))
    hash_start = time.perf_counter()
    for path in inputs:
        file_digest(path)
    alone = time.perf_counter() - hash_start
    return {"import_seconds": imported - start, "command_seconds": command, "phases": timer.record(),
            "input_digest": digest_name(), "input_digest_alone_seconds": alone, "input_bytes": sum(p.stat().st_size for p in inputs),
            "peak_rss_mib": peak_rss_mib()}


CHILDREN = ("generate", "devkit", "devkit_no_thp", "floor", "breakdown")


def child_main(args: argparse.Namespace) -> None:
    if args.child == "generate":
        result = child_generate(args.data, args.scenes_one)
    elif args.child == "devkit":
        result = child_devkit(args.data)
    elif args.child == "devkit_no_thp":
        result = child_devkit_no_thp(args.data)
    elif args.child == "floor":
        result = child_floor(args.data)
    else:
        result = child_breakdown(args.data, args.out)
    print(json.dumps(result))


def self_argv(*args: str) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), *args]


# --------------------------------------------------------------------------- the run


def prepared_root(work: Path, scenes: int) -> tuple[Path, float | None]:
    """The generated tables for ``scenes``, made (in a child process) unless complete ones are there."""
    root = work / f"nuscenes-{scenes}-g{GENERATOR_VERSION}"
    marker = root / ".bench-complete.json"
    if marker.is_file():
        return root, None
    if root.exists():
        shutil.rmtree(root)
    run = run_process(self_argv("--child", "generate", "--data", str(root), "--scenes-one", str(scenes)))
    marker.write_text(json.dumps({"scenes": scenes}))
    return root, run.seconds


def measure(root: Path, rounds: int, scratch: Path, no_thp: bool = False) -> dict[str, Any]:
    env = child_env()

    def tsfreq_side() -> dict[str, Any]:
        out = Path(tempfile.mkdtemp(prefix="out-", dir=scratch))
        try:
            run = run_process(tsfreq_argv("index", "--dataset", "nuscenes", "--root", str(root), "--out", str(out),
                                          "--json"), env=env)
            record = json.loads(run.stdout)
            return {**run.record(), "frames": record["frames"], "poses": record.get("poses")}
        finally:
            shutil.rmtree(out, ignore_errors=True)

    def devkit(kind: str) -> Callable[[], dict[str, Any]]:
        def side() -> dict[str, Any]:
            run = run_process(self_argv("--child", kind, "--data", str(root)), env=env)
            return {**run.record(), **run.last_json()}
        return side

    def floor_side() -> dict[str, Any]:
        run = run_process(self_argv("--child", "floor", "--data", str(root)), env=env)
        return {**run.record(), **run.last_json()}

    def startup_side() -> dict[str, Any]:
        return run_process(python_argv("import tsfreq.cli"), env=env).record()

    sides = {"tsfreq": tsfreq_side, "devkit": devkit("devkit"), "floor": floor_side, "startup": startup_side}
    if no_thp:
        sides["devkit_no_thp"] = devkit("devkit_no_thp")
    samples = paired_rounds(sides, rounds, log_stderr)
    out = Path(tempfile.mkdtemp(prefix="breakdown-", dir=scratch))
    try:
        run = run_process(self_argv("--child", "breakdown", "--data", str(root), "--out", str(out)), env=env)
        breakdown = {**run.last_json(), "process_seconds": round(run.seconds, 3)}
    finally:
        shutil.rmtree(out, ignore_errors=True)
    tables = root / VERSION
    return {
        "samples": samples,
        "breakdown": breakdown,
        "bytes": {name: (tables / f"{name}.json").stat().st_size for name in FLOOR_COLUMNS},
        "counts": {name: samples["floor"][0][name] for name in FLOOR_COLUMNS},
    }


def summarise(scenes: int, measured: dict[str, Any], generated_s: float | None) -> dict[str, Any]:
    s = measured["samples"]
    speed = paired_ratios(s["devkit"], s["tsfreq"], "process_seconds")
    memory = paired_ratios(s["tsfreq"], s["devkit"], "peak_rss_mib")
    figures: dict[str, Any] = {
        "scenes": scenes,
        "rounds": len(s["tsfreq"]),
        "sample_data": measured["counts"]["sample_data"],
        "ego_pose": measured["counts"]["ego_pose"],
        "sample_data_json_bytes": measured["bytes"]["sample_data"],
        "ego_pose_json_bytes": measured["bytes"]["ego_pose"],
        "frames": s["tsfreq"][0]["frames"],
        "generated_seconds": None if generated_s is None else round(generated_s, 1),
        "tsfreq_process_s": field_spread(s["tsfreq"], "process_seconds"),
        "tsfreq_cpu_s": field_spread(s["tsfreq"], "cpu_seconds"),
        "tsfreq_peak_rss_mib": field_spread(s["tsfreq"], "peak_rss_mib", 1),
        "devkit_process_s": field_spread(s["devkit"], "process_seconds"),
        "devkit_in_process_s": field_spread(s["devkit"], "seconds"),
        "devkit_load_s": field_spread(s["devkit"], "load_seconds"),
        "devkit_walk_s": field_spread(s["devkit"], "walk_seconds"),
        "devkit_cpu_s": field_spread(s["devkit"], "cpu_seconds"),
        "devkit_peak_rss_mib": field_spread(s["devkit"], "peak_rss_mib", 1),
        "floor_process_s": field_spread(s["floor"], "process_seconds"),
        "floor_in_process_s": field_spread(s["floor"], "seconds"),
        "floor_peak_rss_mib": field_spread(s["floor"], "peak_rss_mib", 1),
        "startup_import_tsfreq_cli_s": field_spread(s["startup"], "process_seconds"),
        "speedup_vs_devkit": speed,
        "memory_ratio_vs_devkit": memory,
        "ratio_to_floor": paired_ratios(s["tsfreq"], s["floor"], "process_seconds"),
        "meets_targets": bool(speed["median"] >= TARGET_SPEEDUP and memory["median"] <= TARGET_MEMORY_RATIO),
        **({"devkit_no_thp_process_s": field_spread(s["devkit_no_thp"], "process_seconds"),
            "devkit_no_thp_peak_rss_mib": field_spread(s["devkit_no_thp"], "peak_rss_mib", 1),
            "speedup_vs_devkit_no_thp": paired_ratios(s["devkit_no_thp"], s["tsfreq"], "process_seconds")}
           if "devkit_no_thp" in s else {}),
        "breakdown": measured["breakdown"],
        "all_runs": s,
    }
    return figures


def report(figures: dict[str, Any]) -> None:
    print(
        f"\nnuScenes indexing, {figures['scenes']} scenes: {figures['sample_data']:,} sample_data "
        f"({figures['sample_data_json_bytes'] / 1e9:.2f} GB), {figures['ego_pose']:,} ego_pose "
        f"({figures['ego_pose_json_bytes'] / 1e9:.2f} GB) -> {figures['frames']:,} frames; "
        f"whole processes, median [min-max] of {figures['rounds']} paired rounds"
    )
    print(f"{'':52}{'wall s':>22}{'CPU s':>22}{'peak RSS MiB':>24}")
    rows = (
        ("tsfreq index --dataset nuscenes (whole command)", "tsfreq_process_s", "tsfreq_cpu_s", "tsfreq_peak_rss_mib"),
        ("devkit load + 6-camera walk (whole process)", "devkit_process_s", "devkit_cpu_s", "devkit_peak_rss_mib"),
        ("floor: DuckDB read_json of needed columns (process)", "floor_process_s", None, "floor_peak_rss_mib"),
        ("start-up: python -c 'import tsfreq.cli'", "startup_import_tsfreq_cli_s", None, None),
    )
    for label, wall, cpu, rss in rows:
        print(f"{label:52}{fmt_spread(figures[wall]):>22}{fmt_spread(figures[cpu]) if cpu else '':>22}"
              f"{fmt_spread(figures[rss], digits=0) if rss else '':>24}")
    if "devkit_no_thp_process_s" in figures:
        label = "devkit load + walk, THP off like tsfreq (process)"
        print(f"{label:52}{fmt_spread(figures['devkit_no_thp_process_s']):>22}{'':>22}"
              f"{fmt_spread(figures['devkit_no_thp_peak_rss_mib'], digits=0):>24}")
    print(f"  in-process: devkit load {fmt_spread(figures['devkit_load_s'])} s + walk "
          f"{fmt_spread(figures['devkit_walk_s'])} s; floor scan {fmt_spread(figures['floor_in_process_s'])} s")
    speed, memory, floor = figures["speedup_vs_devkit"], figures["memory_ratio_vs_devkit"], figures["ratio_to_floor"]
    print(f"speed-up vs the devkit (whole process): {fmt_spread(speed)}x (target >= {TARGET_SPEEDUP:g}x)")
    if "speedup_vs_devkit_no_thp" in figures:
        print(f"speed-up vs the devkit with THP off: {fmt_spread(figures['speedup_vs_devkit_no_thp'])}x")
    print(f"memory vs the devkit (peak RSS): {fmt_spread(memory)} (target <= {TARGET_MEMORY_RATIO:.2f})")
    print(f"tsfreq over the DuckDB scan floor (whole processes): {fmt_spread(floor)}x")
    b = figures["breakdown"]
    print(f"breakdown of one in-process run of the command ({b['command_seconds']:.2f} s after "
          f"{b['import_seconds']:.2f} s of imports; {b['process_seconds']:.2f} s as a process):")
    for label, seconds in b["phases"]["seconds"].items():
        print(f"  {label:70}{seconds:8.2f} s")
    phases = b["phases"]["seconds"]
    index_s = phases.get("index_dataset (read + compute)")
    read_s = phases.get(READ_PHASE)
    if index_s is not None and read_s is not None:
        print(f"  {'compute (index_dataset - read)':70}{index_s - read_s:8.2f} s")
    rest = b["process_seconds"] - b["import_seconds"] - b["command_seconds"]
    print(f"  {'interpreter start + exit (process - imports - command)':70}{rest:8.2f} s")
    label = f"input digest ({b['input_digest']}) alone, one core ({b['input_bytes'] / 1e9:.2f} GB)"
    print(f"  {label:70}{b['input_digest_alone_seconds']:8.2f} s")
    if b["phases"]["missing_hooks"]:
        print(f"  not timed (functions no longer there): {', '.join(b['phases']['missing_hooks'])}")
    if b["phases"].get("uncalled_hooks"):
        print(f"  wrapped but never called (a stale hook): {', '.join(b['phases']['uncalled_hooks'])}")


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--scenes", default="85,850", help="comma-separated scene counts")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="smoke run: 85 scenes, 2 rounds")
    parser.add_argument("--devkit-no-thp", action="store_true",
                        help="also run the devkit with transparent huge pages off (as tsfreq runs)")
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "tsfreq-bench-nuscenes",
                        help="where generated tables are kept and reused")
    parser.add_argument("--child", choices=CHILDREN, help=argparse.SUPPRESS)
    parser.add_argument("--data", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--scenes-one", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child_main(args)
        return
    scene_counts = [85] if args.quick else [int(s) for s in args.scenes.split(",") if s.strip()]
    rounds = 2 if args.quick else args.rounds
    args.work.mkdir(parents=True, exist_ok=True)
    by_scenes: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="tsfreq-bench-nuscenes-out-") as scratch:
        for scenes in scene_counts:
            root, generated = prepared_root(args.work, scenes)
            if generated is not None:
                log_stderr(f"generated {scenes} scenes into {root} in {generated:.0f} s")
            figures = summarise(scenes, measure(root, rounds, Path(scratch), args.devkit_no_thp), generated)
            report(figures)
            by_scenes[str(scenes)] = figures
    emit("nuscenes_index", {
        "scenes": scene_counts,
        "target_speedup": TARGET_SPEEDUP,
        "target_memory_ratio": round(TARGET_MEMORY_RATIO, 3),
        "speedup_vs_devkit": {k: v["speedup_vs_devkit"]["median"] for k, v in by_scenes.items()},
        "memory_ratio_vs_devkit": {k: v["memory_ratio_vs_devkit"]["median"] for k, v in by_scenes.items()},
        "ratio_to_floor": {k: v["ratio_to_floor"]["median"] for k, v in by_scenes.items()},
        "meets_targets": all(v["meets_targets"] for v in by_scenes.values()),
        "by_scenes": by_scenes,
        "cpus": os.cpu_count(),
    }, quick=args.quick)


if __name__ == "__main__":
    main()
