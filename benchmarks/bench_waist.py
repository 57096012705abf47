"""Index once, build many: a second ``build-manifest`` that reuses the timeline in OUT against re-indexing.

nuScenes tables at 85 and 850 scenes (850 = trainval scale: ~2.6 M sample_data, ~1.9 GB of
JSON) from ``tsfreq.sample_data.nuscenes.generate``, made once and kept in ``--work``
(shared with ``bench_nuscenes_index.py``, which makes them the same way). Per scene count, one
first build puts the timeline into OUT; then, in paired rounds (order rotating each round,
``_common.paired_rounds``), whole ``tsfreq build-manifest`` processes of three sides:

* ``reuse``: the plain command again: it checks the timeline in OUT (index options, file
  sha256, the cheap input fingerprint of the root: here the sha256 of every table and CAN
  file) and builds from it, streaming whole-scene chunks;
* ``timeline``: ``--timeline OUT/timeline/dataset=nuscenes``: the same build without the
  input fingerprint (what the check costs is the difference);
* ``reindex``: ``--reindex``: today's path before issue 12, the adapter reads the raw JSON.

Each side must write byte-identical partitions (their content hashes are compared). Figures:
medians and [min-max] of wall time and peak RSS of the process tree, and per-round ratios
reindex / reuse. "Bounded memory": the ``timeline`` build's peak RSS beside the timeline's
frames and Parquet size at each scene count, and beside a floor: the peak RSS of a process
that only imports what a build imports (``import_floor``). A build streams whole-scene chunks
of ``--chunk-frames`` frames (default 16,384) from the stored timeline and the chunk's scenes of
poses, and hashes finished partitions a block of rows at a time, so once a dataset is a few
chunks long its build RSS stops growing: the figures compare 425 and 850 scenes (both many
chunks) and 85 (about one chunk). The ``reindex`` side also holds the adapter's whole index
(nuScenes parses its JSON tables whole), which does grow with the dataset.

    python benchmarks/bench_waist.py [--scenes 85,425,850] [--rounds 2] [--hz 2,4,12] [--model autovla]
                                     [--work DIR] [--quick]

Default: about 8-10 minutes on an idle 2-core machine once the tables exist (generating the
425- and 850-scene tables takes 1-2 minutes each the first time); ``--quick``: 85 scenes, 1 round.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(1, str(HERE.parent))  # run from a checkout without installing
from _common import (  # noqa: E402
    child_env,
    emit,
    field_spread,
    fmt_spread,
    log_stderr,
    paired_ratios,
    paired_rounds,
    run_process,
    tsfreq_argv,
)
from bench_nuscenes_index import prepared_root  # noqa: E402  (the same generated tables)

from tsfreq.manifests.builder import DEFAULT_CHUNK_FRAMES  # noqa: E402

NAME = "bench_waist"
TIMELINE = "timeline/dataset=nuscenes"
IMPORT_FLOOR = ("import tsfreq.cli, tsfreq.manifests.builder, tsfreq.manifests.validity, tsfreq.adapters.nuscenes, "
                "polars, pyarrow.parquet, duckdb")
"""What a build process imports before it reads a byte: the floor under every build's peak RSS."""


def build_argv(root: Path, out: Path, hz: str, model: str, *extra: str) -> list[str]:
    return tsfreq_argv("build-manifest", "--dataset", "nuscenes", "--root", str(root), "--out", str(out),
                       "--hz", hz, "--model", model, "--json", *extra)


