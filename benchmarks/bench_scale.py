"""Scale-out on Ray: index and build throughput for the local executor against Ray with 1 and 2 CPUs.

Measured (whole processes, paired rounds with the order rotating, medians and [min-max]):

* **index**: ``tsfreq index --dataset waymo`` over a WOD-E2E fixture with many shards,
  ``--executor local`` (``--workers 1`` and, for reference, the process pool with
  ``--workers 2``) against ``--executor ray --ray-cpus 1`` and ``--ray-cpus 2`` (each Ray
  run starts its own local Ray, as a user's first command does); records/s.
* **build**: ``tsfreq build-manifest --timeline`` (the stored timeline) at 2,4,6,8,10 Hz
  for every WOD-E2E contract, local against Ray with 1 and 2 CPUs; the fixture is small,
  so ``--chunk-frames`` is small to give Ray several tasks; frames/s.
* **start-up** floors in the same rounds: ``python -c 'import tsfreq.cli'`` and a process
  that only starts and stops a local Ray with 2 CPUs.

Measured in one child process with a warm local Ray (2 CPUs): the round trip of an empty
task (sequential ``ray.get``), the amortised per-task cost of many empty tasks in flight,
and the **per-chunk overhead** of ``--executor ray``: (build on Ray with 1 CPU - local build)
/ chunks, both in the same warm process. A local in-process run of each command is timed by
phase (``CallTimer``) to split the work into what Ray spreads (``index_shard`` per shard;
one chunk's operators) and what the driver does alone (collecting, writing, hashing).

The **100-node projection** is arithmetic on those measured figures with its assumptions
written into the JSON (``projection.assumptions``) and docs/scale.md: per-task work spread
over ``nodes x cpus_per_node`` CPUs, the driver's serial share and per-task dispatch cost
unchanged, storage not the limit.

Run: python benchmarks/bench_scale.py [--sequences 48] [--seconds 20] [--shards 64] [--rounds 3] [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (
    child_env,
    emit,
    field_spread,
    fmt_spread,
    log_stderr,
    median,
    paired_ratios,
    paired_rounds,
    python_argv,
    run_process,
    tsfreq_argv,
)

HZ = "2,4,6,8,10"
NODES, CPUS_PER_NODE = 100, 16
"""The projected cluster: 100 nodes of 16 CPUs (a common cloud instance size)."""
PHASE_REPEATS = 3
"""In-process phase runs per fixture size (medians per field: the driver fit needs steady figures)."""
PROJECTED_UNITS = 1_000_000
"""Records (index) and frames (build) of the projected run: e.g. 5,000 sequences of 20 s at 10 Hz."""

RAY_START_CODE = """
import ray
ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="warning")
ray.get(ray.remote(lambda: 0).remote())
ray.shutdown()
"""

OVERHEAD_CODE = """
import json, statistics, sys, tempfile, time
from pathlib import Path
import ray
from tsfreq.adapters import dataset_info
from tsfreq.executors import ExecutorSpec, open_executor
from tsfreq.manifests.builder import BuildOptions, _chunk_task, _split_plan, iter_scene_chunks_parquet, parse_hz
from tsfreq.manifests.contracts import resolve_contracts
from tsfreq.schema import TIMELINE
timeline, chunk, tasks = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
ray.init(num_cpus=int(sys.argv[4]), include_dashboard=False, log_to_driver=False, logging_level="warning")
noop = ray.remote(lambda: None)
ray.get([noop.remote() for _ in range(20)])  # workers started and warm
trips = []
for _ in range(tasks):
    start = time.perf_counter(); ray.get(noop.remote()); trips.append(time.perf_counter() - start)
