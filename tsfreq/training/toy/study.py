"""``tsfreq toy``: the capacity study on rendered BEV inputs, swept over frequency and width through the harness.

Data flow, the same as for the real datasets but small enough for a CPU:

1. Scenarios (real Waymo Motion shards, or synthetic ones written in the native format
   and read back; :mod:`tsfreq.training.toy.synthetic` says what they are matched to)
   -> one *sequence* per moving vehicle track (each moving vehicle is an ego in turn),
   split into train, holdout and val by a hash of (scenario id, track id). The holdout
   is a part of train used only for early stopping, never val.
2. Sample_f: :func:`tsfreq.manifests.sampling.sample_anchors` keeps anchors every 1/f s
   along each sequence's ~10 Hz timeline; Valid_m keeps those whose history, context
   frame and future lie inside the scenario with the track valid throughout. Windows are
   fixed in time (native steps of ~0.1 s), so a kept anchor is the same sample at every f.
3. Each anchor is rendered once: two BEV frames (t - 0.5 s and t) in the anchor's ego
   frame with render-space noise drawn from a generator seeded by (data seed, sequence,
   step, frame): the same anchor gets the same noisy images at every frequency.
4. Train sets at every f in ``hz``, one val set and one holdout set at ``val_hz``
   (10 Hz), run through :func:`tsfreq.training.harness.sweep.execute` for each width W and seed:
   the same results file, resumption, baselines and report as ``tsfreq sweep``.

Run length (``schedule``): ``"steps"`` (default) gives every run the same budget of
optimizer updates whatever its frequency (``protocol.steps``; cosine lr decay after a
short warm-up, early stopping on the holdout loss every ``eval_every`` updates with the
best weights restored); ``"epochs"`` is the paper's own mode: the same number of epochs
at every frequency, so a higher frequency also gets more updates.
"""

from __future__ import annotations

import hashlib
import itertools
import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import torch

from tsfreq.errors import InputError, OptionError
from tsfreq.io import canonical_json, file_sha256
from tsfreq.manifests.sampling import build_frame_index, canonical_hz, sample_anchors
from tsfreq.training.data.sharding import epoch_order
from tsfreq.training.harness.config import DEVICE_PATTERN, ModelEntry, TrainProtocol
from tsfreq.training.harness.loop import RunData
from tsfreq.training.harness.sweep import RunPlan, SweepSummary, execute
from tsfreq.training.toy.raster import CHANNELS, MapSegments, RasterSpec, RenderNoise, rasterise
from tsfreq.training.toy.scenario import Scenario, read_scenarios
from tsfreq.training.toy.synthetic import MOVING_VEHICLES, VEHICLE, generate_shard

TOY_HZ = (2.0, 4.0, 6.0, 7.0, 8.0, 9.0, 10.0)
NATIVE_TOY_HZ = 10.0
"""The scenarios' native rate (Waymo Motion: 0.1 s steps); no toy frequency may exceed it."""
TOY_MODEL = "toy-bev"
PAPER_BEST_HZ = {16: 7.0, 48: 9.0, 64: 10.0}
"""The paper's toy result: the best frequency per width."""
SCHEDULES = ("steps", "epochs")
STEP_BUDGET = 100
"""Updates per run in the default ``steps`` schedule (batch 32: 3,200 samples), the same at every f."""
DEFAULT_PROTOCOL = TrainProtocol(lr=5e-3, batch_size=32, steps=STEP_BUDGET, lr_schedule="cosine", warmup_steps=10,
                                 eval_every=25, early_stopping=2, eval_batch_size=128, grad_clip=5.0)


