"""The whole study build as one command: ``tsfreq build-manifest --dataset nuscenes`` at 85 and 850 scenes.

What a researcher runs first: index the inputs and write every partition of the study (all
four contracts, the study's sweep: 2-12 Hz train plus 12 Hz val, 28 partitions). Tables come
from ``tsfreq.sample_data.nuscenes.generate`` exactly as ``bench_nuscenes_index.py``
makes them (850 scenes is trainval scale: 2.6 M sample_data, 1.9 GB of JSON) and are shared
with it through ``--work``. Every side is a whole process, in paired rounds (order rotating
each round, ``_common.paired_rounds``):

* ``fresh``: ``tsfreq build-manifest -d nuscenes --root R --out O`` into an empty O (index,
  timeline write, 28 partitions: Sample_f, Valid_m, assembly, encode, hashes, sidecars,
  release.json, publish), with the default worker processes;
* ``reuse``: the same command into an O that holds only the timeline of an earlier build
  (copied in, untimed): the timeline is checked and reused instead of indexing the JSON;
* ``serial``: ``fresh`` with ``TSFREQ_BUILD_WORKERS=1``, the serial build of the same code.
  The sha256 of every file each side writes must equal the serial side's (checked every round);
* ``devkit``: the nuscenes-devkit's load of the tables plus a walk of every scene's six camera
  sweep chains (``bench_nuscenes_index.child_devkit``), the baseline the target is set against;
* ``floor``: the Parquet encode (``PARQUET_OPTIONS``) and the content hash of the same output
  rows, every manifest and dropped table of the build, one partition at a time in one thread
  (each partition is read into memory untimed first): the work no implementation of this
  build can skip, on one core. ``floor_two_cores_s`` is half of it (the ideal on two cores);
* ``startup``: ``python -c 'import tsfreq.cli'``.

Figures: median [min-max] over rounds of wall time, CPU time (the process and the workers it
waited for) and peak RSS of the process tree; ratios are medians of per-round ratios. CPU use
is CPU seconds over wall seconds of the command. Then one in-process run of the *serial*
build (the workers' calls cannot be timed from the parent) splits it into phases by timing
library functions (``_common.CallTimer``): index, timeline write, reads of timeline chunks and
poses, sampling, validity, assembly, encode, hash, sidecars and release, publish.

Targets (issue 31), at 850 scenes: ``fresh`` at most 0.5x the devkit's time and at most half
its peak memory, byte-identical to ``serial``, and above 1.6 cores of CPU on average.

    python benchmarks/bench_workflow.py [--scenes 85,850] [--rounds 2] [--work DIR] [--quick]
                                        [--breakdown-scenes 850]

Default: about 10 minutes per 850-scene round on an idle 2-core machine (the devkit and the
serial build are most of it); ``--quick``: 85 scenes, 1 round.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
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
from bench_nuscenes_index import prepared_root  # noqa: E402  (the same generated tables)
from bench_nuscenes_index import self_argv as index_bench_argv  # noqa: E402

NAME = "workflow"
TIMELINE = "timeline/dataset=nuscenes"
TARGET_SPEED = 0.5  # fresh / devkit wall time
TARGET_MEMORY = 0.5  # fresh / devkit peak RSS
TARGET_CORES = 1.6


def file_digests(out: Path) -> dict[str, str]:
    """sha256 of every file under ``out`` (the build's lock file excluded), by relative path."""
    found = {}
    for path in sorted(p for p in out.rglob("*") if p.is_file() and not p.name.startswith(".lock")):
        digest = hashlib.sha256()
        with open(path, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
        found[str(path.relative_to(out))] = digest.hexdigest()
    return found


def build_argv(root: Path, out: Path) -> list[str]:
    return tsfreq_argv("build-manifest", "--dataset", "nuscenes", "--root", str(root), "--out", str(out),
                       "--json", "--quiet")


# --------------------------------------------------------------------------- children


def child_floor(out: Path) -> dict[str, Any]:
    """Encode + content hash of every manifest and dropped table under ``out``, one at a time, timed."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from tsfreq.hashing import content_hash
    from tsfreq.io import PARQUET_OPTIONS
    from tsfreq.manifests.layout import DROPPED_FILE, MANIFEST_FILE

    encode_s = hash_s = 0.0
    rows = files = 0
    encoded_bytes = 0
    for path in sorted([*out.rglob(MANIFEST_FILE), *out.rglob(DROPPED_FILE)]):
        table = pq.read_table(path)  # untimed
        start = time.perf_counter()
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink, **PARQUET_OPTIONS)
        encoded_bytes += sink.getvalue().size
        encoded = time.perf_counter()
        content_hash(table)
        hash_s += time.perf_counter() - encoded
        encode_s += encoded - start
        rows += table.num_rows
        files += 1
        del table, sink
        pa.default_memory_pool().release_unused()
    return {"seconds": encode_s + hash_s, "encode_seconds": encode_s, "hash_seconds": hash_s, "rows": rows,
            "files": files, "encoded_bytes": encoded_bytes}


PHASES = (
    ("tsfreq.manifests.builder", "index_dataset", "index (adapter: read + compute)"),
    ("tsfreq.manifests.builder", "write_index", "timeline + poses write and hashes"),
    ("tsfreq.manifests.builder", "TimelineSource.poses_for", "read: poses per chunk"),
    ("tsfreq.manifests.builder", "build_frame_index", "sampling: frame index"),
    ("tsfreq.manifests.builder", "sample_anchors", "sampling: Sample_f"),
    ("tsfreq.manifests.builder", "evaluate_frames", "validity: Valid_m checks and nested content"),
    ("tsfreq.manifests.builder", "assemble", "assembly: rows taken per partition"),
    ("tsfreq.io", "PartitionWriter.write", "encode: full row groups"),
    ("tsfreq.manifests.builder", "close_writers", "encode: last row groups and footers"),
    ("tsfreq.manifests.builder", "content_hash_parquet", "hash: content hashes (read back)"),
    ("tsfreq.manifests.builder", "file_sha256", "hash: file sha256"),
    ("tsfreq.manifests.builder", "reason_counts", "hash: drop reasons counted"),
    ("tsfreq.manifests.builder", "release_record", "publish: release record"),
    ("tsfreq.manifests.builder", "publish", "publish: swap into OUT"),
)


def child_breakdown(root: Path, out: Path) -> dict[str, Any]:
    """The serial fresh build in this process, its phases timed by wrapping library functions."""
    os.environ["TSFREQ_BUILD_WORKERS"] = "1"
    start = time.perf_counter()
    import tsfreq.cli

    tsfreq.cli.pyarrow_without_pandas()
    import tsfreq.manifests.builder as builder

    imported = time.perf_counter()
    timer = CallTimer()
    for module, attr, label in PHASES:
        timer.wrap(module, attr, label)
    chunk_read = {"seconds": 0.0, "chunks": 0}
    original = builder.TimelineSource.chunks

    def timed_chunks(self: Any, max_frames: int) -> Any:  # a generator: time each step, not the call
        iterator = original(self, max_frames)
        while True:
            begin = time.perf_counter()
            try:
                chunk = next(iterator)
            except StopIteration:
                chunk_read["seconds"] += time.perf_counter() - begin
                return
            chunk_read["seconds"] += time.perf_counter() - begin
            chunk_read["chunks"] += 1
            yield chunk

    builder.TimelineSource.chunks = timed_chunks  # type: ignore[method-assign]
    cpu_start = time.process_time()
    with timer.active():
        tsfreq.cli.app(["build-manifest", "--dataset", "nuscenes", "--root", str(root), "--out", str(out), "--quiet",
                        "--json"], standalone_mode=False)
    command = time.perf_counter() - imported
    phases = timer.record()
    phases["seconds"]["read: timeline chunks"] = round(chunk_read["seconds"], 3)
    return {"import_seconds": imported - start, "command_seconds": command, "cpu_seconds": time.process_time() - cpu_start,
            "phases": phases, "peak_rss_mib": peak_rss_mib()}


def child_main(args: argparse.Namespace) -> None:
    result = child_floor(args.out) if args.child == "floor" else child_breakdown(args.data, args.out)
    print(json.dumps(result))


def self_argv(*args: str) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), *args]


# --------------------------------------------------------------------------- the run


def measure(root: Path, rounds: int, scratch: Path, breakdown: bool) -> dict[str, Any]:
    env = child_env()
    serial_env = child_env({"TSFREQ_BUILD_WORKERS": "1"})
    reference: dict[str, str] = {}
    timeline_copy = scratch / "timeline-copy"
    floor_source = scratch / "floor-source"

    def check(name: str, out: Path, partitions: int) -> None:
        digests = file_digests(out)
        if not reference:
            reference.update(digests)
        elif digests != reference:
            differ = sorted(k for k in set(digests) | set(reference) if digests.get(k) != reference.get(k))
            raise RuntimeError(f"{name}: files differ from the first build's: {differ[:5]}")
        if partitions != 28:
            raise RuntimeError(f"{name}: {partitions} partitions, expected 28")

    def build_side(name: str, side_env: dict[str, str], reuse: bool) -> dict[str, Any]:
        out = Path(tempfile.mkdtemp(prefix=f"{name}-", dir=scratch))
        try:
            if reuse:
                shutil.copytree(timeline_copy, out / TIMELINE)
            run = run_process(build_argv(root, out), env=side_env)
            record = json.loads(run.stdout)
            reused = any(n.startswith("reusing") for n in record["notes"])
            if reused != reuse:
                raise RuntimeError(f"{name}: expected reuse={reuse}, notes {record['notes']}")
            check(name, out, len(record["partitions"]))
            if not timeline_copy.exists():
                shutil.copytree(out / TIMELINE, timeline_copy)
            if not floor_source.exists():
                shutil.move(str(out), floor_source)
            figures = run.record()
            figures["cores"] = round(figures["cpu_seconds"] / figures["process_seconds"], 3)
            figures["rows"] = sum(p["rows"] + p["dropped_rows"] for p in record["partitions"])
            return figures
        finally:
            shutil.rmtree(out, ignore_errors=True)

    def devkit_side() -> dict[str, Any]:
        run = run_process(index_bench_argv("--child", "devkit", "--data", str(root)), env=env)
        return {**run.record(), **run.last_json()}

    def floor_side() -> dict[str, Any]:
        run = run_process(self_argv("--child", "floor", "--out", str(floor_source)), env=env)
        return {**run.record(), **run.last_json()}

    def startup_side() -> dict[str, Any]:
        return run_process(python_argv("import tsfreq.cli"), env=env).record()

    build_side("serial", serial_env, reuse=False)  # untimed: the reference files, the timeline to reuse, the floor's rows
    sides = {
        "fresh": lambda: build_side("fresh", env, reuse=False),
        "serial": lambda: build_side("serial", serial_env, reuse=False),
        "reuse": lambda: build_side("reuse", env, reuse=True),
        "devkit": devkit_side,
        "floor": floor_side,
        "startup": startup_side,
    }
    samples = paired_rounds(sides, rounds, log_stderr)
    result: dict[str, Any] = {"samples": samples, "files": len(reference),
                              "parquet_bytes": sum((floor_source / k).stat().st_size for k in reference
                                                   if k.endswith(".parquet"))}
    if breakdown:
        out = Path(tempfile.mkdtemp(prefix="breakdown-", dir=scratch))
        try:
            run = run_process(self_argv("--child", "breakdown", "--data", str(root), "--out", str(out)), env=env)
            result["breakdown"] = {**run.last_json(), "process_seconds": round(run.seconds, 3),
                                   "process_cpu_seconds": round(run.cpu_seconds, 3)}
        finally:
            shutil.rmtree(out, ignore_errors=True)
    shutil.rmtree(floor_source, ignore_errors=True)
    shutil.rmtree(timeline_copy, ignore_errors=True)
    return result


def summarise(scenes: int, measured: dict[str, Any]) -> dict[str, Any]:
    s = measured["samples"]
    floor_two = [{"seconds": f["seconds"] / 2} for f in s["floor"]]
    figures: dict[str, Any] = {
        "scenes": scenes,
        "rounds": len(s["fresh"]),
        "files": measured["files"],
        "parquet_bytes": measured["parquet_bytes"],
        "rows_written": s["fresh"][0]["rows"],
        **{f"{name}_process_s": field_spread(s[name], "process_seconds") for name in ("fresh", "reuse", "serial",
                                                                                          "devkit", "floor", "startup")},
        **{f"{name}_cpu_s": field_spread(s[name], "cpu_seconds") for name in ("fresh", "reuse", "serial", "devkit")},
        **{f"{name}_cores": field_spread(s[name], "cores") for name in ("fresh", "reuse", "serial")},
        **{f"{name}_peak_rss_mib": field_spread(s[name], "peak_rss_mib", 1) for name in ("fresh", "reuse", "serial",
                                                                                        "devkit")},
        "devkit_load_s": field_spread(s["devkit"], "load_seconds"),
        "devkit_walk_s": field_spread(s["devkit"], "walk_seconds"),
        "floor_one_core_s": field_spread(s["floor"], "seconds"),
        "floor_encode_s": field_spread(s["floor"], "encode_seconds"),
        "floor_hash_s": field_spread(s["floor"], "hash_seconds"),
        "fresh_over_devkit": paired_ratios(s["fresh"], s["devkit"], "process_seconds"),
        "reuse_over_devkit": paired_ratios(s["reuse"], s["devkit"], "process_seconds"),
        "serial_over_devkit": paired_ratios(s["serial"], s["devkit"], "process_seconds"),
        "fresh_over_serial": paired_ratios(s["fresh"], s["serial"], "process_seconds"),
        "fresh_memory_over_devkit": paired_ratios(s["fresh"], s["devkit"], "peak_rss_mib"),
        "reuse_memory_over_devkit": paired_ratios(s["reuse"], s["devkit"], "peak_rss_mib"),
        "fresh_over_floor_one_core": _ratio(s["fresh"], "process_seconds", s["floor"], "seconds"),
        "fresh_over_floor_two_cores": _ratio(s["fresh"], "process_seconds", floor_two, "seconds"),
        "reuse_over_floor_two_cores": _ratio(s["reuse"], "process_seconds", floor_two, "seconds"),
        "identical_to_serial": True,  # every round checked the sha256 of every file (a difference stops the run)
        "breakdown": measured.get("breakdown"),
        "all_runs": s,
    }
    figures["meets_targets"] = bool(
        figures["fresh_over_devkit"]["median"] <= TARGET_SPEED
        and figures["fresh_memory_over_devkit"]["median"] <= TARGET_MEMORY
        and figures["fresh_cores"]["median"] > TARGET_CORES)
    return figures


def _ratio(numerator: list[dict[str, Any]], key_n: str, denominator: list[dict[str, Any]], key_d: str) -> dict[str, Any]:
    """Per-round numerator[key_n] / denominator[key_d], summarised like ``paired_ratios``."""
    return paired_ratios([{"v": n[key_n]} for n in numerator], [{"v": d[key_d]} for d in denominator], "v")


def report(figures: dict[str, Any]) -> None:
    print(f"\nnuScenes whole build, {figures['scenes']} scenes: 28 partitions, {figures['rows_written']:,} rows "
          f"(manifest + dropped), {figures['parquet_bytes'] / 1e9:.2f} GB of Parquet; whole processes, "
          f"median [min-max] of {figures['rounds']} paired rounds")
    print(f"{'':58}{'wall s':>22}{'CPU s':>22}{'cores':>8}{'peak RSS MiB':>24}")
    rows = (
        ("build-manifest, fresh (index + 28 partitions)", "fresh"),
        ("build-manifest, reusing the timeline in OUT", "reuse"),
        ("build-manifest, fresh, TSFREQ_BUILD_WORKERS=1 (serial)", "serial"),
        ("devkit load + 6-camera walk", "devkit"),
    )
    for label, name in rows:
        cores = figures.get(f"{name}_cores")
        print(f"{label:58}{fmt_spread(figures[f'{name}_process_s']):>22}{fmt_spread(figures[f'{name}_cpu_s']):>22}"
              f"{cores['median'] if cores else '':>8}{fmt_spread(figures[f'{name}_peak_rss_mib'], digits=0):>24}")
    print(f"{'floor: encode + content hash of the output rows, 1 core':58}{fmt_spread(figures['floor_one_core_s']):>22}"
          f"   (encode {figures['floor_encode_s']['median']:.2f} s, hash {figures['floor_hash_s']['median']:.2f} s)")
    print(f"{'start-up: python -c import tsfreq.cli':58}{fmt_spread(figures['startup_process_s']):>22}")
    for key, label in (("fresh_over_devkit", f"fresh / devkit wall (target <= {TARGET_SPEED})"),
                       ("reuse_over_devkit", "reuse / devkit wall"),
                       ("serial_over_devkit", "serial / devkit wall"),
                       ("fresh_over_serial", "fresh (workers) / serial wall"),
                       ("fresh_memory_over_devkit", f"fresh / devkit peak RSS (target <= {TARGET_MEMORY})"),
                       ("fresh_over_floor_one_core", "fresh / floor on one core"),
                       ("fresh_over_floor_two_cores", "fresh / floor on two cores (half the one-core floor)"),
                       ("reuse_over_floor_two_cores", "reuse / floor on two cores")):
        print(f"  {label:62}{fmt_spread(figures[key])}")
    b = figures.get("breakdown")
    if b:
        print(f"phases of one in-process serial build ({b['command_seconds']:.2f} s wall, {b['cpu_seconds']:.2f} s CPU "
              f"after {b['import_seconds']:.2f} s of imports):")
        for label, seconds in b["phases"]["seconds"].items():
            print(f"  {label:62}{seconds:8.2f} s")
        if b["phases"]["missing_hooks"] or b["phases"].get("uncalled_hooks"):
            print(f"  stale hooks: {b['phases']['missing_hooks']} {b['phases'].get('uncalled_hooks')}")


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--scenes", default="85,850", help="comma-separated scene counts")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--breakdown-scenes", default=None,
                        help="scene counts that get the in-process phase split (default: all)")
    parser.add_argument("--quick", action="store_true", help="smoke run: 85 scenes, 1 round")
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "tsfreq-bench-nuscenes",
                        help="where generated tables are kept and reused")
    parser.add_argument("--child", choices=("floor", "breakdown"), help=argparse.SUPPRESS)
    parser.add_argument("--data", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child_main(args)
        return
    scene_counts = [85] if args.quick else [int(s) for s in args.scenes.split(",") if s.strip()]
    breakdown_counts = scene_counts if args.breakdown_scenes is None else [
        int(s) for s in args.breakdown_scenes.split(",") if s.strip()]
    rounds = 1 if args.quick else args.rounds
    args.work.mkdir(parents=True, exist_ok=True)
    by_scenes: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="tsfreq-bench-workflow-") as scratch:
        for scenes in scene_counts:
            root, generated = prepared_root(args.work, scenes)
            if generated is not None:
                log_stderr(f"generated {scenes} scenes into {root} in {generated:.0f} s")
            folder = Path(scratch) / str(scenes)
            folder.mkdir()
            figures = summarise(scenes, measure(root, rounds, folder, scenes in breakdown_counts))
            report(figures)
            by_scenes[str(scenes)] = figures
    emit(NAME, {
        "scenes": scene_counts,
        "targets": {"fresh_over_devkit": TARGET_SPEED, "memory_over_devkit": TARGET_MEMORY, "cores": TARGET_CORES},
        "fresh_over_devkit": {k: v["fresh_over_devkit"]["median"] for k, v in by_scenes.items()},
        "fresh_memory_over_devkit": {k: v["fresh_memory_over_devkit"]["median"] for k, v in by_scenes.items()},
        "fresh_cores": {k: v["fresh_cores"]["median"] for k, v in by_scenes.items()},
        "fresh_over_floor_two_cores": {k: v["fresh_over_floor_two_cores"]["median"] for k, v in by_scenes.items()},
        "meets_targets": {k: v["meets_targets"] for k, v in by_scenes.items()},
        "by_scenes": by_scenes,
        "cpus": os.cpu_count(),
    }, quick=args.quick)


if __name__ == "__main__":
    main()