start = time.perf_counter(); ray.get([noop.remote() for _ in range(tasks)])
in_flight = (time.perf_counter() - start) / tasks
# one chunk at a time: inline, then as a Ray task (arguments and results shipped), never overlapping
options = BuildOptions("waymo", parse_hz("@HZ@"), Path(tempfile.mkdtemp()), timeline=timeline, chunk_frames=chunk)
common = (_split_plan(options), resolve_contracts(None, None), options, dataset_info("waymo").camera_roles)
chunks = [c.cast(TIMELINE) for c in iter_scene_chunks_parquet(timeline / "timeline.parquet", chunk)]
inline, remote = [], []
with open_executor(ExecutorSpec("ray")) as executor:
    shared = executor.put(common)
    list(executor.map_ordered(_chunk_task, [(chunks[0], None, shared)], kind="chunk"))  # warm the workers' imports
    for table in chunks:
        start = time.perf_counter(); list(_chunk_task(table, None, common)); inline.append(time.perf_counter() - start)
        start = time.perf_counter(); list(executor.map_ordered(_chunk_task, [(table, None, shared)], kind="chunk"))
        remote.append(time.perf_counter() - start)
extra = [r - i for r, i in zip(remote, inline)]
print(json.dumps({"round_trip_s": statistics.median(trips), "round_trip_min_s": min(trips),
                  "in_flight_per_task_s": in_flight, "chunks": len(chunks),
                  "chunk_inline_s": statistics.median(inline), "chunk_as_task_s": statistics.median(remote),
                  "per_chunk_overhead_s": statistics.median(extra), "per_chunk_overhead_min_s": min(extra),
                  "per_chunk_overhead_max_s": max(extra)}))
ray.shutdown()
""".replace("@HZ@", HZ)

PHASES_CODE = """
import json, shutil, sys, tempfile, time
from pathlib import Path
sys.path.insert(0, sys.argv[4])
from _common import CallTimer
from tsfreq.adapters import IndexOptions, index_dataset
from tsfreq.manifests.builder import BuildOptions, build_manifests, parse_hz
from tsfreq.timeline import write_index
root, timeline, chunk = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
timer = CallTimer().wrap("tsfreq.adapters.waymo", "index_shard", "index_shard")
scratch = Path(tempfile.mkdtemp())
with timer.active():
    start = time.perf_counter()
    result = index_dataset("waymo", root, IndexOptions())
    write_index(result, scratch / "timeline", {})
    index_s = time.perf_counter() - start
index = timer.record()
timer = (CallTimer().wrap("tsfreq.manifests.builder", "_write_chunk", "chunk")
         .wrap("tsfreq.io", "PartitionWriter.write", "write")
         .wrap("tsfreq.manifests.builder", "close_writers", "close")
         .wrap("tsfreq.manifests.builder", "_finish_partition", "finish"))
with timer.active():
    start = time.perf_counter()
    build_manifests(BuildOptions("waymo", parse_hz("@HZ@"), scratch / "out", timeline=timeline, chunk_frames=chunk))
    build_s = time.perf_counter() - start
shutil.rmtree(scratch)
seconds, calls = timer.record()["seconds"], timer.record()["calls"]
print(json.dumps({"index_s": index_s, "index_shard_s": index["seconds"]["index_shard"],
                  "shards": index["calls"]["index_shard"], "records": result.timeline.num_rows,
                  "build_s": build_s, "chunk_s": seconds["chunk"], "write_s": seconds.get("write", 0.0),
                  "close_s": seconds.get("close", 0.0), "finish_s": seconds.get("finish", 0.0),
                  "chunks": calls["chunk"], "frames": result.timeline.num_rows}))