@dataclass(frozen=True)
class ToyOptions:
    """What defines a toy study. Everything but ``out``, ``device`` and the sweep lists goes into the data hashes."""

    out: Path
    scenarios: tuple[Path, ...] = ()  # Waymo Motion TFRecord shards; empty: generate synthetic ones
    synthetic_count: int = 4
    synthetic_agents: int = MOVING_VEHICLES  # moving vehicles besides the SDC (parked ones: PARKED_VEHICLES)
    hz: tuple[float, ...] = TOY_HZ
    val_hz: float = 10.0
    widths: tuple[int, ...] = (16, 48, 64)
    seeds: tuple[int, ...] = (0, 1, 2)
    noise: float = 1.0  # RenderNoise.at_level
    raster: RasterSpec = field(default_factory=lambda: RasterSpec(size=32, m_per_px=2.0, ego_row=24))
    history_steps: int = 11  # ego positions at t - 1.0 s .. t
    context_steps: int = 5  # the earlier BEV frame is this many native steps (0.5 s) before t
    future_steps: int = 30  # 3 s at the native ~10 Hz
    val_fraction: float = 0.2
    holdout_fraction: float = 0.15  # of the sequences, taken from train, for early stopping
    holdout_hz: float = 5.0  # the holdout's anchor frequency (lower than val's: cheaper evaluations)
    data_seed: int = 0  # the render noise
    protocol: TrainProtocol = DEFAULT_PROTOCOL
    schedule: str = "steps"  # "steps": the same update budget at every f; "epochs": the same epochs
    epochs: float = 5.0  # the "epochs" schedule's epochs per run
    residual: bool = True  # the model corrects a constant-velocity extrapolation (toy.model)
    device: str = "cpu"
    threads: int | None = 1  # torch threads (one is fastest on shared cores); None: torch's default

    def __post_init__(self) -> None:
        if self.schedule not in SCHEDULES:
            raise OptionError(f"toy: schedule {self.schedule!r} is not one of {', '.join(SCHEDULES)}")
        if not 0 < self.val_fraction < 1 or not 0 <= self.holdout_fraction < 1:
            raise OptionError("toy: val_fraction must be in (0, 1) and holdout_fraction in [0, 1)")
        if self.raster.size < 16:
            raise OptionError(f"toy: raster size {self.raster.size} is below 16 pixels")
        self._check_bounds()

    def _check_bounds(self) -> None:
        """Values that would fail later, be silently ignored or mislabel a run are refused here.

        The scenarios are sampled at their native ~10 Hz (:data:`NATIVE_TOY_HZ`): a frequency
        above it would be recorded as a run it is not, so it is refused.
        """
        def finite(value: float) -> bool:
            return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)

        def whole(value: object) -> bool:
            return isinstance(value, int) and not isinstance(value, bool)

        for name, values in (("hz", self.hz), ("val_hz", (self.val_hz,)), ("holdout_hz", (self.holdout_hz,))):
            bad = [v for v in values if not finite(v) or not 0 < v <= NATIVE_TOY_HZ]
            if bad or not values:
                raise OptionError(f"toy: {name} {bad or list(values)}: frequencies must be finite, positive and at "
                                  f"most the scenarios' native {NATIVE_TOY_HZ:g} Hz")
        if not self.widths or any(not whole(w) or not 1 <= w <= 4096 for w in self.widths):
            raise OptionError(f"toy: widths {list(self.widths)} must be whole numbers in 1..4096")
        if not self.seeds or any(not whole(s) or not 0 <= s < 2**32 for s in self.seeds):
            raise OptionError(f"toy: seeds {list(self.seeds)} must be whole numbers in [0, 2**32)")
        if not finite(self.noise) or self.noise < 0:
            raise OptionError(f"toy: noise {self.noise} must be a finite number >= 0")
        if not finite(self.raster.m_per_px) or self.raster.m_per_px <= 0:
            raise OptionError(f"toy: m_per_px {self.raster.m_per_px} must be a finite number > 0")
        if not finite(self.epochs) or self.epochs <= 0:
            raise OptionError(f"toy: epochs {self.epochs} must be a finite number > 0")
        if self.threads is not None and (not whole(self.threads) or not 1 <= self.threads <= 1024):
            raise OptionError(f"toy: threads {self.threads} must be a whole number in 1..1024")
        if not whole(self.synthetic_count) or not 1 <= self.synthetic_count <= 100_000:
            raise OptionError(f"toy: synthetic_count {self.synthetic_count} must be a whole number in 1..100000")
        if not whole(self.synthetic_agents) or self.synthetic_agents < 0:
            raise OptionError(f"toy: synthetic_agents {self.synthetic_agents} must be a whole number >= 0")
        if not DEVICE_PATTERN.match(str(self.device)):
            raise OptionError(f"toy: device {self.device!r}: expected cpu, cuda, cuda:N or auto")

    def data_record(self) -> dict[str, Any]:
        """The options that decide the samples (not the model, protocol or sweep lists)."""
        return {
            "synthetic": None if self.scenarios else {"count": self.synthetic_count, "agents": self.synthetic_agents},
            "noise": asdict(RenderNoise.at_level(self.noise)), "raster": asdict(self.raster),
            "history_steps": self.history_steps, "context_steps": self.context_steps,
            "future_steps": self.future_steps, "val_fraction": self.val_fraction, "data_seed": self.data_seed,
            "holdout_fraction": self.holdout_fraction, "holdout_hz": self.holdout_hz,
        }


