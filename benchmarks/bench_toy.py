"""Toy model training throughput per width on CPU, and the harness overhead around forward/backward.

Samples/s: a harness run (train_and_evaluate) on a fixed number of optimizer steps over
rendered synthetic anchors (the default 64 px raster), per width; the median of
``--repeats`` runs. Overhead: the share of the training loop's wall time spent outside
forward + loss + backward + optimizer step (batch assembly, bookkeeping, progress), from
the same runs. Data preparation: seconds per generated synthetic scenario and
milliseconds per rendered anchor (two noisy frames), from the same ``prepare``.

    python benchmarks/bench_toy.py [--steps 20] [--repeats 3] [--threads 2] [--quick]

``--quick`` (a smoke run: 5 steps, 2 repeats, widths 16 and 48) writes
``results/toy.quick.json`` instead of ``results/toy.json``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import emit, median

from tsfreq.training.harness import registry
from tsfreq.training.harness.config import TrainProtocol
from tsfreq.training.harness.loop import resolve_device, train_and_evaluate
from tsfreq.training.toy.model import parameter_count
from tsfreq.training.toy.study import ToyOptions, prepare
from tsfreq.training.toy.synthetic import generate_shard


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--widths", default="16,48,64")
    parser.add_argument("--quick", action="store_true", help="smoke run: 5 steps, 2 repeats, widths 16,48")
    args = parser.parse_args()
    if args.quick:
        args.steps, args.repeats, args.widths = 5, 2, "16,48"
    torch.set_num_threads(args.threads)
    widths = [int(w) for w in args.widths.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        options = replace(ToyOptions(out=Path(tmp)), synthetic_count=4, hz=(10.0,))
        tick = time.perf_counter()
        generate_shard(Path(tmp) / "timing.tfrecord", options.synthetic_count)
        generate_s = (time.perf_counter() - tick) / options.synthetic_count
        tick = time.perf_counter()
        data = prepare(options)
        prepare_s = time.perf_counter() - tick - generate_s * options.synthetic_count
        render_ms = 1000 * max(prepare_s, 0.0) / len(data.store.keys)
        run_data = data.run_data(10.0, options.future_steps)
        protocol = TrainProtocol(lr=1e-3, batch_size=32, steps=args.steps)
        spec = registry.get("toy-bev")
        device = resolve_device("cpu")
        rows = []
        for width in widths:
            rates, overheads = [], []
            for repeat in range(args.repeats):
                outcome = train_and_evaluate(spec, {"width": width}, run_data, protocol, repeat, device,
                                             steps=args.steps)
                rates.append(outcome.samples_seen / outcome.train_s)
                overheads.append(1.0 - outcome.compute_s / outcome.train_s)
            rows.append({"width": width, "params": parameter_count(width), "samples_per_s": median(rates),
                         "overhead_fraction": median(overheads)})
    size = options.raster.size
    print(f"toy model, CPU, {args.threads} threads, batch 32, {args.steps} steps x {args.repeats} repeats, "
          f"input 6 x {size} x {size}")
    print(f"data: {generate_s:.2f} s per synthetic scenario, {render_ms:.1f} ms per rendered anchor")
    print(f"{'W':>4} {'params':>10} {'samples/s':>10} {'overhead':>9}")
    for r in rows:
        print(f"{r['width']:>4} {r['params']:>10,} {r['samples_per_s']:>10.1f} {100 * r['overhead_fraction']:>8.1f}%")
    emit("toy", {
        "threads": args.threads, "batch_size": 32, "steps": args.steps, "repeats": args.repeats, "raster": size,
        "widths": {str(r["width"]): {k: v for k, v in r.items() if k != "width"} for r in rows},
        "max_overhead_fraction": max(r["overhead_fraction"] for r in rows),
        "generate_s_per_scenario": generate_s, "render_ms_per_anchor": render_ms,
    }, quick=args.quick)


if __name__ == "__main__":
    main()
