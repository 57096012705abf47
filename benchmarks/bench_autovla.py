"""AutoVLA on CPU: action-codebook build time and reconstruction error, and SFT samples per second.

What is measured, on the bundled PAVE sample (autovla contract, train at 10 Hz, val at 10 Hz):

* codebook: the wall time of :func:`tsfreq.training.autovla.codebook.build_from_partitions`
  at 256 tokens (k-means) and at the default 2048 (the sample has fewer distinct
  primitives, so every one becomes a token), median of several rounds, and the
  encode-then-decode ADE/FDE at 3 s and 5 s on the train and the val futures;
* SFT: optimizer steps per second of the ``cpu`` preset (tiny Qwen2.5-VL, batch 1 as in
  the study) fed by its real data path (ManifestDataset -> SFTCollator: JPEG decoding,
  chat template, tokenizer, video patches), against the same loop fed with batches
  collated before timing. ``data_share`` = 1 - with_data / precollated is the part of a
  step that goes to data loading.

No GPU is lent to this task; every figure is on CPU. Figures from a shared machine are
labelled with ``--label`` (e.g. "loaded machine") in the JSON.

Run: ``python benchmarks/bench_autovla.py`` (``--quick`` for fewer rounds). Last line: one
JSON object, also written to benchmarks/results/autovla.json.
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

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, median

TRAIN = "dataset=pave/model=autovla/split=train/hz=10"
VAL = "dataset=pave/model=autovla/split=val/hz=10"


def _codebook_figures(out: Path, rounds: int) -> tuple[dict[str, Any], Path, str]:
    from tsfreq.training.autovla import codebook as cb

    figures: dict[str, Any] = {}
    kept: tuple[Path, str] | None = None
    train, val = cb.read_futures(out / TRAIN), cb.read_futures(out / VAL)
    for tokens in (256, cb.DEFAULT_TOKENS):
        times = []
        for _ in range(rounds):
            start = time.perf_counter()
            book = cb.build_from_partitions([out / TRAIN], cb.BuildOptions(tokens=tokens))
            times.append(time.perf_counter() - start)
        on_train = cb.reconstruction_errors(book, train.futures)
        on_val = cb.reconstruction_errors(book, val.futures)
        figures[f"codebook_{tokens}"] = {
            "tokens": len(book), "mode": book.header["mode"], "primitives": book.header["primitives"],
            "build_s": round(median(times), 4),
            "train": {k: round(v, 4) for k, v in on_train.items()},
            "val": {k: round(v, 4) for k, v in on_val.items()},
        }
        if tokens == 256:
            path = book.save(out / "codebook-256.parquet")
            kept = (path, book.content_hash)
    assert kept is not None
    return figures, kept[0], kept[1]


def _sft_rates(out: Path, codebook: Path, digest: str, steps: int, warmup: int, rounds: int) -> dict[str, Any]:
    from torch.utils.data import DataLoader

    from tsfreq.training.autovla import PRESETS
    from tsfreq.training.data.datasets import ManifestDataset
    from tsfreq.training.harness import registry

    spec = registry.get("autovla")
    params = {**PRESETS["cpu"], "codebook": str(codebook), "codebook_hash": digest[:16]}
    assert spec.collate is not None
    collate = spec.collate(params)
    ds = ManifestDataset(out / TRAIN)
    torch.manual_seed(0)
    model = spec.factory(**params)
    model.train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)

    def step(batch: dict[str, Any]) -> None:
        loss = spec.loss(batch, model(batch))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def loader() -> Any:
        return iter(DataLoader(ds, batch_size=1, sampler=ds.sampler(seed=0), collate_fn=collate, num_workers=0))

    batches = [b for _, b in zip(range(steps), loader(), strict=False)]
    for b in batches[:warmup]:
        step(b)
    with_data, precollated, data_alone = [], [], []
    for _ in range(rounds):  # the three loops paired in each round, medians over the rounds
        it = loader()
        start = time.perf_counter()
        for _ in range(steps):
            step(next(it))
        with_data.append(steps / (time.perf_counter() - start))
        start = time.perf_counter()
        for b in batches:
            step(b)
        precollated.append(steps / (time.perf_counter() - start))
        start = time.perf_counter()
        it = loader()
        for _ in range(steps):
            next(it)
        data_alone.append(steps / (time.perf_counter() - start))
    a, b, collate_only = median(with_data), median(precollated), median(data_alone)
    return {"batch_size": 1, "steps": steps, "samples_per_s_with_data": round(a, 3),
            "samples_per_s_precollated": round(b, 3), "samples_per_s_data_alone": round(collate_only, 3),
            "data_share": round(1.0 - a / b, 3), "parameters": sum(p.numel() for p in model.parameters()),
            "sequence_tokens": int(batches[0]["input_ids"].shape[1])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer rounds and steps")
    parser.add_argument("--label", default="", help='how the machine was, e.g. "loaded machine"')
    args = parser.parse_args()
    rounds, steps, warmup = (1, 4, 1) if args.quick else (3, 12, 2)
    torch.set_num_threads(1)
    from tsfreq.manifests.builder import BuildOptions, build_manifests

    with tempfile.TemporaryDirectory(prefix="bench-autovla-") as tmp:
        out = Path(tmp)
        build_manifests(BuildOptions(dataset="pave", hz=[10.0], out=out, models=["autovla"], val_hz=10.0))
        codebook, path, digest = _codebook_figures(out, rounds)
        sft = _sft_rates(out, path, digest, steps, warmup, rounds)
    print(f"{'codebook':<16}{'tokens':>8}{'build s':>10}{'val ade3':>10}{'val fde3':>10}{'val ade5':>10}"
          f"{'val fde5':>10}")
    for key, row in codebook.items():
        v = row["val"]
        print(f"{key:<16}{row['tokens']:>8}{row['build_s']:>10.3f}{v['ade_3s']:>10.3f}{v['fde_3s']:>10.3f}"
              f"{v['ade_5s']:>10.3f}{v['fde_5s']:>10.3f}")
    print(f"SFT cpu preset: {sft['samples_per_s_with_data']:.2f} samples/s with its data path, "
          f"{sft['samples_per_s_precollated']:.2f} pre-collated, data alone {sft['samples_per_s_data_alone']:.2f}; "
          f"data share {sft['data_share'] * 100:.0f} %")
    emit("autovla", {"codebook": codebook, "sft": sft, "label": args.label, "quick": args.quick,
                     "device": "cpu", "threads": 1, "cpu_count": os.cpu_count(), "machine": platform.machine(),
                     "torch": torch.__version__})


if __name__ == "__main__":
    main()