def quick_options(out: Path, **changes: Any) -> ToyOptions:
    """The ``--quick`` study: one synthetic scenario, widths 16 and 48, 2/6/10 Hz, one seed, 40 updates."""
    base = ToyOptions(out=out, synthetic_count=1, widths=(16, 48), hz=(2.0, 6.0, 10.0), seeds=(0,),
                      protocol=replace(DEFAULT_PROTOCOL, steps=40, eval_every=10, warmup_steps=4))
    return replace(base, **changes)


# --------------------------------------------------------------------------- sequences and anchors


@dataclass
class Sequence:
    """One vehicle of one scenario taken as the ego."""

    scenario: Scenario
    segments: MapSegments
    track: int  # index into scenario.tracks
    split: str

    @property
    def scene_id(self) -> str:
        return f"{self.scenario.scenario_id}/{self.scenario.tracks[self.track].id}"


def _split_of(scene_id: str, val_fraction: float, holdout_fraction: float = 0.0) -> str:
    digest = hashlib.sha256(scene_id.encode()).digest()
    u = int.from_bytes(digest[:8], "big") / 2**64
    return "val" if u < val_fraction else "holdout" if u < val_fraction + holdout_fraction else "train"


MOVING_M = 5.0
"""A vehicle is an ego only if it moves at least this far over the scenario (parked cars are not predicted)."""


def load_scenarios(options: ToyOptions) -> tuple[list[Scenario], str, str]:
    """The study's scenarios, a fingerprint of their files and the dataset name results use."""
    paths = list(options.scenarios)
    name = "waymo-motion"
    if not paths:
        path = Path(options.out) / "scenarios" / f"synthetic-v2-{options.synthetic_count}x{options.synthetic_agents}.tfrecord"
        if not path.is_file():
            generate_shard(path, options.synthetic_count, 0, options.synthetic_agents)
        paths, name = [path], "waymo-motion-synthetic"
    scenarios = [s for p in paths for s in read_scenarios(p)]
    if not scenarios:
        raise InputError(f"no scenarios in {', '.join(map(str, paths))}")
    fingerprint = hashlib.sha256(canonical_json([file_sha256(p) for p in paths])).hexdigest()
    return scenarios, fingerprint, name


def sequences(scenarios: list[Scenario], options: ToyOptions) -> list[Sequence]:
    """Every vehicle track valid over at least one anchor's window, with its split."""
    span = max(options.history_steps - 1, options.context_steps) + options.future_steps + 1
    out: list[Sequence] = []
    for scenario in scenarios:
        segments = MapSegments(scenario)
        for i, track in enumerate(scenario.tracks):
            if track.object_type != VEHICLE or len(track.valid) < span:
                continue
            if not np.convolve(track.valid.astype(np.int64), np.ones(span, dtype=np.int64), "valid").max() >= span:
                continue
            xy = track.states[track.valid, :2]
            if np.hypot(*(xy[-1] - xy[0])) < MOVING_M:
                continue
            scene_id = f"{scenario.scenario_id}/{track.id}"
            out.append(Sequence(scenario, segments, i, _split_of(scene_id, options.val_fraction,
                                                                 options.holdout_fraction)))
    splits = {s.split for s in out}
    if len(out) >= 2 and not {"train", "val"} <= splits:  # too few sequences for the hash split: hold one out
        if "val" not in splits:
            out[-1].split = "val"
        if "train" not in {s.split for s in out}:
            out[0].split = "train"
    trains = [s for s in out if s.split == "train"]
    if options.holdout_fraction > 0 and len(trains) >= 2 and not any(s.split == "holdout" for s in out):
        trains[-1].split = "holdout"  # too few sequences for the hash split: hold one train sequence out
    return out


