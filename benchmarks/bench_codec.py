"""Parquet codec and level by measurement, and serial against threaded partition encoding.

Part A, codecs. The tables a build writes: the manifest and the dropped table of every
contract (``tsfreq contracts``), built at 2-12 Hz from the bundled samples of PAVE,
nuScenes and Waymo (all partitions of a contract, concatenated; Waymo to 10 Hz, its camera rate) and from one larger build,
nuScenes at 85 scenes (the fixture generator's tables, read-only; the 12 Hz train partition
of each contract), plus that build's timeline and poses. Every table is encoded in memory
with :data:`tsfreq.io.PARQUET_OPTIONS` except the codec, level and dictionary setting, for
none, snappy, lz4, zstd levels 1/3/6/9 and gzip, each with and without dictionary encoding.
Paired rounds: every round encodes each table once with every setting, the order of the
settings rotating from round to round; encode and decode (``read_table`` of the encoded
bytes, one thread) are wall seconds, reported as median [min-max]; file size is exact.

The choice is made by a rule stated up front, on the totals over the large tables and the
least-disturbed round (the minimum; the machine may be shared): settings that decode more
than ``--decode-tolerance`` (50 %) slower than the fastest are out; on the front of total
bytes against total encode time, walk from the fastest encoder towards smaller files while
each step makes the files at least ``--elasticity`` (0.5) % smaller per 1 % of encode time
it adds, and stop at the first step that buys less: the knee of size against time.

Part B, parallel encode, as whole commands: ``tsfreq build-manifest`` of the same
nuScenes 85-scene timeline (``--timeline``, four contracts, ``--hz 2,4,...,12``) with
``TSFREQ_ENCODE_THREADS=0`` (serial, the writer as it was) against the default thread
pool, and against the pool plus :func:`tsfreq.io.close_writers` in place of the builder's
one-by-one close (emulated in the child by deferring ``PartitionWriter.close`` until the
first partition is finished, which is where the builder's close loop ends). A fourth side,
serial with the Parquet options before this benchmark chose (zstd 3, dictionaries), gives
the codec change as a whole command. Paired rounds, order rotating; the produced Parquet
files of the first three sides are checked for equal bytes.

Part C, the encode phase alone, in process: every partition file of that build rewritten
through PartitionWriters as a build writes them (a chunk to each partition in turn, then
closing), serial against the pool and against the pool with ``close_writers``; paired rounds.

Run: python benchmarks/bench_codec.py [--rounds 3] [--build-rounds 3] [--phase-rounds 7] [--from-raw] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parent.parent))  # run from a checkout without installing
from _common import (
    child_env,
    emit,
    field_spread,
    fmt_spread,
    log_stderr,
    paired_ratios,
    paired_rounds,
    python_argv,
    run_process,
    spread,
    tsfreq_argv,
)

CODECS: list[tuple[str, int | None]] = [
    ("none", None), ("snappy", None), ("lz4", None), ("zstd", 1), ("zstd", 3), ("zstd", 6), ("zstd", 9), ("gzip", None),
]
SAMPLES = ("pave", "nuscenes", "waymo")
HZ = "2,4,...,12"
HZ_OF = {"waymo": "2,4,...,10"}  # WOD-E2E cameras run at 10 Hz
BEFORE = "zstd-3"  # PARQUET_OPTIONS before this benchmark chose (zstd level 3, dictionary encoding on)
NUSCENES_85 = Path("/tmp/tsfreq-bench-nuscenes/nuscenes-85-g1")


def setting_name(codec: str, level: int | None, dictionary: bool) -> str:
    return f"{codec}{'' if level is None else '-' + str(level)}{'' if dictionary else ' nodict'}"


def settings() -> dict[str, dict[str, Any]]:
    from tsfreq.io import PARQUET_OPTIONS

    found = {}
    for dictionary in (True, False):
        for codec, level in CODECS:
            options = dict(PARQUET_OPTIONS, compression=codec, use_dictionary=dictionary)
            options.pop("compression_level", None)
            if level is not None:
                options["compression_level"] = level
            found[setting_name(codec, level, dictionary)] = options
    return found


def current_setting() -> str:
    from tsfreq.io import PARQUET_OPTIONS

    return setting_name(str(PARQUET_OPTIONS["compression"]), PARQUET_OPTIONS.get("compression_level"),
                        bool(PARQUET_OPTIONS["use_dictionary"]))


# --------------------------------------------------------------------------- inputs (untimed)


def build(dataset: str, out: Path, *, root: Path | None = None, timeline: Path | None = None) -> Path:
    """A build of every contract at 2-12 Hz (untimed; reused when complete)."""
    if (out / "release.json").is_file():
        return out
    shutil.rmtree(out, ignore_errors=True)
    argv = ["build-manifest", "-d", dataset, "--hz", HZ_OF.get(dataset, HZ), "-m", ",".join(contract_names()), "--out", str(out), "-q"]
    if root is not None:
        argv += ["--root", str(root)]
    if timeline is not None:
        argv += ["--timeline", str(timeline)]
    run_process(tsfreq_argv(*argv), env=child_env({"TSFREQ_ENCODE_THREADS": "0"}))
    return out


def contract_names() -> list[str]:
    from tsfreq.manifests.contracts import load_contracts

    return sorted(load_contracts())


def nuscenes_timeline(work: Path, root: Path | None) -> Path:
    """The timeline folder of nuScenes at 85 scenes: indexed from ``root`` (generated if absent)."""
    out = work / "nuscenes-85-index"
    folder = out / "timeline" / "dataset=nuscenes"
    if (folder / "index.json").is_file():
        return folder
    if root is None or not (root / "v1.0-trainval").is_dir():
        root = work / "nuscenes-85-g1"
        if not (root / ".complete").is_file():
            shutil.rmtree(root, ignore_errors=True)
            run_process(python_argv(
                "import sys; from pathlib import Path; from tsfreq.sample_data.nuscenes import generate; "
                f"generate(Path({str(root)!r}), scenes=85, scene_seconds=20.5, images=False, "
                "image_size=(1600, 900), version='v1.0-trainval')"))
            (root / ".complete").write_text("")
    run_process(tsfreq_argv("index", "-d", "nuscenes", "--root", str(root), "--out", str(out)))
    return folder


def tables_of_build(out: Path, source: str, only_hz: str | None) -> list[dict[str, Any]]:
    """Per contract, its manifest and dropped rows (all partitions, or the ``only_hz`` train one)."""
    from tsfreq.manifests.layout import DROPPED_FILE, MANIFEST_FILE

    found = []
    for contract in contract_names():
        base = next(out.glob("dataset=*"))
        folders = sorted(base.glob(f"model={contract}/split=*/hz=*"))
        if only_hz is not None:
            folders = [f for f in folders if f.parent.name == "split=train" and f.name == f"hz={only_hz}"]
        for kind, name in (("manifest", MANIFEST_FILE), ("dropped", DROPPED_FILE)):
            table = pa.concat_tables([pq.read_table(f / name) for f in folders])
            found.append({"source": source, "contract": contract, "kind": kind, "table": table,
                          "partitions": [str(f.relative_to(out)) for f in folders]})
    return found


# --------------------------------------------------------------------------- part A


def encode(table: pa.Table, options: dict[str, Any]) -> tuple[pa.Buffer, float, float]:
    sink = pa.BufferOutputStream()
    start, cpu = time.perf_counter(), time.process_time()
    pq.write_table(table, sink, **options)
    buffer = sink.getvalue()
    return buffer, time.perf_counter() - start, time.process_time() - cpu


def decode_seconds(buffer: pa.Buffer) -> float:
    start = time.perf_counter()
    pq.read_table(pa.BufferReader(buffer), use_threads=False)
    return time.perf_counter() - start


def measure_codecs(tables: list[dict[str, Any]], rounds: int) -> dict[str, Any]:
    """Per table and setting: bytes, encode and decode seconds over paired rounds."""
    options = settings()
    names = list(options)
    per: dict[str, dict[str, dict[str, Any]]] = {}
    for item in tables:
        key = f"{item['source']}/{item['contract']}/{item['kind']}"
        per[key] = {name: {"bytes": None, "encode": [], "encode_cpu": [], "decode": []} for name in names}
    for number in range(rounds):
        order = names[number % len(names):] + names[: number % len(names)]
        for name in order:
            for item in tables:
                key = f"{item['source']}/{item['contract']}/{item['kind']}"
                buffer, wall, cpu = encode(item["table"], options[name])
                cell = per[key][name]
                if cell["bytes"] is not None and cell["bytes"] != buffer.size:
                    raise RuntimeError(f"{key} {name}: encoded size changed between rounds")
                cell["bytes"] = buffer.size
                cell["encode"].append(wall)
                cell["encode_cpu"].append(cpu)
                cell["decode"].append(decode_seconds(buffer))
                del buffer
        log_stderr(f"codecs: round {number + 1}/{rounds} done")
    return per


def summarise(per: dict[str, dict[str, dict[str, Any]]], keys: list[str]) -> dict[str, dict[str, Any]]:
    """Totals over ``keys`` per setting: bytes, and per-round sums of encode/decode seconds (median [min-max])."""
    names = list(next(iter(per.values())))
    rounds = len(per[keys[0]][names[0]]["encode"])
    totals = {}
    for name in names:
        encode_rounds = [sum(per[k][name]["encode"][r] for k in keys) for r in range(rounds)]
        decode_rounds = [sum(per[k][name]["decode"][r] for k in keys) for r in range(rounds)]
        totals[name] = {"bytes": sum(per[k][name]["bytes"] for k in keys),
                        "encode_s": spread(encode_rounds), "decode_s": spread(decode_rounds),
                        "encode_rounds": encode_rounds}
    return totals


def choose(totals: dict[str, dict[str, Any]], elasticity: float, decode_tolerance: float) -> dict[str, Any]:
    """The rule (see the module docstring), on the least-disturbed round (min) of every total.

    Settings whose decode is more than ``decode_tolerance`` slower than the fastest decode
    are out (a manifest is read far more often than it is written). Of the rest, the
    size-against-encode-time front is walked from the fastest encoder: a slower setting is
    taken while each step makes the files at least ``elasticity`` % smaller per 1 % of
    encode time it adds; the walk stops at the first step that buys less (the knee).
    """
    encode = {name: t["encode_s"]["min"] for name, t in totals.items()}
    decode = {name: t["decode_s"]["min"] for name, t in totals.items()}
    size = {name: t["bytes"] for name, t in totals.items()}
    fastest_decode = min(decode.values())
    readable = [name for name in totals if decode[name] <= (1 + decode_tolerance) * fastest_decode]
    front: list[str] = []
    for name in sorted(readable, key=lambda n: (encode[n], size[n])):
        if not front or size[name] < size[front[-1]]:
            front.append(name)
    chosen, steps = front[0], []
    for name in front[1:]:
        saving = 1 - size[name] / size[chosen]
        cost = encode[name] / encode[chosen] - 1
        ratio = saving / cost if cost > 0 else float("inf")
        steps.append({"from": chosen, "to": name, "smaller": round(saving, 4), "slower": round(cost, 4),
                      "elasticity": round(ratio, 3)})
        if ratio < elasticity:
            break
        chosen = name
    return {"rule": f"drop settings decoding over {decode_tolerance:.0%} slower than the fastest; on the front of "
                    "total bytes against total encode time (min over rounds) walk from the fastest encoder to "
                    f"smaller files while each step gives at least {elasticity:g} % smaller files per 1 % more "
                    "encode time", "elasticity": elasticity, "decode_tolerance": decode_tolerance,
            "readable": readable, "front": front, "steps": steps, "chosen": chosen}


# --------------------------------------------------------------------------- part B

DEFERRED_CLOSE = """
import sys
import tsfreq.io as io
import tsfreq.manifests.builder as builder
opened = []
class Deferred(io.PartitionWriter):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        opened.append(self)
    def close(self):
        self.start_close()