def measure(root: Path, out: Path, rounds: int, hz: str, model: str) -> dict[str, Any]:
    """The first build, then the three sides in paired rounds, all into ``out``."""
    env = child_env()
    first = run_process(build_argv(root, out, hz, model), env=env)
    first_record = json.loads(first.stdout)
    hashes = sorted(p["content_hash"] for p in first_record["partitions"])

    def side(*extra: str, expect: str) -> dict[str, Any]:
        run = run_process(build_argv(root, out, hz, model, *extra), env=env)
        record = json.loads(run.stdout)
        if sorted(p["content_hash"] for p in record["partitions"]) != hashes:
            raise RuntimeError(f"{extra}: the partitions differ from the first build's")
        if expect and not any(n.startswith(expect) for n in record["notes"]):
            raise RuntimeError(f"{extra}: expected a note starting {expect!r}, got {record['notes']}")
        return run.record()

    sides = {
        "reuse": lambda: side(expect="reusing"),
        "timeline": lambda: side("--timeline", str(out / TIMELINE), expect=""),
        "reindex": lambda: side("--reindex", expect="re-indexing: --reindex"),
    }
    results = paired_rounds(sides, rounds, log=log_stderr)
    floor = run_process([sys.executable, "-c", IMPORT_FLOOR], env=env).record()
    index = json.loads((out / TIMELINE / "index.json").read_text())
    return {
        "first_build": first.record(),
        "import_floor_peak_rss_mib": floor["peak_rss_mib"],
        "sides": {name: {"process_seconds": field_spread(records, "process_seconds"),
                         "cpu_seconds": field_spread(records, "cpu_seconds"),
                         "peak_rss_mib": field_spread(records, "peak_rss_mib", 1)}
                  for name, records in results.items()},
        "reindex_over_reuse_seconds": paired_ratios(results["reindex"], results["reuse"], "process_seconds"),
        "reindex_over_reuse_peak_rss": paired_ratios(results["reindex"], results["reuse"], "peak_rss_mib"),
        "reuse_over_timeline_seconds": paired_ratios(results["reuse"], results["timeline"], "process_seconds"),
        "timeline": {
            "frames": index["frames"],
            "scenes": index["scenes"],
            "poses": index.get("poses"),
            "timeline_parquet_mib": round((out / TIMELINE / "timeline.parquet").stat().st_size / 2**20, 1),
            "poses_parquet_mib": round((out / TIMELINE / "poses.parquet").stat().st_size / 2**20, 1)
            if (out / TIMELINE / "poses.parquet").is_file() else None,
        },
        "partitions": len(hashes),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--scenes", default="85,425,850", help="comma-separated scene counts")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--hz", default="2,4,12")
    parser.add_argument("--model", default="autovla")
    parser.add_argument("--quick", action="store_true", help="smoke run: 85 scenes, 1 round")
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "tsfreq-bench-nuscenes",
                        help="where generated tables are kept and reused")
    args = parser.parse_args()
    scene_counts = [85] if args.quick else [int(s) for s in args.scenes.split(",") if s.strip()]
    rounds = 1 if args.quick else args.rounds
    args.work.mkdir(parents=True, exist_ok=True)
    per_scale: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="tsfreq-bench-waist-") as scratch:
        for scenes in scene_counts:
            root, generated = prepared_root(args.work, scenes)
            if generated is not None:
                log_stderr(f"generated {scenes} scenes into {root} in {generated:.0f} s")
            out = Path(scratch) / f"out-{scenes}"
            per_scale[str(scenes)] = measure(root, out, rounds, args.hz, args.model)
            shutil.rmtree(out, ignore_errors=True)
    print(f"{'scenes':>7} {'frames':>9} {'timeline MiB':>12} {'side':>9} {'seconds':>22} {'peak RSS MiB':>24}")
    for scenes, figures in per_scale.items():
        for name, side in figures["sides"].items():
            print(f"{scenes:>7} {figures['timeline']['frames']:>9} {figures['timeline']['timeline_parquet_mib']:>12} "
                  f"{name:>9} {fmt_spread(side['process_seconds'], ' s'):>22} "
                  f"{fmt_spread(side['peak_rss_mib'], '', 0):>24}")
        ratio = figures["reindex_over_reuse_seconds"]
        print(f"{scenes:>7} reindex / reuse wall time: {ratio['median']}x {ratio['per_round']}")
    bounded: dict[str, Any] = {}
    if len(per_scale) >= 2:
        def rss(figures: dict[str, Any], side: str) -> float:
            return float(figures["sides"][side]["peak_rss_mib"]["median"])

        ordered = sorted(per_scale, key=int)
        small, large = per_scale[ordered[0]], per_scale[ordered[-1]]
        bounded = {
            "compared": f"{ordered[-1]} vs {ordered[0]} scenes",
            "frames_ratio": round(large["timeline"]["frames"] / small["timeline"]["frames"], 2),
            "timeline_parquet_ratio": round(large["timeline"]["timeline_parquet_mib"]
                                            / max(small["timeline"]["timeline_parquet_mib"], 0.1), 2),
            "timeline_build_peak_rss_ratio": round(rss(large, "timeline") / rss(small, "timeline"), 2),
            "reuse_peak_rss_ratio": round(rss(large, "reuse") / rss(small, "reuse"), 2),
            "reindex_peak_rss_ratio": round(rss(large, "reindex") / rss(small, "reindex"), 2),
            "timeline_build_peak_rss_mib": {k: rss(per_scale[k], "timeline") for k in ordered},
            "timeline_build_above_import_floor_mib": {
                k: round(rss(per_scale[k], "timeline") - per_scale[k]["import_floor_peak_rss_mib"], 1)
                for k in ordered},
        }
        if len(ordered) >= 3:  # the two largest: both many chunks long
            mid = per_scale[ordered[-2]]
            bounded["timeline_build_peak_rss_ratio_two_largest"] = round(rss(large, "timeline") / rss(mid, "timeline"), 2)
            bounded["frames_ratio_two_largest"] = round(large["timeline"]["frames"] / mid["timeline"]["frames"], 2)
        print(f"bounded memory: {json.dumps(bounded)}")
    emit(NAME, {"scenes": per_scale, "bounded_memory": bounded, "rounds": rounds, "hz": args.hz,
                "model": args.model, "chunk_frames": DEFAULT_CHUNK_FRAMES}, quick=args.quick)


if __name__ == "__main__":
    main()