def _timeline(seqs: list[Sequence]) -> pl.DataFrame:
    rows: dict[str, list[Any]] = {"scene_id": [], "frame": [], "t_us": []}
    for seq in seqs:
        t = np.round(seq.scenario.timestamps * 1e6).astype(np.int64)
        rows["scene_id"] += [seq.scene_id] * len(t)
        rows["frame"] += list(range(len(t)))
        rows["t_us"] += t.tolist()
    return pl.DataFrame(rows, schema={"scene_id": pl.String, "frame": pl.Int64, "t_us": pl.Int64})


def _valid_step(seq: Sequence, step: int, options: ToyOptions) -> bool:
    """Valid_m of the toy: history, context frame and future inside the scenario, the track valid throughout."""
    first = step - max(options.history_steps - 1, options.context_steps)
    last = step + options.future_steps
    valid = seq.scenario.tracks[seq.track].valid
    return first >= 0 and last < len(valid) and bool(valid[first:last + 1].all())


def sample_split_counted(seqs: list[Sequence], hz: float, options: ToyOptions) -> tuple[list[tuple[int, int]], int]:
    """Sample_f then Valid_m over ``seqs``: the kept anchors as (sequence index, step), in timeline order, and
    how many Sample_f anchors Valid_m dropped."""
    if not seqs:
        return [], 0
    index = build_frame_index(_timeline(seqs))
    anchors, _ = sample_anchors(index, hz)
    position = {s.scene_id: i for i, s in enumerate(seqs)}
    sampled = [(position[scene], int(frame)) for scene, frame in anchors.select("scene_id", "frame").iter_rows()]
    kept = sorted(k for k in sampled if _valid_step(seqs[k[0]], k[1], options))
    return kept, len(sampled) - len(kept)


# --------------------------------------------------------------------------- samples


def _ego_frame(xy: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    d = xy - np.array(pose[:2])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1)


class SampleStore:
    """Rendered anchors: ``bev`` [N, 2C, S, S] float16 and the trajectories, rendered once per anchor."""

    def __init__(self, seqs: list[Sequence], anchors: Iterable[tuple[int, int]], options: ToyOptions) -> None:
        self.keys = sorted(set(anchors))
        self.position = {k: i for i, k in enumerate(self.keys)}
        n, size, c = len(self.keys), options.raster.size, len(CHANNELS)
        self.bev = torch.empty((n, 2 * c, size, size), dtype=torch.float16)
        self.history = torch.empty((n, options.history_steps, 4))
        self.future = torch.empty((n, options.future_steps, 2))
        noise = RenderNoise.at_level(options.noise)
        # anchor keys for the per-anchor files: the scenario is the scene (the paired bootstrap's cluster)
        self.ids = [f"toy/{seqs[s].scenario.scenario_id}/{seqs[s].scenario.tracks[seqs[s].track].id}@{step}"
                    for s, step in self.keys]
        for i, (s, step) in enumerate(self.keys):
            seq = seqs[s]
            states = seq.scenario.tracks[seq.track].states
            pose = (float(states[step, 0]), float(states[step, 1]), float(states[step, 6]))
            for k, at in enumerate((step - options.context_steps, step)):
                rng = np.random.default_rng([options.data_seed, s, at, k])
                image = rasterise(seq.scenario, seq.segments, at, pose, options.raster, noise, rng)
                self.bev[i, k * c:(k + 1) * c] = torch.from_numpy(image)
            past = states[step - options.history_steps + 1:step + 1]
            rot = np.array([[math.cos(pose[2]), math.sin(pose[2])], [-math.sin(pose[2]), math.cos(pose[2])]])
            hist = np.concatenate([_ego_frame(past[:, 0:2], pose), past[:, 7:9] @ rot.T], 1)
            self.history[i] = torch.from_numpy(hist.astype(np.float32))
            ahead = states[step + 1:step + options.future_steps + 1, 0:2]
            self.future[i] = torch.from_numpy(_ego_frame(ahead, pose).astype(np.float32))

    def batch(self, rows: np.ndarray) -> dict[str, Any]:
        idx = torch.from_numpy(rows)
        future = self.future[idx]
        return {"bev": self.bev[idx].float(), "history": self.history[idx], "future": future,
                "future_mask": torch.ones(future.shape[:2], dtype=torch.bool),
                "sample_id": [self.ids[i] for i in rows.tolist()]}