""".replace("@HZ@", HZ)


def _driver_parts(phases: dict[str, Any]) -> dict[str, tuple[float, float, int, int]]:
    """Per side: (work spread over the CPUs, work the driver does alone, units, tasks) of one phases run."""
    build_parallel = phases["chunk_s"] - phases["write_s"]  # one chunk's operators, inline (writes excluded)
    return {
        "index": (phases["index_shard_s"], phases["index_s"] - phases["index_shard_s"], phases["records"],
                  phases["shards"]),
        "build": (build_parallel, phases["build_s"] - build_parallel, phases["frames"], phases["chunks"]),
    }


def projection(small: dict[str, Any], large: dict[str, Any], overhead: dict[str, Any]) -> dict[str, Any]:
    """Throughput on NODES x CPUS_PER_NODE CPUs from the measured costs (Amdahl, the driver serial).

    The driver's work is fitted as ``fixed + per_unit x units`` from two dataset sizes (``small``
    and ``large`` phases runs), since a small build's driver time is mostly per-partition
    (hashes, sidecars) and would otherwise be charged per frame. A run over ``units`` then
    takes ``fixed + units x max(parallel / CPUs, driver + dispatch x tasks / units)``, where
    ``parallel`` is the per-unit work Ray spreads (from the large run).
    """
    cpus = NODES * CPUS_PER_NODE
    dispatch = overhead["in_flight_per_task_s"]
    result: dict[str, Any] = {"nodes": NODES, "cpus_per_node": CPUS_PER_NODE}
    for name, unit in (("index", "records"), ("build", "frames")):
        _, driver_small, units_small, _ = _driver_parts(small)[name]
        parallel, driver_large, units, tasks = _driver_parts(large)[name]
        per_driver = (driver_large - driver_small) / max(units - units_small, 1)
        fit = "two sizes"
        if per_driver <= 0:  # noise beat the difference: charge all of the driver's time per unit (an upper bound)
            per_driver, fit = driver_large / units, "all driver time per unit (the two-size fit was not positive)"
        fixed = max(0.0, driver_small - per_driver * units_small)
        per_parallel = parallel / units
        per_unit = max(per_parallel / cpus, per_driver + dispatch * tasks / units)
        total = fixed + PROJECTED_UNITS * per_unit
        result[name] = {
            f"measured_parallel_s_per_{unit[:-1]}": round(per_parallel, 7),
            f"measured_driver_s_per_{unit[:-1]}": round(per_driver, 7),
            "measured_driver_fixed_s": round(fixed, 3),
            "driver_fit": fit,
            f"measured_{unit}_per_task": round(units / tasks, 1),
            f"projected_{unit}": PROJECTED_UNITS,
            "projected_seconds": round(total, 1),
            f"projected_{unit}_per_s": round(PROJECTED_UNITS / total),
            "bound_by": "the driver" if per_driver + dispatch * tasks / units >= per_parallel / cpus else "the workers",
            f"projected_{unit}_per_s_workers_only": round(cpus / per_parallel),
        }
    result["assumptions"] = [
        f"{NODES} nodes x {CPUS_PER_NODE} CPUs, one Ray task per CPU, at least as many tasks as CPUs "
        "(shards >= CPUs; chunk_frames sized so chunks >= CPUs)",
        "work Ray spreads costs per record/frame what it cost on one core of this machine "
        "(index: index_shard; build: one chunk's Sample_f, Valid_m and assemble)",
        "the driver's own work (index: collecting shard results, the timeline sort, Parquet write and hashes; "
        "build: Parquet encode in chunk order, partition hashes, sidecars, release.json, publish) is fitted as "
        "fixed + per record/frame from two fixture sizes measured here, and grows with the run as fitted; each "
        "task adds the measured dispatch cost of an empty task with many in flight",
        f"a run of {PROJECTED_UNITS:,} records/frames with the fixture's records-per-shard and frames-per-chunk "
        "ratios; Ray start-up and interpreter start not counted",
        "storage is not the limit: every node reads the dataset root at local-disk speed (WOD-E2E with "
        "crc=header reads ~1-2% of the shard bytes) and results fit the object store",
        "the 'workers_only' figure leaves the driver out (a ceiling, not a forecast)",
    ]
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=48, help="WOD-E2E fixture sequences")
    parser.add_argument("--seconds", type=float, default=20.0, help="seconds per sequence (10 records/s)")
    parser.add_argument("--shards", type=int, default=64)
    parser.add_argument("--chunk-frames", type=int, default=1000, help="build chunk size (several chunks)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="smoke run: a small fixture, 2 rounds")
    args = parser.parse_args()
    if args.quick:
        args.sequences, args.seconds, args.shards, args.chunk_frames, args.rounds = 12, 10.0, 16, 300, 2

    from tsfreq.sample_data import waymo as waymo_fixture

    work = Path(tempfile.mkdtemp(prefix="tsfreq-bench-scale-"))
    env = child_env()
    try:
        log_stderr(f"generating {args.sequences} sequences x {args.seconds:g} s in {args.shards} shards")
        root = waymo_fixture.generate(work / "data", sequences=args.sequences, seconds=args.seconds,
                                      shards=args.shards)
        half = waymo_fixture.generate(work / "data-half", sequences=max(1, args.sequences // 2),
                                      seconds=args.seconds, shards=args.shards)  # for the driver's fixed part
        for name, data in (("stored", root), ("stored-half", half)):
            run_process(tsfreq_argv("index", "-d", "waymo", "--root", str(data), "--out", str(work / name), "-q"),
                        env=env)
        timeline = work / "stored" / "timeline" / "dataset=waymo"

        def index(*flags: str) -> Any:
            def side() -> dict[str, Any]:
                out = work / "index-out"
                shutil.rmtree(out, ignore_errors=True)
                run = run_process(tsfreq_argv("index", "-d", "waymo", "--root", str(root), "--out", str(out),
                                              "--json", "-q", *flags), env=env)
                record = json.loads(run.stdout)
                return {**run.record(), "records": record["frames"],
                        "records_per_s": record["frames"] / run.seconds, "hash": record["timeline_content_hash"]}
            return side

        def build(*flags: str) -> Any:
            def side() -> dict[str, Any]:
                out = work / "build-out"
                shutil.rmtree(out, ignore_errors=True)
                run = run_process(tsfreq_argv("build-manifest", "-d", "waymo", "--timeline", str(timeline), "--hz", HZ,
                                              "--out", str(out), "--chunk-frames", str(args.chunk_frames), "--json",
                                              "-q", *flags), env=env)
                record = json.loads(run.stdout)
                return {**run.record(), "frames": record["frames"], "frames_per_s": record["frames"] / run.seconds,
                        "hash": ",".join(p["content_hash"] for p in record["partitions"])}
            return side

        def startup() -> dict[str, Any]:
            return run_process(python_argv("import tsfreq.cli"), env=env).record()

        def ray_start() -> dict[str, Any]:
            return run_process(python_argv(RAY_START_CODE), env=env).record()

        sides = {
            "index_local": index("--executor", "local"),
            "index_local_workers_2": index("--executor", "local", "--workers", "2"),
            "index_ray_1": index("--executor", "ray", "--ray-cpus", "1"),
            "index_ray_2": index("--executor", "ray", "--ray-cpus", "2"),
            "build_local": build("--executor", "local"),
            "build_ray_1": build("--executor", "ray", "--ray-cpus", "1"),
            "build_ray_2": build("--executor", "ray", "--ray-cpus", "2"),
            "startup": startup,
            "ray_start_stop": ray_start,
        }
        runs = paired_rounds(sides, args.rounds, log_stderr)
        for prefix in ("index", "build"):
            names = [n for n in runs if n.startswith(prefix)]
            hashes = {run["hash"] for n in names for run in runs[n]}
            if len(hashes) != 1:
                raise RuntimeError(f"{prefix}: executors disagree on the output content hashes: {hashes}")

        log_stderr("per-task overhead (warm local Ray, 1 CPU) and phases (local, in process)")
        overhead = run_process([*python_argv(OVERHEAD_CODE), str(timeline), str(args.chunk_frames), "200", "1"],
                               env=env).last_json()
        phases = {}
        for name, data, stored in (("half", half, "stored-half"), ("full", root, "stored")):
            argv = [*python_argv(PHASES_CODE), str(data), str(work / stored / "timeline" / "dataset=waymo"),
                    str(args.chunk_frames), str(Path(__file__).resolve().parent)]
            repeats = [run_process(argv, env=env).last_json() for _ in range(PHASE_REPEATS)]
            phases[name] = {key: median([r[key] for r in repeats]) for key in repeats[0]}  # per field
    finally:
        shutil.rmtree(work, ignore_errors=True)

    def summary(name: str, rate: str) -> dict[str, Any]:
        return {"process_s": field_spread(runs[name], "process_seconds"), rate: field_spread(runs[name], rate, 1),
                "peak_rss_mib": field_spread(runs[name], "peak_rss_mib", 1)}

    figures: dict[str, Any] = {
        "workload": {"sequences": args.sequences, "seconds": args.seconds, "shards": args.shards,
                     "records": runs["index_local"][0]["records"], "chunk_frames": args.chunk_frames,
                     "chunks": overhead["chunks"], "hz": HZ, "rounds": args.rounds},
        "index": {n: summary(n, "records_per_s") for n in runs if n.startswith("index")},
        "build": {n: summary(n, "frames_per_s") for n in runs if n.startswith("build")},
        "ratios": {
            "index_ray_2_over_ray_1_time": paired_ratios(runs["index_ray_2"], runs["index_ray_1"], "process_seconds"),
            "index_ray_1_over_local_time": paired_ratios(runs["index_ray_1"], runs["index_local"], "process_seconds"),
            "build_ray_2_over_ray_1_time": paired_ratios(runs["build_ray_2"], runs["build_ray_1"], "process_seconds"),
            "build_ray_1_over_local_time": paired_ratios(runs["build_ray_1"], runs["build_local"], "process_seconds"),
        },
        "startup_import_tsfreq_cli_s": field_spread(runs["startup"], "process_seconds"),
        "ray_start_stop_2_cpus_s": field_spread(runs["ray_start_stop"], "process_seconds"),
        "per_task_overhead": {k: round(v, 6) if isinstance(v, float) else v for k, v in overhead.items()},
        "phases_local_in_process": {size: {k: round(v, 4) if isinstance(v, float) else v for k, v in run.items()}
                                    for size, run in phases.items()},
        "outputs_identical_across_executors": True,
        "projection": projection(phases["half"], phases["full"], overhead),
    }

    print(f"\n{'side':<24}{'process s':>22}{'rate /s':>24}{'peak MiB':>22}")
    for group, rate in (("index", "records_per_s"), ("build", "frames_per_s")):
        for name, values in figures[group].items():
            print(f"{name:<24}{fmt_spread(values['process_s']):>22}{fmt_spread(values[rate], '', 0):>24}"
                  f"{fmt_spread(values['peak_rss_mib'], '', 0):>22}")
    print(f"start-up: import tsfreq.cli {fmt_spread(figures['startup_import_tsfreq_cli_s'])} s, "
          f"local Ray start+stop {fmt_spread(figures['ray_start_stop_2_cpus_s'])} s")
    o = figures["per_task_overhead"]
    print(f"empty task round trip {o['round_trip_s'] * 1e3:.2f} ms, in flight {o['in_flight_per_task_s'] * 1e3:.2f} "
          f"ms/task; one chunk inline {o['chunk_inline_s'] * 1e3:.0f} ms, as a Ray task {o['chunk_as_task_s'] * 1e3:.0f} ms "
          f"(overhead {o['per_chunk_overhead_s'] * 1e3:.1f} ms, median of {o['chunks']} chunks)")
    for name in ("index", "build"):
        p = figures["projection"][name]
        unit = "records" if name == "index" else "frames"
        print(f"projection {name}: {p[f'projected_{unit}_per_s']:,} {unit}/s for {PROJECTED_UNITS:,} {unit} on "
              f"{NODES}x{CPUS_PER_NODE} CPUs (bound by {p['bound_by']}; workers alone "
              f"{p[f'projected_{unit}_per_s_workers_only']:,}/s)")
    if not math.isfinite(o["per_chunk_overhead_s"]):
        raise RuntimeError("per-chunk overhead is not a number")
    emit("scale", figures, quick=args.quick)


if __name__ == "__main__":
    main()
