"""WOD-E2E indexing: bytes read per record over record size, and records per second.

Generates E2EDFrame shards with eight realistic JPEGs per record (the release's image
sizes, ~100-200 KB each, the same bytes reused in every record) and indexes them:

* bytes read, counted two independent ways on a 1-worker run: every ``os.pread`` the
  process makes (wrapped), and the kernel's ``rchar`` for this process (/proc/self/io).
  Target: at most 2% of the shard bytes. The floor is the records' non-JPEG bytes (what a
  reader must see to find the images); ``ratio_to_floor`` is bytes read over that floor.
* records per second, end to end (``index_dataset``: shards, timeline, finalise), with
  1 and 2 workers (2 includes spawning the pool) against the baseline of ``crc="full"``,
  which reads and checks every byte as any TFRecord reader that verifies payloads must.
* records per second as whole commands: ``tsfreq index --dataset waymo --workers N`` from
  interpreter start to exit (start-up, pool spawn, timeline write, hashing and index.json
  included), workers 1 and 2 in paired rounds (order rotating each round), medians and
  [min-max], with the ratio 2 workers / 1 worker per round; the start-up floor
  ``python -c 'import tsfreq.cli'`` is run in the same rounds;
* CRC-32C throughput of the ``crc32c`` package against a lane-parallel NumPy
  implementation, the alternative considered for the dependency.

The page cache is warm (the shards were just written), so these are CPU-bound figures.
Medians over ``--repeats`` runs.

Run: python benchmarks/bench_waymo_index.py [--sequences 6] [--seconds 20] [--shards 8] [--repeats 3] [--quick]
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
import pyarrow.compute as pc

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

from tsfreq.adapters import IndexOptions, waymo
from tsfreq.sample_data import waymo as waymo_fixture
from tsfreq.tfrecord import masked_crc32c
from tsfreq.timeline import IndexResult

TARGET_READ_FRACTION = 0.02


class PreadCounter:
    """Counts every byte ``os.pread`` returns while active (the adapter reads only through it)."""

    def __init__(self) -> None:
        self.bytes = 0
        self.calls = 0
        self._original: Callable[[int, int, int], bytes] = os.pread

    def __enter__(self) -> PreadCounter:
        original = self._original

        def counting(fd: int, n: int, pos: int) -> bytes:
            data = original(fd, n, pos)
            self.bytes += len(data)
            self.calls += 1
            return data

        os.pread = counting
        return self

    def __exit__(self, *exc: object) -> None:
        os.pread = self._original


def rchar() -> int | None:
    """Bytes this process has read through read-like syscalls, or None off Linux."""
    try:
        for line in Path("/proc/self/io").read_text().splitlines():
            if line.startswith("rchar:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def timed(run: Callable[[], IndexResult], repeats: int) -> tuple[float, IndexResult]:
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = run()
        times.append(time.perf_counter() - start)
    assert result is not None
    return median(times), result


# --------------------------------------------------------------------------- CRC-32C in NumPy


def _crc_table() -> np.ndarray:
    table = np.arange(256, dtype=np.uint32)
    for _ in range(8):
        table = np.where(table & 1, (table >> 1) ^ np.uint32(0x82F63B78), table >> 1).astype(np.uint32)
    return table


_TABLE = _crc_table()


def numpy_crc32c(data: bytes, lanes: int = 1024) -> int:
    """CRC-32C with NumPy: ``lanes`` chunks advance in parallel, then combine by GF(2) shifts.

    The CRC register update is affine over GF(2), so the register after chunk i equals
    Z(register after chunk i-1) xor crc_0(chunk i), where Z feeds one chunk of zero bytes
    and crc_0 starts from a zero register. Only the baseline for the dependency choice.
    """
    raw = np.frombuffer(data, dtype=np.uint8)
    width = len(raw) // lanes
    head, body = raw[: len(raw) - width * lanes], raw[len(raw) - width * lanes :].reshape(lanes, width)
    register = np.uint32(0xFFFFFFFF)
    for byte in head:
        register = _TABLE[(register ^ byte) & 0xFF] ^ (register >> np.uint32(8))
    regs = np.zeros(lanes, dtype=np.uint32)
    basis = (np.uint32(1) << np.arange(32, dtype=np.uint32)).astype(np.uint32)  # Z applied to each bit
    for column in range(width):
        regs = _TABLE[(regs ^ body[:, column]) & 0xFF] ^ (regs >> np.uint32(8))
        basis = _TABLE[basis & 0xFF] ^ (basis >> np.uint32(8))
    bits = np.arange(32, dtype=np.uint32)
    total = int(register)
    for lane in range(lanes):
        shifted = np.bitwise_xor.reduce(basis[((total >> bits) & 1).astype(bool)]) if total else 0
        total = int(shifted) ^ int(regs[lane])
    return total ^ 0xFFFFFFFF


def crc_throughput(sample: bytes, repeats: int) -> tuple[float, float]:
    """(crc32c package, NumPy) throughput in MB/s on ``sample``, checked to agree."""
    import crc32c

    assert numpy_crc32c(sample) == crc32c.crc32c(sample)
    fast, slow = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(20):
            masked_crc32c(sample)
        fast.append((time.perf_counter() - start) / 20)
        start = time.perf_counter()
        numpy_crc32c(sample)
        slow.append(time.perf_counter() - start)
    return len(sample) / median(fast) / 1e6, len(sample) / median(slow) / 1e6


# --------------------------------------------------------------------------- the run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=6, help="realistic set: 20 s sequences")
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--shards", type=int, default=8)
    parser.add_argument("--scale-sequences", type=int, default=40, help="small-JPEG set for worker scaling")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=3, help="paired rounds of the whole commands")
    parser.add_argument("--workdir", type=Path, default=None, help="where to write shards (default: temp)")
    parser.add_argument("--quick", action="store_true", help="smoke run: 1 sequence per set, 2 repeats and rounds")
    args = parser.parse_args()
    if args.quick:
        args.sequences, args.scale_sequences, args.repeats, args.rounds = 1, 4, 2, 2

    load = os.getloadavg()[0]
    work = Path(tempfile.mkdtemp(prefix="bench-waymo-", dir=args.workdir))
    try:
        start = time.perf_counter()
        root = waymo_fixture.generate(
            work / "realistic",
            sequences=args.sequences,
            seconds=args.seconds,
            shards=args.shards,
            jpeg="realistic",
        )
        generate_s = time.perf_counter() - start
        scale = waymo_fixture.generate(
            work / "scale", sequences=args.scale_sequences, seconds=args.seconds, shards=args.shards
        )
        figures = run(root, scale, args.repeats)
        figures["whole_commands"] = {
            "realistic": whole_commands(root, work / "out", args.rounds, figures["records"]),
            "small_jpegs": whole_commands(scale, work / "out", args.rounds, figures["scale_records"]),
        }
    finally:
        shutil.rmtree(work, ignore_errors=True)
    report_whole(figures["whole_commands"])
    figures["generate_realistic_s"] = round(generate_s, 2)
    figures["load_average_at_start"] = round(load, 2)
    emit("waymo_index", figures, quick=args.quick)


def whole_commands(root: Path, scratch: Path, rounds: int, records: int) -> dict[str, Any]:
    """``tsfreq index --dataset waymo --workers 1``, ``2`` and ``auto`` (the default) as whole processes, paired.

    ``auto`` must never be slower than the better of 1 and 2 (beyond noise): its ratio to
    the best of the two is reported per round.
    """
    env = child_env()

    def index(workers: int | str) -> Callable[[], dict[str, Any]]:
        def side() -> dict[str, Any]:
            out = scratch / f"w{workers}"
            try:
                run = run_process(tsfreq_argv("index", "--dataset", "waymo", "--root", str(root), "--out", str(out),
                                              "--workers", str(workers), "--json"), env=env)
            finally:
                shutil.rmtree(out, ignore_errors=True)
            chosen = next((n for n in json.loads(run.stdout).get("notes", []) if n.startswith("workers=auto")), None)
            return {**run.record(), "records_per_s": records / run.seconds, "auto_choice": chosen}
        return side

    def startup() -> dict[str, Any]:
        return run_process(python_argv("import tsfreq.cli"), env=env).record()

    runs = paired_rounds({"workers_1": index(1), "workers_2": index(2), "workers_auto": index("auto"),
                          "startup": startup}, rounds, log_stderr)
    best = [{"records_per_s": max(a["records_per_s"], b["records_per_s"])}
            for a, b in zip(runs["workers_1"], runs["workers_2"], strict=True)]
    return {
        "records": records,
        "rounds": rounds,
        "workers_1_process_s": field_spread(runs["workers_1"], "process_seconds"),
        "workers_2_process_s": field_spread(runs["workers_2"], "process_seconds"),
        "workers_1_records_per_s": field_spread(runs["workers_1"], "records_per_s", 1),
        "workers_2_records_per_s": field_spread(runs["workers_2"], "records_per_s", 1),
        "workers_1_peak_rss_mib": field_spread(runs["workers_1"], "peak_rss_mib", 1),
        "workers_2_peak_rss_mib": field_spread(runs["workers_2"], "peak_rss_mib", 1),
        "workers_2_over_1_records_per_s": paired_ratios(runs["workers_2"], runs["workers_1"], "records_per_s"),
        "workers_auto_records_per_s": field_spread(runs["workers_auto"], "records_per_s", 1),
        "workers_auto_choice": runs["workers_auto"][0].get("auto_choice"),
        "workers_auto_over_best_records_per_s": paired_ratios(runs["workers_auto"], best, "records_per_s"),
        "startup_import_tsfreq_cli_s": field_spread(runs["startup"], "process_seconds"),
        "all_runs": runs,
    }


def report_whole(sets: dict[str, dict[str, Any]]) -> None:
    print("whole commands (tsfreq index --dataset waymo, interpreter start to exit), median [min-max] of paired rounds")
    print(f"{'set':14}{'records':>8}{'1 worker rec/s':>24}{'2 workers rec/s':>24}{'2w / 1w':>20}{'peak RSS MiB 1w / 2w':>30}"
          f"{'start-up s':>20}{'auto rec/s':>24}{'auto / best':>20}")
    for name, w in sets.items():
        rss = f"{w['workers_1_peak_rss_mib']['median']:.0f} / {w['workers_2_peak_rss_mib']['median']:.0f}"
        print(f"{name:14}{w['records']:>8}{fmt_spread(w['workers_1_records_per_s'], digits=0):>24}"
              f"{fmt_spread(w['workers_2_records_per_s'], digits=0):>24}"
              f"{fmt_spread(w['workers_2_over_1_records_per_s']):>20}{rss:>30}"
              f"{fmt_spread(w['startup_import_tsfreq_cli_s']):>20}"
              f"{fmt_spread(w['workers_auto_records_per_s'], digits=0):>24}"
              f"{fmt_spread(w['workers_auto_over_best_records_per_s']):>20}")
        print(f"{'':14}auto chose: {w['workers_auto_choice']}")


def count_reads(root: Path) -> tuple[IndexResult, PreadCounter, int | None]:
    """One 1-worker indexing with every pread counted, and the kernel's rchar delta."""
    waymo.index_dataset(root, IndexOptions())  # warm-up: lazy imports would otherwise show in rchar
    before = rchar()
    with PreadCounter() as counter:
        result = waymo.index_dataset(root, IndexOptions())
    after = rchar()
    return result, counter, (after - before) if before is not None and after is not None else None