class ToyRunData:
    """A train set at one frequency and the shared val set, served from a :class:`SampleStore`."""

    future_step_s = 0.1

    def __init__(self, store: SampleStore, train: list[tuple[int, int]], val: list[tuple[int, int]],
                 train_hash: str, val_hash: str, future_steps: int, holdout: list[tuple[int, int]] | None = None,
                 val_hz: float | None = None) -> None:
        self.store = store
        self.train_idx = np.array([store.position[k] for k in train], dtype=np.int64)
        self.val_idx = np.array([store.position[k] for k in val], dtype=np.int64)
        self.holdout_idx = np.array([store.position[k] for k in holdout or []], dtype=np.int64)
        self.val_hz = val_hz
        self.train_dropped: int | None = None
        self.train_rows, self.val_rows = len(train), len(val)
        self.train_hash, self.val_hash = train_hash, val_hash
        self.future_steps = future_steps

    def _batches(self, rows: np.ndarray, batch_size: int) -> Iterator[dict[str, Any]]:
        for start in range(0, len(rows), batch_size):
            yield self.store.batch(rows[start:start + batch_size])

    def train_batches(self, epoch: int, batch_size: int, seed: int, num_workers: int) -> Iterable[dict[str, Any]]:
        return self._batches(self.train_idx[epoch_order(len(self.train_idx), seed, epoch)], batch_size)

    def val_batches(self, batch_size: int, num_workers: int) -> Iterable[dict[str, Any]]:
        return self._batches(self.val_idx, batch_size)

    def holdout_batches(self, batch_size: int, num_workers: int) -> Iterable[dict[str, Any]]:
        """The holdout part of train (early stopping; never the val set)."""
        if not len(self.holdout_idx):
            raise OptionError("toy: early stopping needs holdout sequences (holdout_fraction > 0 and enough scenarios)")
        return self._batches(self.holdout_idx, batch_size)


@dataclass
class ToyData:
    """Everything a toy sweep trains on: per-frequency train anchors, the val anchors, their hashes."""

    dataset: str
    store: SampleStore
    train: dict[float, list[tuple[int, int]]]
    val: list[tuple[int, int]]
    hashes: dict[str, str]  # "val" and canonical hz -> content hash
    sequences: dict[str, int]
    holdout: list[tuple[int, int]] = field(default_factory=list)
    val_hz: float = 10.0
    dropped: dict[float, int] = field(default_factory=dict)  # train anchors Valid_m dropped, per hz

    def run_data(self, hz: float, future_steps: int) -> ToyRunData:
        data = ToyRunData(self.store, self.train[hz], self.val, self.hashes[canonical_hz(hz)], self.hashes["val"],
                          future_steps, self.holdout, self.val_hz)
        data.train_dropped = self.dropped.get(hz)
        return data


def _anchor_hash(seqs: list[Sequence], anchors: list[tuple[int, int]], fingerprint: str,
                 record: dict[str, Any]) -> str:
    keys = [f"{seqs[s].scene_id}@{step}" for s, step in anchors]
    return hashlib.sha256(canonical_json({"inputs": fingerprint, "options": record, "anchors": keys})).hexdigest()


