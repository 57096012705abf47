"""Frames per second of the e2edriver Dataset against a bare decode loop over the same JPEG bytes.

Three sources: the five real camera JPEGs of ../shared/data/waymo/pvps_data_one_frame.tfrecord
(read in place through byte ranges into the record, as the Waymo adapter's manifests
address them; skipped cleanly where the file is absent); the bundled PAVE sample (64x48
images, one file each); and the PAVE fixture generator's scenes drawn at the release's
1440x1080 (one 2 s drive, generated here). Two sizes: full resolution (spec scale 1) and
the contract's reduced size (1/4, decoded in the DCT domain). The Dataset runs under a
DataLoader with 1 and 2 workers and uint8 output (normalisation on the GPU), with its
default recycled batch buffers; for reference also with fresh buffers per batch
(``reuse_buffers=0``) and with float32 output normalised on the CPU.

Long epochs, persistent workers. Each timed Dataset run is one whole epoch from a fresh
iterator over workers that persist across epochs, and every partition is lengthened (its rows
repeated: the e2edriver contract has no frame cache, so every repeat is decoded again) to
about two seconds of decoding at the bare rate (at most 512 anchors), so that the epoch
restart (pipeline fill) is a small share of the epoch instead of being paid every 16 anchors,
and nothing is left in flight to load the next measurement.

The floor: the faster of simplejpeg and OpenCV decoding the same bytes from memory, with as
many processes as the configuration has DataLoader workers (one process for one worker, two
persistent processes decoding at once for two: the same cores the loader may use). Rates are
medians over rounds; in each round every configuration runs right after a run of its own
bare loop, and its ratio is the median of those paired ratios (the table also shows their
interquartile range), so that load or clock changes on a shared machine hit both sides alike.

The target (>= 0.9 of the bare loop with one worker) is judged on the real-size sources.
The 64x48 sample decodes in 10-20 us a frame, less than opening its file takes, so its
ratio measures per-frame overhead, not decoding; it is reported, not judged. There is no
whole command here: the Dataset is a library object inside the user's training process.

Also reports the frame-cache hit rate of the multi-frame contracts at 10 Hz versus 2 Hz.

Run: ``python benchmarks/bench_datasets.py`` (``--quick`` for fewer repeats). Last line:
one JSON object, also written to benchmarks/results/datasets.json.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import multiprocessing
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parent.parent))  # run from a checkout without installing
from _common import emit

from tsfreq.io import file_sha256
from tsfreq.manifests.contracts import load_contracts
from tsfreq.manifests.layout import (
    MANIFEST_FILE,
    MANIFEST_STORED,
    SIDECAR_FILE,
    parse_partition,
    partition_out,
    partition_path,
)
from tsfreq.training.data.buffers import DEFAULT_MAX_SLOTS

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
WAYMO_RECORD = SHARED / "data" / "waymo" / "pvps_data_one_frame.tfrecord"
BATCH = 2


# --------------------------------------------------------------------------- Waymo JPEGs


def waymo_jpeg_ranges(record: Path) -> list[tuple[int, int]]:
    """(offset, length) of every camera JPEG in a Waymo Frame TFRecord: Frame.images = 4, CameraImage.image = 2.

    Read with the project's own TFRecord framing and protobuf wire reader.
    """
    from tsfreq.tfrecord import WIRE_LEN, ShardFile, TFRecordReader, iter_fields

    data = record.read_bytes()
    ranges = []
    with ShardFile(record) as shard:
        for rec in TFRecordReader(shard, record.name, crc="full"):
            for field in iter_fields(data, rec.data_offset, rec.data_end):
                if field.number != 4 or field.wire_type != WIRE_LEN:
                    continue
                for inner in iter_fields(data, field.offset, field.offset + field.length):
                    if inner.number == 2 and inner.wire_type == WIRE_LEN \
                            and data[inner.offset : inner.offset + 2] == b"\xff\xd8":
                        ranges.append((inner.offset, inner.length))
    return ranges


# --------------------------------------------------------------------------- manifests


def _trajectory(steps: int, step_s: float, sign: int) -> list[dict[str, float]]:
    return [{"dt_s": sign * (i * step_s), "x": sign * 10.0 * i * step_s, "y": 0.0, "heading": 0.0, "vx": 10.0,
             "vy": 0.0, "ax": 0.0, "ay": 0.0} for i in range(steps)]


def write_partition(folder: Path, model: str, cameras: list[dict[str, Any]], anchors: int, dataset: str) -> Path:
    """An e2edriver-shaped partition whose every anchor shows ``cameras`` (one frame at t).

    ``folder`` is a partition path (``.../dataset=<d>/model=<m>/split=<s>/hz=<f>``): the keys
    live there and in the sidecar, not in the file (:data:`~tsfreq.manifests.layout.MANIFEST_STORED`).
    """
    contract = load_contracts()[model]
    history = list(reversed(_trajectory(contract.history_steps, contract.history_step_s, -1)))
    future = [{**p, "dt_s": p["dt_s"] + contract.future_step_s, "x": p["x"] + 10.0 * contract.future_step_s}
              for p in _trajectory(contract.future_steps, contract.future_step_s, 1)]
    rows = []
    for i in range(anchors):
        t_us = 1_000_000 + i * 100_000
        rows.append({
            "sample_id": f"{dataset}/bench/{t_us}", "scene_id": "bench", "replica": 0, "phase_s": 0.0, "grid_t_us": t_us, "snap_error_us": 0,
            "frame": i, "t_us": t_us, "source_id": str(i),
            "context_frames": [{"offset_s": 0.0, "frame": i, "t_us": t_us,
                                "cameras": [{**c, "t_us": t_us} for c in cameras]}],
            "recon_frame": None, "calibrations": [], "history": history, "future": future, "command": "straight",
            "command_source": "bench", "speed": 10.0, "vx": 10.0, "vy": 0.0, "ax": 0.0, "ay": 0.0,
            "x": None, "y": None, "yaw": None,
        })
    folder.mkdir(parents=True, exist_ok=True)
    key = parse_partition(folder.relative_to(partition_out(folder)).as_posix())
    pq.write_table(pa.Table.from_pylist(rows, schema=MANIFEST_STORED), folder / MANIFEST_FILE)
    (folder / SIDECAR_FILE).write_text(json.dumps({"contract": contract.as_record(), "partition": key.as_record(),
                                                   "files": {MANIFEST_FILE: file_sha256(folder / MANIFEST_FILE)}}))
    return folder


# --------------------------------------------------------------------------- timing


MIN_SECONDS = 1.0


def rate(run: Callable[[], int]) -> float:
    """Items per second of ``run`` (which returns how many it did), called until MIN_SECONDS have passed."""
    start = time.perf_counter()
    items = 0
    while True:
        items += run()
        elapsed = time.perf_counter() - start
        if elapsed >= MIN_SECONDS:
            return items / elapsed


def bare_loops(blobs: list[bytes], reduction: int) -> dict[str, Callable[[], int]]:
    """Decode loops over in-memory JPEG bytes: simplejpeg (if installed) and OpenCV, at 1/reduction."""
    from tsfreq.training.data.frames import jpeg_size

    sizes = [jpeg_size(b) for b in blobs]
    loops: dict[str, Callable[[], int]] = {}
    try:
        import simplejpeg

        mins = [(math.ceil(w / reduction), math.ceil(h / reduction)) if reduction > 1 else (0, 0) for w, h in sizes]

        def simple() -> int:
            for blob, (mw, mh) in zip(blobs, mins, strict=True):
                simplejpeg.decode_jpeg(blob, colorspace="RGB", min_width=mw, min_height=mh)
            return len(blobs)

        loops["simplejpeg"] = simple
    except ImportError:
        pass
    flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}[reduction]

    def opencv() -> int:
        for blob in blobs:
            bgr = cv2.imdecode(np.frombuffer(blob, np.uint8), flag)
            assert bgr is not None
            cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        return len(blobs)

    loops["opencv"] = opencv
    return loops


def ring_loop(blobs: list[bytes], reduction: int, batch_frames: int, buffers: int = 5) -> Callable[[], int] | None:
    """simplejpeg decoding the same bytes into a ring of batch-sized destinations, as any batching loader must.

    The bare loop decodes every frame into the same freed-and-reused block, which stays in
    the CPU cache; a loader writes each frame of a batch to its own memory. The ratio of
    this loop to the bare one is the ceiling that destination cost puts on any loader.
    """
    try:
        import simplejpeg
    except ImportError:
        return None
    from tsfreq.training.data.frames import jpeg_size

    sizes = [jpeg_size(b) for b in blobs]
    shapes = [(math.ceil(h / reduction), math.ceil(w / reduction), 3) for w, h in sizes]
    largest = (max(s[0] for s in shapes), max(s[1] for s in shapes), 3)
    ring = np.empty((buffers, batch_frames, *largest), np.uint8)
    ring.fill(1)  # touch every page now, not inside the timed loop
    mins = [(s[1], s[0]) if reduction > 1 else (0, 0) for s in shapes]

    def run() -> int:
        for k, (blob, shape, (mw, mh)) in enumerate(zip(blobs, shapes, mins, strict=True)):
            out = ring[(k // batch_frames) % buffers, k % batch_frames, : shape[0], : shape[1]]
            if out.flags.c_contiguous:
                simplejpeg.decode_jpeg(blob, colorspace="RGB", min_width=mw, min_height=mh, buffer=out)
            else:
                simplejpeg.decode_jpeg(blob, colorspace="RGB", min_width=mw, min_height=mh)
        return len(blobs)

    return run


class DatasetEpoch:
    """Whole epochs of the Dataset under a DataLoader with persistent workers; a call returns the frames decoded.

    Each call is one epoch from a fresh iterator, so its pipeline fill (the epoch restart) is
    inside the timing and nothing is left in flight afterwards to load the next measurement;
    epochs are made long (see :func:`epoch_anchors`) so that the restart is a small share.
    The first epoch (worker start-up) runs in the constructor, untimed.
    """

    def __init__(self, partition: Path, root: Path, spec: Any, workers: int, image_dtype: str, decoder: str,
                 batch: int, reuse: int) -> None:
        from torch.utils.data import DataLoader

        from tsfreq.training.data.datasets import ManifestDataset, collate

        ds = ManifestDataset(partition, root, spec=spec, image_dtype=image_dtype, decoder=decoder,
                             reuse_buffers=reuse)
        self.loader: Any = DataLoader(ds, batch_size=batch, sampler=ds.sampler(seed=0), num_workers=workers,
                                      collate_fn=collate, persistent_workers=workers > 0,
                                      prefetch_factor=2 if workers else None)
        self.epochs = 0
        self()  # warm-up epoch: workers start, buffers are allocated
        self.epochs = 0

    def __call__(self) -> int:
        frames = 0
        for batch in self.loader:
            frames += int(batch["frames_decoded"].sum())
        self.epochs += 1
        return frames

    def close(self) -> None:
        self.loader = None


def _bare_worker(connection: Any, blobs: list[bytes], reduction: int, decoder: str) -> None:
    """A persistent bare-loop process: on each request, decode for the given seconds and report the rate."""
    loop = bare_loops(blobs, reduction)[decoder]
    while True:
        seconds = connection.recv()
        if seconds is None:
            return
        start = time.perf_counter()
        items = 0
        while time.perf_counter() - start < seconds:
            items += loop()
        connection.send(items / (time.perf_counter() - start))


class ParallelBareLoop:
    """The bare decode loop in ``processes`` persistent processes at once; the rate is their sum.

    The floor for a DataLoader with that many workers: the same decoder on the same bytes
    with the same number of processes, so that neither side is given more cores.
    """

    def __init__(self, processes: int, blobs: list[bytes], reduction: int, decoder: str) -> None:
        context = multiprocessing.get_context("fork")  # the blobs are inherited, not pickled
        self.connections, self.processes = [], []
        for _ in range(processes):
            parent, child = context.Pipe()
            process = context.Process(target=_bare_worker, args=(child, blobs, reduction, decoder), daemon=True)
            process.start()
            self.connections.append(parent)
            self.processes.append(process)

    def rate(self) -> float:
        for connection in self.connections:
            connection.send(MIN_SECONDS)
        return float(sum(connection.recv() for connection in self.connections))

    def close(self) -> None:
        for connection, process in zip(self.connections, self.processes, strict=True):
            connection.send(None)
            process.join(timeout=10)


EPOCH_SECONDS = 2.0
MAX_EPOCH_ANCHORS = 512


def epoch_anchors(rows: int, bare_fps: float, frames_per_anchor: int) -> int:
    """Anchors for an epoch of about EPOCH_SECONDS at the bare loop's rate (at least the partition's rows).

    Capped at MAX_EPOCH_ANCHORS: the 64x48 sample decodes so fast that the bare rate would ask for
    tens of thousands of anchors while the Dataset, bound by per-frame overhead there, is far slower.
    """
    wanted = math.ceil(EPOCH_SECONDS * bare_fps / max(1, frames_per_anchor))
    return max(rows, min(wanted, MAX_EPOCH_ANCHORS))


def lengthened(partition: Path, anchors: int, out: Path) -> Path:
    """A copy of ``partition`` whose rows repeat until there are at least ``anchors`` (one long epoch).

    ``out`` is a partition path too; the copied sidecar records the new file's sha256, so the
    Dataset's file check passes on the copy.
    """
    table = pq.ParquetFile(partition / MANIFEST_FILE).read()  # the stored columns only (no keys from the path)
    if table.num_rows >= anchors or table.num_rows == 0:
        return partition
    copies = math.ceil(anchors / table.num_rows)
    out.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.concat_tables([table] * copies), out / MANIFEST_FILE)
    sidecar = json.loads((partition / SIDECAR_FILE).read_text())
    sidecar["files"] = {**sidecar.get("files", {}), MANIFEST_FILE: file_sha256(out / MANIFEST_FILE)}
    (out / SIDECAR_FILE).write_text(json.dumps(sidecar))
    return out


DEFAULT = DEFAULT_MAX_SLOTS
CONFIGS = (
    # (column, DataLoader workers, image dtype, batch buffers each worker may recycle)
    ("1w", 1, "uint8", DEFAULT),
    ("2w", 2, "uint8", DEFAULT),
    ("1w_fresh", 1, "uint8", 0),
    ("1w_float32", 1, "float32", DEFAULT),
)
SIZES = (
    # (name, spec, DCT reduction of the bare loop, batch size)
    ("full", "full", 1, 2),
    ("1/4", "e2edriver", 4, 8),
)


def throughput(name: str, partition: Path, root: Path, blobs: list[bytes], repeats: int) -> list[dict[str, Any]]:
    """Rows of the throughput table for one source, at full and at the contract's reduced size.

    The machine may be shared or noisy, so each round times every Dataset configuration
    right after a run of the bare loop with as many processes as it has workers, and a
    configuration's ratio is the median over rounds of its rate over that bare rate (with
    the interquartile range of those ratios).
    """
    from tsfreq.training.data.frames import ImageSpec
    from tsfreq.training.data.samples import IMAGE_SPECS

    original_rows = _rows(partition)
    frames_per_anchor = max(1, len(blobs) // max(1, original_rows))
    layout_root = partition_out(partition)
    rows = []
    for size, spec_name, reduction, batch in SIZES:
        spec = ImageSpec(scale=1.0) if spec_name == "full" else IMAGE_SPECS[spec_name]
        loops = bare_loops(blobs, reduction)
        trial: dict[str, list[float]] = {dec: [] for dec in loops}
        for _ in range(3):  # pick the fastest decoder by the median of alternating trials
            for dec, loop in loops.items():
                trial[dec].append(rate(loop))
        fastest = max(trial, key=lambda k: statistics.median(trial[k]))
        anchors = epoch_anchors(original_rows, statistics.median(trial[fastest]), frames_per_anchor)
        long_partition = lengthened(partition, anchors, layout_root / f"epochs-{anchors}" / partition.relative_to(layout_root))
        epochs = {column: DatasetEpoch(long_partition, root, spec, workers, dtype, fastest, batch, reuse)
                  for column, workers, dtype, reuse in CONFIGS}
        parallel = {workers: ParallelBareLoop(workers, blobs, reduction, fastest)
                    for workers in sorted({w for _, w, _, _ in CONFIGS if w > 1})}
        single = functools.partial(rate, loops[fastest])
        bare_for = {column: (parallel[workers].rate if workers > 1 else single) for column, workers, _, _ in CONFIGS}
        parallel_rates: dict[int, list[float]] = {workers: [] for workers in parallel}
        ring = ring_loop(blobs, reduction, batch * frames_per_anchor)
        ring_ratios: list[float] = []
        bare: dict[str, list[float]] = {dec: [] for dec in loops}
        rates: dict[str, list[float]] = {column: [] for column in epochs}
        ratios: dict[str, list[float]] = {column: [] for column in epochs}
        for _ in range(repeats):
            for dec, loop in loops.items():
                if dec != fastest:
                    bare[dec].append(rate(loop))
            if ring is not None:
                base = rate(loops[fastest])
                ring_ratios.append(rate(ring) / base)
            for column, workers, _, _ in CONFIGS:  # each configuration right after its own bare run
                base = bare_for[column]()
                (parallel_rates[workers] if workers > 1 else bare[fastest]).append(base)
                rates[column].append(rate(epochs[column]))
                ratios[column].append(rates[column][-1] / base)
        row: dict[str, Any] = {
            "source": name, "size": size, "frames": len(blobs), "batch_size": batch, "decoder": fastest,
            "epoch_anchors": _rows(long_partition),
            "bare_fps": statistics.median(bare[fastest]),
            "bare_fps_by_decoder": {dec: statistics.median(v) for dec, v in bare.items()},
            **{f"bare_{workers}proc_fps": statistics.median(v) for workers, v in parallel_rates.items()},
            "epochs_timed": {column: epochs[column].epochs for column in epochs},
        }
        row["ring_ceiling"] = statistics.median(ring_ratios) if ring_ratios else None
        for column, values in rates.items():
            row[f"dataset_{column}_fps"] = statistics.median(values)
            row[f"ratio_{column}"] = statistics.median(ratios[column])
            quartiles = statistics.quantiles(ratios[column], n=4) if len(ratios[column]) > 1 else [ratios[column][0]] * 3
            row[f"ratio_{column}_iqr"] = [quartiles[0], quartiles[2]]
        rows.append(row)
        for stream in epochs.values():
            stream.close()
        for bare_processes in parallel.values():
            bare_processes.close()
        del epochs  # ends the persistent workers of this size
    return rows


def _rows(partition: Path) -> int:
    return int(pq.ParquetFile(partition / MANIFEST_FILE).metadata.num_rows)


# --------------------------------------------------------------------------- sources


def waymo_source(tmp: Path, anchors: int) -> tuple[Path, Path, list[bytes]] | None:
    if not WAYMO_RECORD.is_file():
        return None
    from tsfreq.training.data.frames import jpeg_size

    data = WAYMO_RECORD.read_bytes()
    ranges = waymo_jpeg_ranges(WAYMO_RECORD)
    cameras: list[dict[str, Any]] = []
    for n, (offset, length) in enumerate(ranges):
        w, h = jpeg_size(data[offset : offset + length])
        cameras.append({"name": f"CAM{n + 1}", "role": ("front", "front_left", "front_right", "side_left",
                                                        "side_right")[n % 5],
                        "uri": WAYMO_RECORD.name, "t_us": 0, "width": w, "height": h, "byte_offset": offset,
                        "byte_length": length})
    part = write_partition(tmp / "waymo" / partition_path("waymo", "e2edriver", "train", 10.0), "e2edriver", cameras,
                           anchors, "waymo")
    blobs = [data[offset : offset + length] for _ in range(anchors) for offset, length in ranges]
    return part, WAYMO_RECORD.parent, blobs


def pave_manifests(tmp: Path, root: Path | None = None, name: str = "pave",
                   models: tuple[str, ...] = ("e2edriver", "tiny-ssr", "autovla"),
                   hz: tuple[float, ...] = (2.0, 10.0)) -> Path:
    from tsfreq.manifests.builder import BuildOptions, build_manifests

    out = tmp / name
    build_manifests(BuildOptions(dataset="pave", hz=list(hz), out=out, root=root, models=list(models)))
    return out


def pave_source(out: Path, root: Path | None = None) -> tuple[Path, Path, list[bytes]]:
    from tsfreq.sample_data import bundled_root
    from tsfreq.training.data.anchors import AnchorTable, open_partition

    root = root or bundled_root("pave")
    part = out / partition_path("pave", "e2edriver", "train", 10.0)
    table = AnchorTable(open_partition(part).read())
    blobs = [(root / c.uri).read_bytes() for i in range(len(table)) for f in table.anchor(i).context_frames
             for c in f.cameras]
    return part, root, blobs


RELEASE_SIZE = (1440, 1080)


def pave_release_size_source(tmp: Path) -> tuple[Path, Path, list[bytes]]:
    """The fixture's scenes at the PAVE release's image size: one 2 s drive (about 240 JPEGs)."""
    from tsfreq.adapters import pave_fixture

    drive = pave_fixture.Drive("bench", 1_714_557_600_000, 2.0, "straight", 12.0, "a")
    root = pave_fixture.generate(tmp / "pave-1080-data", image_size=RELEASE_SIZE, drives=(drive,))
    out = pave_manifests(tmp, root, "pave-1080", models=("e2edriver",), hz=(10.0,))
    return pave_source(out, root)


SMALL_CACHE = 16 << 20


def _hit_rate(ds: Any, order: Any) -> float:
    hits = decoded = 0
    for i in order:
        sample = ds[int(i)]
        hits += sample["cache_hits"]
        decoded += sample["frames_decoded"]
    return hits / (hits + decoded) if hits + decoded else 0.0


def cache_rates(out: Path) -> list[dict[str, Any]]:
    """Hit rate over one epoch per contract and frequency, for three orders and two cache sizes.

    ``bound`` is the most any cache can hit: the share of frame references that repeat an
    earlier one in the epoch. Streaming order is the IterableManifestDataset's (row groups
    in order through a 16-anchor shuffle buffer).
    """
    from tsfreq.training.data.anchors import AnchorTable, open_partition
    from tsfreq.training.data.cache import DEFAULT_CACHE_BYTES
    from tsfreq.training.data.datasets import IterableManifestDataset, ManifestDataset

    rows = []
    for model in ("e2edriver", "tiny-ssr", "autovla"):
        for hz in ("2", "10"):
            part = out / partition_path("pave", model, "train", hz)
            table = AnchorTable(open_partition(part).read())
            refs = [(c.uri, c.byte_offset) for i in range(len(table)) for f in
                    (*table.anchor(i).context_frames, table.anchor(i).recon_frame) if f is not None
                    for c in f.cameras]
            stream = IterableManifestDataset(part, shuffle_buffer=16)
            orders = {
                "sequential": range(len(table)),
                "streaming": [t.first_index + i for t, i in stream.stream()],
                "shuffled": ManifestDataset(part, image_dtype="uint8", cache_bytes=0).sampler(seed=0).indices(),
            }
            row: dict[str, Any] = {"model": model, "hz": hz, "anchors": len(table),
                                   "bound": 1 - len(set(refs)) / len(refs)}
            for name, order in orders.items():
                ds = ManifestDataset(part, image_dtype="uint8", cache_bytes=SMALL_CACHE)
                row[f"{name}_small_cache"] = _hit_rate(ds, order)
            ds = ManifestDataset(part, image_dtype="uint8", cache_bytes=DEFAULT_CACHE_BYTES)
            row["shuffled_default_cache"] = _hit_rate(ds, orders["shuffled"])
            rows.append(row)
    return rows


# --------------------------------------------------------------------------- report


def _table(rows: list[dict[str, Any]]) -> str:
    cols = [c[0] for c in CONFIGS]
    head = (f"{'source':<10}{'size':<6}{'frames':>7}{'batch':>6}{'epoch':>6}  {'decoder':<11}{'bare':>8}"
            f"{'bare 2p':>9}{'ceiling':>8}" + "".join(f"{c:>26}" for c in cols))
    lines = [head, "-" * len(head)]
    for r in rows:
        cells = "".join(f"{r[f'dataset_{c}_fps']:>9.1f} {r[f'ratio_{c}']:.2f} [{r[f'ratio_{c}_iqr'][0]:.2f}-"
                        f"{r[f'ratio_{c}_iqr'][1]:.2f}]" for c in cols)
        ceiling = f"{r['ring_ceiling']:>8.2f}" if r["ring_ceiling"] is not None else f"{'-':>8}"
        lines.append(f"{r['source']:<10}{r['size']:<6}{r['frames']:>7}{r['batch_size']:>6}{r['epoch_anchors']:>6}  "
                     f"{r['decoder']:<11}{r['bare_fps']:>8.1f}{r.get('bare_2proc_fps', float('nan')):>9.1f}{ceiling}"
                     f"{cells}")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats and anchors")
    parser.add_argument("--repeats", type=int, default=None, help="paired rounds (default 3, quick 2)")
    args = parser.parse_args()
    global MIN_SECONDS, EPOCH_SECONDS, MAX_EPOCH_ANCHORS
    repeats = args.repeats or (2 if args.quick else 3)
    MIN_SECONDS = 0.5 if args.quick else 1.0
    EPOCH_SECONDS, MAX_EPOCH_ANCHORS = (0.75, 128) if args.quick else (2.0, 512)
    with tempfile.TemporaryDirectory(prefix="tsfreq-bench-") as tmp_name:
        tmp = Path(tmp_name)
        rows: list[dict[str, Any]] = []
        waymo = waymo_source(tmp, 8 if args.quick else 16)
        if waymo is None:
            print(f"skipping the Waymo part: {WAYMO_RECORD} not found", file=sys.stderr)
        else:
            rows += throughput("waymo", *waymo, repeats=repeats)
        rows += throughput("pave1080", *pave_release_size_source(tmp), repeats=repeats)
        pave_out = pave_manifests(tmp)
        rows += throughput("pave", *pave_source(pave_out), repeats=repeats)
        cache = cache_rates(pave_out)

    print("e2edriver Dataset under a DataLoader (persistent workers, long epochs): frames/s, median ratio to the "
          "bare decode loop of the same bytes with as many processes as workers (paired runs) and [interquartile "
          "range of the ratio]")
    print("columns: ceiling = simplejpeg into batch-sized destinations / bare (what writing each frame to its own "
          "memory costs any loader); DataLoader workers; fresh = a new batch buffer per batch (reuse_buffers=0); "
          "float32 = normalised on the CPU; otherwise uint8 with the default recycled buffers")
    print(_table(rows))
    print()
    print(f"frame cache hit rate over one epoch (PAVE; bound = repeated frame references; "
          f"{SMALL_CACHE >> 20} MiB cache in three orders, then the default cache shuffled)")
    print(f"{'model':<11}{'hz':>4}{'anchors':>9}{'bound':>8}{'sequential':>12}{'streaming':>11}{'shuffled':>10}"
          f"{'shuffled@default':>18}")
    for c in cache:
        print(f"{c['model']:<11}{c['hz']:>4}{c['anchors']:>9}{c['bound']:>8.3f}{c['sequential_small_cache']:>12.3f}"
              f"{c['streaming_small_cache']:>11.3f}{c['shuffled_small_cache']:>10.3f}"
              f"{c['shuffled_default_cache']:>18.3f}")
    targets = [r for r in rows if r["source"] != "pave"]
    result = {
        "benchmark": "datasets",
        "cpu_count": os.cpu_count(),
        "repeats": repeats,
        "throughput": rows,
        "cache_hit_rate": cache,
        "judged_sources": sorted({r["source"] for r in targets}),
        "min_ratio_1w": min(r["ratio_1w"] for r in targets),
        "min_ratio_2w": min(r["ratio_2w"] for r in targets),
        "target_ratio": 0.9,
        "meets_target_1w": all(r["ratio_1w"] >= 0.9 for r in targets),
    }
    emit("datasets", {k: v for k, v in result.items() if k != "benchmark"}, quick=args.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