def run(root: Path, scale: Path, repeats: int) -> dict[str, Any]:
    result, counter, kernel = count_reads(root)
    records = result.timeline.num_rows
    shard_bytes = sum(s["size"] for s in result.fingerprint["shards"])
    jpeg_lengths = pc.struct_field(pc.list_flatten(result.timeline["cameras"]), "byte_length")
    jpeg_bytes = int(pc.sum(jpeg_lengths).as_py())
    floor = shard_bytes - jpeg_bytes  # framing + protobuf structure + trajectories + calibrations
    read_fraction = counter.bytes / shard_bytes

    one_s, _ = timed(lambda: waymo.index_dataset(root, IndexOptions()), repeats)
    two_s, _ = timed(lambda: waymo.index_dataset(root, IndexOptions(workers=2)), repeats)
    full_s, _ = timed(lambda: waymo.index_dataset(root, IndexOptions(extra={"crc": "full"})), repeats)
    scale_one_s, scaled = timed(lambda: waymo.index_dataset(scale, IndexOptions()), repeats)
    scale_two_s, _ = timed(lambda: waymo.index_dataset(scale, IndexOptions(workers=2)), repeats)
    scale_records = scaled.timeline.num_rows
    sample = (root / result.fingerprint["shards"][0]["name"]).read_bytes()[: 1 << 21]
    crc32c_mbps, numpy_mbps = crc_throughput(sample, repeats)

    print(
        f"WOD-E2E indexing: {records} records in {len(result.fingerprint['shards'])} shards, "
        f"{shard_bytes / records / 1e6:.2f} MB per record, {jpeg_bytes / records / 8 / 1e3:.0f} KB per JPEG; "
        f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}, warm page cache, medians of {repeats}"
    )
    print(
        f"{'set, mode':40} {'workers':>7} {'median s':>9} {'records/s':>10} {'read/record':>12} {'read':>9}"
    )
    rows = [
        ("realistic, crc=header", 1, one_s, records, counter.bytes, shard_bytes),
        ("realistic, crc=header", 2, two_s, records, counter.bytes, shard_bytes),
        ("realistic, crc=full (baseline)", 1, full_s, records, shard_bytes, shard_bytes),
        (f"small JPEGs x{scale_records}, crc=header", 1, scale_one_s, scale_records, None, None),
        (f"small JPEGs x{scale_records}, crc=header", 2, scale_two_s, scale_records, None, None),
    ]
    for mode, workers, seconds, count, read, size in rows:
        per = f"{read / count / 1e3:>10.1f}KB" if read is not None else f"{'':>12}"
        frac = f"{read / size:>9.3%}" if read is not None and size else f"{'':>9}"
        print(f"{mode:40} {workers:>7} {seconds:>9.3f} {count / seconds:>10.0f} {per} {frac}")
    print(
        f"bytes read (1 worker): {counter.bytes} via {counter.calls} preads"
        + (f", rchar {kernel}" if kernel is not None else "")
        + f"; non-JPEG floor {floor / records / 1e3:.1f} KB/record, ratio to floor {counter.bytes / floor:.2f}"
    )
    print(f"CRC-32C throughput: crc32c package {crc32c_mbps:.0f} MB/s, NumPy lanes {numpy_mbps:.1f} MB/s")
    return {
        "records": records,
        "shards": len(result.fingerprint["shards"]),
        "record_bytes_mean": round(shard_bytes / records),
        "jpeg_bytes_mean": round(jpeg_bytes / records / 8),
        "bytes_read_per_record": round(counter.bytes / records),
        "preads_per_record": round(counter.calls / records, 2),
        "read_fraction": round(read_fraction, 5),
        "read_fraction_rchar": None if kernel is None else round(kernel / shard_bytes, 5),
        "target_read_fraction": TARGET_READ_FRACTION,
        "meets_target": read_fraction <= TARGET_READ_FRACTION,
        "floor_bytes_per_record": round(floor / records),
        "ratio_to_floor": round(counter.bytes / floor, 3),
        "records_per_s_1_worker": round(records / one_s, 1),
        "records_per_s_2_workers": round(records / two_s, 1),
        "records_per_s_full_crc": round(records / full_s, 1),
        "speedup_vs_full_crc": round(full_s / one_s, 2),
        "scale_records": scale_records,
        "scale_records_per_s_1_worker": round(scale_records / scale_one_s, 1),
        "scale_records_per_s_2_workers": round(scale_records / scale_two_s, 1),
        "crc32c_mb_per_s": round(crc32c_mbps),
        "numpy_crc_mb_per_s": round(numpy_mbps, 1),
        "cpu_count": os.cpu_count(),
        "repeats": repeats,
        "in_process_note": "records_per_s_* above are in-process index_dataset calls (no start-up, no write)",
    }


if __name__ == "__main__":
    main()