def prepare(options: ToyOptions) -> ToyData:
    """Read the scenarios, sample every train frequency and the val set, render every anchor once."""
    if not options.hz or not options.widths or not options.seeds:
        raise OptionError("toy: hz, widths and seeds must be non-empty")
    scenarios, fingerprint, dataset = load_scenarios(options)
    seqs = sequences(scenarios, options)
    train_seqs = [i for i, s in enumerate(seqs) if s.split == "train"]
    val_seqs = [i for i, s in enumerate(seqs) if s.split == "val"]
    holdout_seqs = [i for i, s in enumerate(seqs) if s.split == "holdout"]
    if not train_seqs or not val_seqs:
        raise InputError(f"toy: {len(seqs)} usable vehicle sequences, too few for a train/val split")

    dropped: dict[float, int] = {}

    def split_anchors(indices: list[int], hz: float, record: bool = False) -> list[tuple[int, int]]:
        sub = [seqs[i] for i in indices]
        kept, lost = sample_split_counted(sub, hz, options)
        if record:
            dropped[hz] = lost
        return [(indices[s], step) for s, step in kept]

    train = {float(h): split_anchors(train_seqs, float(h), True) for h in options.hz}
    val = split_anchors(val_seqs, options.val_hz)
    holdout = split_anchors(holdout_seqs, options.holdout_hz)
    if not val or not all(train.values()):
        raise InputError("toy: a train frequency or the val set kept no anchor (scenarios too short?)")
    record = options.data_record()
    hashes = {canonical_hz(h): _anchor_hash(seqs, a, fingerprint, record) for h, a in train.items()}
    hashes["val"] = _anchor_hash(seqs, val, fingerprint, record)
    store = SampleStore(seqs, [a for anchors in train.values() for a in anchors] + val + holdout, options)
    return ToyData(dataset, store, train, val, hashes,
                   {"train": len(train_seqs), "val": len(val_seqs), "holdout": len(holdout_seqs)}, holdout,
                   options.val_hz, dropped)


def _loader(data: ToyData, hz: float, future_steps: int) -> Callable[[], RunData]:
    return lambda: data.run_data(hz, future_steps)


def plans(options: ToyOptions, data: ToyData) -> list[RunPlan]:
    """One run per (width, hz, seed), in that order."""
    out = []
    params = {"in_channels": 2 * len(CHANNELS), "history_steps": options.history_steps,
              "future_steps": options.future_steps, "residual": options.residual}
    for width in options.widths:
        preset = f"w{width}"
        from tsfreq.training.toy import PRESETS

        entry = ModelEntry(TOY_MODEL, preset if preset in PRESETS else None,
                           {**params, **({} if preset in PRESETS else {"width": width})}, f"{TOY_MODEL}@w{width}")
        for hz in options.hz:
            for seed in options.seeds:
                if options.schedule == "steps":
                    schedule, epochs, steps = f"steps@{options.protocol.steps}", None, options.protocol.steps
                else:
                    schedule, epochs, steps = "epochs", options.epochs, None
                out.append(RunPlan(data.dataset, entry, float(hz), seed, schedule, epochs, steps,
                                   _loader(data, float(hz), options.future_steps)))
    return out


def run_protocol(options: ToyOptions) -> TrainProtocol:
    """The protocol runs use: in the ``epochs`` schedule without a step budget."""
    if options.schedule == "epochs":
        return replace(options.protocol, steps=None, epochs=options.epochs)
    if options.protocol.steps is None:
        raise OptionError("toy: the steps schedule needs protocol.steps")
    return options.protocol


def run_toy(options: ToyOptions, console: Any = None, show_progress: bool = True,
            report: bool = True) -> tuple[SweepSummary, ToyData]:
    """Prepare the data, sweep widths x frequencies x seeds into OUT/results.parquet, write OUT/report/."""
    if options.threads is not None:
        torch.set_num_threads(options.threads)
    data = prepare(options)
    summary = execute(plans(options, data), run_protocol(options), Path(options.out) / "results.parquet",
                      options.device, console, show_progress)
    if report and summary.rank == 0:  # under torchrun only rank 0 writes (the results and the report)
        from tsfreq.training.harness.report import write_report

        files = write_report(summary.results, Path(options.out) / "report")
        text = files.markdown.read_text()
        files.markdown.write_text(toy_section(files.best_csv, options, data) + "\n" + text)
    return summary, data


