"""Training samples per second of each reference model on CPU at its quick (``cpu``) preset.

What is timed: the harness's training step (forward, loss, backward, AdamW step) on
batches of real samples from the bundled PAVE sample at 10 Hz, batch 16, after warm-up
steps. Batches are decoded once before timing, so the figure is the model's cost and not
the loader's (``bench_datasets.py`` measures the loader). Each configuration is timed in
several rounds and the median is reported, at one torch thread and at every core torch
sees: on shared cores a thread pool that spins can be slower than one thread, and a
sweep should pick the faster. The baseline in the same run is the loader alone (samples
per second decoding the same batches), so ``ratio_to_loader`` says whether the model or
the data is the bottleneck of a CPU sweep.

No GPU is lent to this task; every figure is on CPU (the device is named in the JSON).

Run: ``python benchmarks/bench_models.py`` (``--quick`` for fewer rounds). Last line:
one JSON object, also written to benchmarks/results/models.json.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, median

MODELS = ("e2edriver", "bev-e2edriver", "tiny-ssr")
BATCH = 16
HZ = 10.0


def _batches(out: Path, root: Path, model: str, count: int) -> tuple[list[dict[str, Any]], float]:
    """``count`` batches of the model's contract and the loader's samples/s decoding them."""
    from tsfreq.manifests.layout import partition_path
    from tsfreq.training.data.datasets import ManifestDataset, collate

    ds = ManifestDataset(out / partition_path("pave", model, "train", HZ), root)
    n = len(ds)
    index = [[(i * BATCH + j) % n for j in range(BATCH)] for i in range(count)]
    start = time.perf_counter()
    batches = [collate(ds.__getitems__(rows)) for rows in index]
    return batches, count * BATCH / (time.perf_counter() - start)


def _train_rate(model_name: str, batches: list[dict[str, Any]], warmup: int, steps: int) -> float:
    from tsfreq.training.harness import registry

    spec = registry.get(model_name)
    torch.manual_seed(0)
    model = spec.factory(**spec.presets["cpu"])
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)

    def step(batch: dict[str, Any]) -> None:
        loss = spec.loss(batch, model(batch))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for i in range(warmup):
        step(batches[i % len(batches)])
    start = time.perf_counter()
    for i in range(steps):
        step(batches[i % len(batches)])
    return steps * BATCH / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer rounds and steps")
    args = parser.parse_args()
    rounds, steps, warmup = (2, 5, 2) if args.quick else (5, 10, 3)

    from tsfreq.manifests.builder import BuildOptions, build_manifests
    from tsfreq.sample_data import bundled_root
    from tsfreq.training.harness import registry
    from tsfreq.training.models import parameter_count

    all_threads = torch.get_num_threads()
    thread_counts = sorted({1, all_threads})
    with tempfile.TemporaryDirectory(prefix="bench-models-") as tmp:
        out, root = Path(tmp), bundled_root("pave")
        build_manifests(BuildOptions("pave", [HZ], out, root=root, models=list(MODELS)))
        data = {m: _batches(out, root, m, 4) for m in MODELS}
        rates: dict[str, dict[int, list[float]]] = {m: {t: [] for t in thread_counts} for m in MODELS}
        loader: dict[str, list[float]] = {m: [] for m in MODELS}
        for _ in range(rounds):  # interleaved, so load from other users hits every configuration alike
            for m in MODELS:
                loader[m].append(_batches(out, root, m, 2)[1])
                for t in thread_counts:
                    torch.set_num_threads(t)
                    rates[m][t].append(_train_rate(m, data[m][0], warmup, steps))
        torch.set_num_threads(all_threads)

    figures: dict[str, Any] = {"device": f"cpu ({platform.processor() or platform.machine()}, "
                                         f"{os.cpu_count()} cores visible)",
                               "batch_size": BATCH, "hz": HZ, "dataset": "pave (bundled)", "preset": "cpu",
                               "rounds": rounds, "steps_per_round": steps, "threads": thread_counts,
                               "torch": torch.__version__, "models": {}}
    print(f"{'model':<15}{'params':>10}" + "".join(f"{f'{t} thr s/s':>13}" for t in thread_counts)
          + f"{'loader s/s':>12}{'best/loader':>13}")
    for m in MODELS:
        spec = registry.get(m)
        params = parameter_count(spec.factory, spec.presets["cpu"])
        by_threads = {t: median(rates[m][t]) for t in thread_counts}
        best = max(by_threads.values())
        loader_rate = median(loader[m])
        figures["models"][m] = {
            "params": params,
            "train_samples_per_s": {str(t): round(v, 1) for t, v in by_threads.items()},
            "best_train_samples_per_s": round(best, 1),
            "loader_samples_per_s": round(loader_rate, 1),
            "ratio_to_loader": round(best / loader_rate, 3),
        }
        print(f"{m:<15}{params / 1e6:>9.2f}M" + "".join(f"{by_threads[t]:>13.1f}" for t in thread_counts)
              + f"{loader_rate:>12.1f}{best / loader_rate:>13.3f}")
    emit("models", figures, quick=args.quick)


if __name__ == "__main__":
    main()