finish = builder._finish_partition
def finished(*args, **kwargs):
    if opened:
        writers = list(opened)
        opened.clear()
        io.close_writers(writers)
    return finish(*args, **kwargs)
builder.PartitionWriter = Deferred
builder._finish_partition = finished
sys.argv = ["tsfreq", *sys.argv[1:]]
from tsfreq.cli import main
main()
"""


BEFORE_OPTIONS = """
import sys
import tsfreq.io as io
io.PARQUET_OPTIONS.update(compression="zstd", compression_level=3, use_dictionary=True)
sys.argv = ["tsfreq", *sys.argv[1:]]
from tsfreq.cli import main
main()
"""


def compare_builds(timeline: Path, work: Path, rounds: int, threads: int) -> dict[str, Any]:
    base = ["build-manifest", "-d", "nuscenes", "--timeline", str(timeline), "-m", ",".join(contract_names()),
            "--hz", HZ, "-q"]
    outs = {name: work / "compare" / name for name in ("serial", "threaded", "threaded_close_writers",
                                                       "serial_before_codec")}

    def side(name: str, argv: list[str], extra: dict[str, str]) -> Any:
        def run() -> dict[str, Any]:
            shutil.rmtree(outs[name], ignore_errors=True)
            return run_process([*argv, "--out", str(outs[name])], env=child_env(extra)).record()
        return run

    sides = {
        "serial": side("serial", tsfreq_argv(*base), {"TSFREQ_ENCODE_THREADS": "0"}),
        "threaded": side("threaded", tsfreq_argv(*base), {"TSFREQ_ENCODE_THREADS": str(threads)}),
        "threaded_close_writers": side("threaded_close_writers", [sys.executable, "-c", DEFERRED_CLOSE, *base],
                                       {"TSFREQ_ENCODE_THREADS": str(threads)}),
        "serial_before_codec": side("serial_before_codec", [sys.executable, "-c", BEFORE_OPTIONS, *base],
                                    {"TSFREQ_ENCODE_THREADS": "0"}),
    }
    results = paired_rounds(sides, rounds, log=log_stderr)
    from tsfreq.io import file_sha256

    def files(out: Path) -> dict[str, str]:
        return {str(p.relative_to(out)): file_sha256(p) for p in sorted(out.rglob("*.parquet"))}

    reference = files(outs["serial"])
    identical = all(files(outs[name]) == reference for name in outs if name != "serial_before_codec")
    bytes_of = {name: sum(p.stat().st_size for p in out.rglob("*.parquet")) for name, out in outs.items()}
    for out in outs.values():
        shutil.rmtree(out, ignore_errors=True)
    return {
        "command": "tsfreq " + " ".join(base) + " --out OUT",
        "encode_threads": threads,
        "parquet_files": len(reference),
        "identical_outputs": identical,
        "parquet_bytes": bytes_of,
        "seconds": {name: field_spread(runs, "process_seconds") for name, runs in results.items()},
        "cpu_seconds": {name: field_spread(runs, "cpu_seconds") for name, runs in results.items()},
        "peak_rss_mib": {name: field_spread(runs, "peak_rss_mib", 1) for name, runs in results.items()},
        "threaded_over_serial": paired_ratios(results["threaded"], results["serial"], "process_seconds"),
        "threaded_close_writers_over_serial": paired_ratios(results["threaded_close_writers"], results["serial"],
                                                            "process_seconds"),
        "serial_over_serial_before_codec": paired_ratios(results["serial"], results["serial_before_codec"],
                                                         "process_seconds"),
        "all_runs": results,
    }


def encode_phase(build_out: Path, work: Path, rounds: int, threads: int) -> dict[str, Any]:
    """The encode phase alone, in process: every partition of a build rewritten through PartitionWriters.

    The tables are read untimed; each side then writes all of them as a build does (a chunk
    to every partition in turn, then closing): ``serial`` (no threads, one-by-one close),
    ``threaded`` (the pool, one-by-one close) and ``threaded_close_writers`` (the pool and
    :func:`tsfreq.io.close_writers`). Wall seconds of the whole phase, paired rounds.
    """
    from tsfreq.io import EncodePool, PartitionWriter, close_writers, file_sha256

    files = sorted(build_out.glob("dataset=*/model=*/split=*/hz=*/*.parquet"))
    tables = [pq.read_table(f) for f in files]
    chunks = 4  # a build writes each partition once per chunk of scenes

    def side(name: str, pool_threads: int, together: bool) -> Any:
        def run() -> dict[str, Any]:
            target = work / "encode-phase" / name
            shutil.rmtree(target, ignore_errors=True)
            pool = EncodePool(pool_threads)
            try:
                start, cpu = time.perf_counter(), time.process_time()
                writers = [PartitionWriter(target / f"{i:03d}.parquet", t.schema, pool=pool)
                           for i, t in enumerate(tables)]
                for c in range(chunks):
                    for writer, table in zip(writers, tables, strict=True):
                        step = -(-table.num_rows // chunks)
                        writer.write(table.slice(c * step, step))
                if together:
                    close_writers(writers)
                else:
                    for writer in writers:
                        writer.close()
                return {"seconds": time.perf_counter() - start, "cpu_seconds": time.process_time() - cpu}
            finally:
                pool.shutdown()
        return run

    results = paired_rounds({"serial": side("serial", 0, False), "threaded": side("threaded", threads, False),
                             "threaded_close_writers": side("threaded_close_writers", threads, True)},
                            rounds, log=log_stderr)
    sums = {name: [file_sha256(f) for f in sorted((work / "encode-phase" / name).glob("*.parquet"))]
            for name in results}
    shutil.rmtree(work / "encode-phase", ignore_errors=True)
    return {
        "files": len(files), "rows": sum(t.num_rows for t in tables), "encode_threads": threads,
        "identical_outputs": len({tuple(v) for v in sums.values()}) == 1,
        "seconds": {name: field_spread(runs, "seconds") for name, runs in results.items()},
        "cpu_seconds": {name: field_spread(runs, "cpu_seconds") for name, runs in results.items()},
        "threaded_over_serial": paired_ratios(results["threaded"], results["serial"], "seconds"),
        "threaded_close_writers_over_serial": paired_ratios(results["threaded_close_writers"], results["serial"],
                                                            "seconds"),
        "all_runs": results,
    }


# --------------------------------------------------------------------------- main


def _print_comparison(heading: str, result: dict[str, Any]) -> None:
    """Serial against threaded encoding: each side's seconds, the paired ratios, identical outputs."""
    print(f"\n{heading}")
    for name, s in result["seconds"].items():
        print(f"  {name:<24} {fmt_spread(s, ' s')}")
    print(f"  threaded / serial {fmt_spread(result['threaded_over_serial'])}, threaded + close_writers / "
          f"serial {fmt_spread(result['threaded_close_writers_over_serial'])}; identical outputs: "
          f"{result['identical_outputs']}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/tsfreq-bench-codec"))
    parser.add_argument("--nuscenes-root", type=Path, default=NUSCENES_85,
                        help="nuScenes tables at 85 scenes (read only; generated into --work when absent)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--build-rounds", type=int, default=3)
    parser.add_argument("--phase-rounds", type=int, default=7, help="rounds of the encode phase alone (part C)")
    parser.add_argument("--elasticity", type=float, default=0.5,
                        help="the rule: %% smaller files wanted per 1 %% more encode time")
    parser.add_argument("--decode-tolerance", type=float, default=0.5)
    parser.add_argument("--threads", type=int, default=min(4, os.cpu_count() or 1))
    parser.add_argument("--from-raw", action="store_true",
                        help="reuse the codec measurements of the last run in --work (codec-raw.json)")
    parser.add_argument("--quick", action="store_true", help="samples only, one round: a smoke run")
    args = parser.parse_args()
    if args.quick:
        args.rounds, args.build_rounds, args.phase_rounds = 1, 1, 1
    work = args.work
    work.mkdir(parents=True, exist_ok=True)

    tables = []
    for dataset in SAMPLES:
        tables += tables_of_build(build(dataset, work / f"sample-{dataset}"), f"{dataset}-sample", None)
    if args.quick:
        timeline = next((work / "sample-nuscenes" / "timeline").glob("dataset=*"))
        large_source = "nuscenes-sample"
    else:
        timeline = nuscenes_timeline(work, args.nuscenes_root)
        tables += tables_of_build(build("nuscenes", work / "nuscenes-85", timeline=timeline), "nuscenes-85", "12")
        large_source = "nuscenes-85"
    for name in ("timeline", "poses"):
        tables.append({"source": large_source, "contract": "-", "kind": name,
                       "table": pq.read_table(timeline / f"{name}.parquet"), "partitions": []})
    rows = {f"{t['source']}/{t['contract']}/{t['kind']}": t["table"].num_rows for t in tables}

    raw = work / ("codec-raw.quick.json" if args.quick else "codec-raw.json")
    if args.from_raw and raw.is_file():
        per = json.loads(raw.read_text())
    else:
        per = measure_codecs(tables, args.rounds)
        raw.write_text(json.dumps(per))  # so the decision can be redone (--from-raw) without re-measuring
    large = [k for k in per if k.startswith(large_source + "/")]
    totals_large = summarise(per, large)
    totals_all = summarise(per, list(per))
    decision = choose(totals_large, args.elasticity, args.decode_tolerance)
    current = current_setting()
    decision["current"] = current
    decision["before"] = BEFORE
    chosen = decision["chosen"]
    decision["chosen_over_before"] = {
        "bytes": round(totals_large[chosen]["bytes"] / totals_large[BEFORE]["bytes"], 4),
        "encode_s_paired": spread([c / o for c, o in zip(totals_large[chosen]["encode_rounds"],
                                                          totals_large[BEFORE]["encode_rounds"], strict=True)]),
    }
    per_anchor = {}
    for key, cells in per.items():
        source, contract, kind = key.split("/")
        if contract == "-":
            continue
        n = rows[key]
        entry = per_anchor.setdefault(f"{source}/{contract}", {})
        entry[f"{kind}_rows"] = n
        entry[f"{kind}_bytes_per_row"] = round(cells[chosen]["bytes"] / n, 1) if n else None
        entry[f"{kind}_bytes_per_row_current"] = round(cells[current]["bytes"] / n, 1) if n else None
        entry[f"{kind}_bytes_per_row_before"] = round(cells[BEFORE]["bytes"] / n, 1) if n else None

    print(f"\nlarge tables ({large_source}: 12 Hz train manifest + dropped per contract, timeline, poses)")
    print(f"{'setting':<16}{'MB':>9}  {'encode s':<22}{'decode s':<22}")
    for name, t in totals_large.items():
        mark = " <- chosen" if name == chosen else ""
        mark += " (current)" if name == current else ""
        mark += " (before)" if name == BEFORE else ""
        print(f"{name:<16}{t['bytes'] / 1e6:>9.2f}  {fmt_spread(t['encode_s']):<24}{fmt_spread(t['decode_s']):<22}{mark}")
    print(f"\nrule: {decision['rule']}")
    for step in decision["steps"]:
        print(f"  {step['from']} -> {step['to']}: {step['smaller']:.1%} smaller, {step['slower']:.1%} slower "
              f"(elasticity {step['elasticity']})")
    print(f"chosen: {chosen}; current PARQUET_OPTIONS: {current}")
    print(f"\nbytes per row with {chosen}:")
    for key, entry in per_anchor.items():
        print(f"  {key:<32} manifest {entry['manifest_bytes_per_row']} B/anchor ({entry['manifest_rows']} rows), "
              f"dropped {entry['dropped_bytes_per_row']} B/row ({entry['dropped_rows']} rows)")

    phase_build = work / ("sample-nuscenes" if args.quick else "nuscenes-85")
    phase = encode_phase(phase_build, work, args.phase_rounds, args.threads) if args.phase_rounds else None
    if phase is not None:
        _print_comparison(f"encode phase alone ({phase['files']} files, {phase['rows']} rows, in process):", phase)

    comparison = compare_builds(timeline, work, args.build_rounds, args.threads) if args.build_rounds else None
    if comparison is not None:
        _print_comparison(f"whole command: {comparison['command']}", comparison)
        print(f"  serial, {current} / serial, {BEFORE} (the codec before): "
              f"{fmt_spread(comparison['serial_over_serial_before_codec'])}; Parquet MB "
              f"{comparison['parquet_bytes']['serial'] / 1e6:.1f} against "
              f"{comparison['parquet_bytes']['serial_before_codec'] / 1e6:.1f}")

    def cells(key: str) -> dict[str, Any]:
        return {name: {"bytes": c["bytes"], "encode_s": spread(c["encode"], 4), "encode_cpu_s": spread(c["encode_cpu"], 4),
                       "decode_s": spread(c["decode"], 4)} for name, c in per[key].items()}

    emit("codec", {
        "rounds": len(next(iter(next(iter(per.values())).values()))["encode"]),
        "pyarrow": pa.__version__,
        "row_group_size": int(settings()[current]["row_group_size"]),
        "large_source": large_source,
        "rows": rows,
        "totals_large": {k: {kk: vv for kk, vv in v.items() if kk != "encode_rounds"} for k, v in totals_large.items()},
        "totals_all": {k: {kk: vv for kk, vv in v.items() if kk != "encode_rounds"} for k, v in totals_all.items()},
        "decision": decision,
        "bytes_per_row": per_anchor,
        "per_table": {key: cells(key) for key in per},
        "parallel_encode": comparison,
        "encode_phase": phase,
    }, quick=args.quick)


if __name__ == "__main__":
    main()