def toy_verdict(best: pl.DataFrame) -> tuple[str, list[dict[str, Any]]]:
    """Whether the paper's shift (best f 7 Hz at W16, 9 Hz at W48, 10 Hz at W64) is reproduced, and the rows."""
    rows = []
    for r in best.iter_rows(named=True):
        width = int(str(r["model"]).rsplit("@w", 1)[-1]) if "@w" in str(r["model"]) else None
        rows.append({**r, "width": width, "paper_hz": PAPER_BEST_HZ.get(width) if width is not None else None})
    rows.sort(key=lambda r: (r["width"] is None, r["width"] or 0))
    matched = [r for r in rows if r["paper_hz"] is not None]
    if not matched:
        return "no width of the paper (16, 48, 64) was run: nothing to compare", rows
    same = all(abs(r["best_hz"] - r["paper_hz"]) < 1e-9 for r in matched)
    monotone = all(a["best_hz"] <= b["best_hz"] for a, b in itertools.pairwise(rows))
    ties = any(r["tie"] for r in rows)
    if same and not ties:
        verdict = "reproduced: every width's best frequency is the paper's"
    elif same:
        verdict = "reproduced only nominally: the best frequencies are the paper's but some are ties (within one std)"
    elif monotone and len({r["best_hz"] for r in rows}) > 1:
        verdict = ("not reproduced exactly: the best frequency rises with width, but not at the paper's "
                   "frequencies")
    else:
        verdict = "not reproduced: the best frequency does not rise with width as in the paper"
    return verdict, rows


def toy_section(best_csv: Path, options: ToyOptions, data: ToyData) -> str:
    """The toy study's summary paragraph for the top of report.md."""
    best = pl.read_csv(best_csv)
    verdict, rows = toy_verdict(best)
    proto = run_protocol(options)
    length = (f"{proto.steps} updates per run at every frequency (batch {proto.batch_size}, {proto.lr_schedule} "
              f"lr {proto.lr:g}, early stopping on the holdout every {proto.eval_every} updates)"
              if options.schedule == "steps" else f"{options.epochs:g} epochs per run at every frequency")
    lines = ["# Toy capacity study", "",
             f"Data: {data.dataset}, {data.sequences['train']} train / {data.sequences.get('holdout', 0)} holdout / "
             f"{data.sequences['val']} val ego sequences, {len(data.val)} val anchors at {options.val_hz:g} Hz; "
             f"raster {options.raster.size} px at {options.raster.m_per_px:g} m/px, noise level {options.noise:g}; "
             f"{length}; seeds {', '.join(map(str, options.seeds))}.", "",
             f"**Paper's shift (7 Hz at W16, 9 Hz at W48, 10 Hz at W64): {verdict}.**", "",
             "A tie: the runner-up's mean ADE@3s is within one seed std (the larger of the two) of the best's, "
             "so the data do not single out the best frequency.", "",
             "| width | params | best hz: ADE@3s mean ± std over seeds | runner-up | tie | paper | beats CV (ADE@3s) |",
             "|---:|---:|---|---|---|---:|---|"]
    for r in rows:
        spread = "" if r["std"] is None or (isinstance(r["std"], float) and math.isnan(r["std"])) else f" ± {r['std']:.3f}"
        second = "–" if r["second_hz"] is None else f"{r['second_hz']:g} Hz ({r['second_value']:.3f})"
        paper = "–" if r["paper_hz"] is None else f"{r['paper_hz']:g}"
        cv = "–" if r["cv_ade_3s"] is None else f"{'yes' if r['beats_cv'] else 'NO'} (CV {r['cv_ade_3s']:.3f})"
        lines.append(f"| {r['width']} | {r['params']:,} | {r['best_hz']:g} Hz: {r['value']:.3f}{spread} | {second} | "
                     f"{'yes' if r['tie'] else 'no'} | {paper} | {cv} |")
    ca = _baseline_ade(Path(best_csv).parent / "baselines.csv", "constant-acceleration")
    if ca is not None and rows:
        beaten = [r for r in rows if r["value"] < ca]
        lines += ["", f"Constant acceleration reaches ADE@3s {ca:.3f} on the same val anchors: "
                  + (f"{len(beaten)} of {len(rows)} widths beat it." if beaten else "no width beats it.")]
    return "\n".join(lines) + "\n"


def _baseline_ade(path: Path, name: str) -> float | None:
    if not path.is_file():
        return None
    frame = pl.read_csv(path).filter(pl.col("model") == name)
    return None if frame.height == 0 or frame["ade_3s"][0] is None else float(frame["ade_3s"][0])
