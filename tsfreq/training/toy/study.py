"""``tsfreq toy``: the capacity study on rendered BEV inputs, swept over frequency and width through the harness.

Data flow, the same as for the real datasets but small enough for a CPU:

1. Scenarios (real Waymo Motion shards, or synthetic ones written in the native format
   and read back; :mod:`tsfreq.training.toy.synthetic` says what they are) are split into
   train, holdout and val *by scenario* (a hash of the scenario id), so a val scenario
   never appears in train, neither as an ego nor as an agent in a train image. Each
   moving vehicle of a scenario (the SDC first, then at most ``max_egos - 1`` others in
   a fixed hash order) becomes one *sequence*, with its scenario's split. The holdout
   is a part of train used only for early stopping (off unless asked), never val.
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

Run length (``schedule``): ``"epochs"`` (default) is the paper's protocol: the same
number of epochs at every frequency, so a higher frequency also gets more samples and
more updates; ``"steps"`` gives every run the same budget of optimizer updates whatever
its frequency (``protocol.steps``): the iteration-matched control. Both decay the lr on a
cosine after a short warm-up. Early stopping on the holdout loss (best weights
restored) runs only when ``early_stopping`` is set, in either schedule.

Named configurations (:data:`CONFIGS`, ``tsfreq toy --config NAME``): ``quick`` (a smoke
run), ``pilot`` (a short calibration run) and ``full`` (the study: each width's curve
resolved, sized for at most 90 minutes on 2 idle CPU cores).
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
from tsfreq.training.toy.motion import motion_statistics, statistics_table
from tsfreq.training.toy.raster import CHANNELS, MapSegments, RasterSpec, RenderNoise, rasterise
from tsfreq.training.toy.scenario import Scenario, read_scenarios
from tsfreq.training.toy.synthetic import GENERATOR_VERSION, MOVING_VEHICLES, VEHICLE, generate_shard

TOY_HZ = (2.0, 4.0, 6.0, 7.0, 8.0, 9.0, 10.0)
NATIVE_TOY_HZ = 10.0
"""The scenarios' native rate (Waymo Motion: 0.1 s steps); no toy frequency may exceed it."""
TOY_MODEL = "toy-bev"
PAPER_BEST_HZ = {16: 7.0, 48: 9.0, 64: 10.0}
"""The paper's toy result: the best frequency per width."""
SCHEDULES = ("epochs", "steps")
STEP_BUDGET = 300
"""Updates per run in the ``steps`` schedule (the iteration-matched control), the same at every f."""
EARLY_STOPPING_PATIENCE = 2
"""Holdout evaluations without improvement before a run stops, when early stopping is asked for."""
DEFAULT_PROTOCOL = TrainProtocol(lr=5e-3, batch_size=32, steps=STEP_BUDGET, lr_schedule="cosine", warmup_steps=20,
                                 eval_every=50, early_stopping=0, eval_batch_size=128, grad_clip=5.0)


@dataclass(frozen=True)
class ToyOptions:
    """What defines a toy study. Everything but ``out``, ``device`` and the sweep lists goes into the data hashes."""

    out: Path
    scenarios: tuple[Path, ...] = ()  # Waymo Motion TFRecord shards; empty: generate synthetic ones
    synthetic_count: int = 130
    synthetic_agents: int = MOVING_VEHICLES  # moving vehicles besides the SDC (parked ones: PARKED_VEHICLES)
    hz: tuple[float, ...] = TOY_HZ
    val_hz: float = 10.0
    widths: tuple[int, ...] = (16, 48, 64)
    seeds: tuple[int, ...] = (0, 1, 2)
    noise: float = 1.0  # RenderNoise.at_level
    raster: RasterSpec = field(default_factory=lambda: RasterSpec(size=64, m_per_px=1.0, ego_row=48))
    max_egos: int | None = 2  # egos per scenario (the SDC first); None: every moving vehicle
    history_steps: int = 11  # ego positions at t - 1.0 s .. t
    context_steps: int = 5  # the earlier BEV frame is this many native steps (0.5 s) before t
    future_steps: int = 30  # 3 s at the native ~10 Hz
    val_fraction: float = 0.2
    holdout_fraction: float = 0.0  # of the scenarios, taken from train, for early stopping (needs > 0)
    holdout_hz: float = 5.0  # the holdout's anchor frequency (lower than val's: cheaper evaluations)
    data_seed: int = 0  # the render noise
    protocol: TrainProtocol = DEFAULT_PROTOCOL
    schedule: str = "epochs"  # "epochs": the same epochs at every f (the paper's); "steps": the same updates
    epochs: float = 6.0  # the "epochs" schedule's epochs per run
    early_stopping: bool = False  # stop on the holdout loss (either schedule); never unless asked
    residual: bool = False  # True: the model corrects a constant-velocity extrapolation (toy.model)
    reference: tuple[Path, ...] = ()  # real Waymo Motion shards whose statistics the report compares with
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
        if self.max_egos is not None and self.max_egos < 1:
            raise OptionError(f"toy: max_egos {self.max_egos} must be at least 1")
        if self.early_stopping and not self.holdout_fraction > 0:
            raise OptionError("toy: early stopping needs holdout scenarios (holdout_fraction > 0)")
        if self.synthetic_count < 2 and not self.scenarios:
            raise OptionError("toy: at least 2 synthetic scenarios (one for train, one for val)")

    def data_record(self) -> dict[str, Any]:
        """The options that decide the samples (not the model, protocol or sweep lists)."""
        return {
            "synthetic": None if self.scenarios else {"count": self.synthetic_count, "agents": self.synthetic_agents,
                                                      "version": GENERATOR_VERSION},
            "split": "scenario", "max_egos": self.max_egos,
            "noise": asdict(RenderNoise.at_level(self.noise)), "raster": asdict(self.raster),
            "history_steps": self.history_steps, "context_steps": self.context_steps,
            "future_steps": self.future_steps, "val_fraction": self.val_fraction, "data_seed": self.data_seed,
            "holdout_fraction": self.holdout_fraction, "holdout_hz": self.holdout_hz,
        }


def quick_options(out: Path, **changes: Any) -> ToyOptions:
    """The ``--quick`` study: 6 synthetic scenarios, 32 px rasters, widths 16 and 48, 2/6/10 Hz, one seed,
    one epoch (shows the pipeline, not a result)."""
    base = ToyOptions(out=out, synthetic_count=6, widths=(16, 48), hz=(2.0, 6.0, 10.0), seeds=(0,), epochs=1.0,
                      max_egos=3, raster=RasterSpec(size=32, m_per_px=2.0, ego_row=24),
                      protocol=replace(DEFAULT_PROTOCOL, steps=40, eval_every=10, warmup_steps=4))
    return replace(base, **changes)


CONFIGS: dict[str, dict[str, Any]] = {
    "quick": {},
    "pilot": {"synthetic_count": 24, "hz": (2.0, 6.0, 10.0), "epochs": 4.0},
    "full": {"threads": 2},
}
"""Named studies for ``tsfreq toy --config NAME``: changes to :class:`ToyOptions`' defaults (``quick``:
:func:`quick_options`). ``full`` is the defaults (130 synthetic scenarios, 2 egos each, 64 px at 1 m/px,
widths 16/48/64, 2/4/6/7/8/9/10 Hz, seeds 0/1/2, 6 epochs per run, plain head, no early stopping) on two
torch threads, for an idle 2-core machine; ``pilot`` is the same at 24 scenarios, 2/6/10 Hz and 4 epochs."""


def config_options(name: str, out: Path, **changes: Any) -> ToyOptions:
    """The options of the named configuration (:data:`CONFIGS`), with ``changes`` on top."""
    if name not in CONFIGS:
        raise OptionError(f"toy: config {name!r} is not one of {', '.join(CONFIGS)}")
    if name == "quick":
        return quick_options(out, **changes)
    return replace(ToyOptions(out=out), **{**CONFIGS[name], **changes})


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


def _split_of(scenario_id: str, val_fraction: float, holdout_fraction: float = 0.0) -> str:
    """The split of a whole scenario (every ego and agent in it): a hash of its id."""
    digest = hashlib.sha256(f"toy-split/{scenario_id}".encode()).digest()
    u = int.from_bytes(digest[:8], "big") / 2**64
    return "val" if u < val_fraction else "holdout" if u < val_fraction + holdout_fraction else "train"


MOVING_M = 5.0
"""A vehicle is an ego only if it moves at least this far over the scenario (parked cars are not predicted)."""


def load_scenarios(options: ToyOptions) -> tuple[list[Scenario], str, str]:
    """The study's scenarios, a fingerprint of their files and the dataset name results use."""
    paths = list(options.scenarios)
    name = "waymo-motion"
    if not paths:
        path = (Path(options.out) / "scenarios"
                / f"synthetic-v{GENERATOR_VERSION}-{options.synthetic_count}x{options.synthetic_agents}.tfrecord")
        if not path.is_file():
            generate_shard(path, options.synthetic_count, 0, options.synthetic_agents)
        paths, name = [path], "waymo-motion-synthetic"
    scenarios: list[Scenario] = []
    seen: dict[str, Path] = {}
    for p in paths:
        for number, s in enumerate(read_scenarios(p)):
            if s.scenario_id in seen:
                raise InputError(f"{p}: record {number}: scenario_id {s.scenario_id!r} repeats a scenario of "
                                 f"{seen[s.scenario_id]} (the split is by scenario)")
            seen[s.scenario_id] = p
            scenarios.append(s)
    if not scenarios:
        raise InputError(f"no scenarios in {', '.join(map(str, paths))}")
    fingerprint = hashlib.sha256(canonical_json([file_sha256(p) for p in paths])).hexdigest()
    return scenarios, fingerprint, name


def scenario_splits(scenarios: list[Scenario], options: ToyOptions) -> dict[str, str]:
    """Scenario id -> "train" / "holdout" / "val": by a hash of the id, so every ego and agent of a scenario
    is in one split. With too few scenarios for the hash to give a val (or a holdout, when asked for) one,
    the last scenarios are moved there."""
    ids = [s.scenario_id for s in scenarios]
    splits = {i: _split_of(i, options.val_fraction, options.holdout_fraction) for i in ids}
    if len(ids) >= 2 and "val" not in splits.values():
        splits[ids[-1]] = "val"
    if len(ids) >= 2 and "train" not in splits.values():
        splits[ids[0]] = "train"
    trains = [i for i in ids if splits[i] == "train"]
    if options.holdout_fraction > 0 and len(trains) >= 2 and "holdout" not in splits.values():
        splits[trains[-1]] = "holdout"
    return splits


def _ego_rank(scenario_id: str, track_id: int) -> bytes:
    return hashlib.sha256(f"toy-ego/{scenario_id}/{track_id}".encode()).digest()


def sequences(scenarios: list[Scenario], options: ToyOptions) -> list[Sequence]:
    """The egos: per scenario the moving vehicle tracks valid over at least one anchor's window (the SDC
    first, the others in hash order, at most ``max_egos``), each with its scenario's split."""
    span = max(options.history_steps - 1, options.context_steps) + options.future_steps + 1
    splits = scenario_splits(scenarios, options)
    out: list[Sequence] = []
    for scenario in scenarios:
        segments: MapSegments | None = None
        usable = []
        for i, track in enumerate(scenario.tracks):
            if track.object_type != VEHICLE or len(track.valid) < span:
                continue
            if not np.convolve(track.valid.astype(np.int64), np.ones(span, dtype=np.int64), "valid").max() >= span:
                continue
            xy = track.states[track.valid, :2]
            if np.hypot(*(xy[-1] - xy[0])) < MOVING_M:
                continue
            usable.append(i)
        usable.sort(key=lambda i: (i != scenario.sdc_track_index, _ego_rank(scenario.scenario_id,
                                                                             scenario.tracks[i].id)))
        for i in usable[:options.max_egos]:
            segments = segments or MapSegments(scenario)
            out.append(Sequence(scenario, segments, i, splits[scenario.scenario_id]))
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


BEV_OFFSET, BEV_SCALE = 2.0, 50.0
"""Stored BEV pixels are uint8 ``round((value + 2) * 50)``: steps of 0.02 over [-2, 3.1] (pixels are 0 or 1
before noise; background noise of std 0.5 stays inside except in its far tails, which are clipped)."""


def encode_bev(image: np.ndarray) -> np.ndarray:
    return np.clip(np.rint((image + BEV_OFFSET) * BEV_SCALE), 0, 255).astype(np.uint8)


def decode_bev(stored: torch.Tensor) -> torch.Tensor:
    return stored.float() / BEV_SCALE - BEV_OFFSET


class SampleStore:
    """Rendered anchors: ``bev`` [N, 2C, S, S] (uint8, :func:`encode_bev`) and the trajectories, rendered once
    per anchor."""

    def __init__(self, seqs: list[Sequence], anchors: Iterable[tuple[int, int]], options: ToyOptions) -> None:
        self.keys = sorted(set(anchors))
        self.position = {k: i for i, k in enumerate(self.keys)}
        n, size, c = len(self.keys), options.raster.size, len(CHANNELS)
        self.bev = torch.empty((n, 2 * c, size, size), dtype=torch.uint8)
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
                self.bev[i, k * c:(k + 1) * c] = torch.from_numpy(encode_bev(image))
            past = states[step - options.history_steps + 1:step + 1]
            rot = np.array([[math.cos(pose[2]), math.sin(pose[2])], [-math.sin(pose[2]), math.cos(pose[2])]])
            hist = np.concatenate([_ego_frame(past[:, 0:2], pose), past[:, 7:9] @ rot.T], 1)
            self.history[i] = torch.from_numpy(hist.astype(np.float32))
            ahead = states[step + 1:step + options.future_steps + 1, 0:2]
            self.future[i] = torch.from_numpy(_ego_frame(ahead, pose).astype(np.float32))

    def batch(self, rows: np.ndarray) -> dict[str, Any]:
        idx = torch.from_numpy(rows)
        future = self.future[idx]
        return {"bev": decode_bev(self.bev[idx]), "history": self.history[idx], "future": future,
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
    scenarios: dict[str, int] = field(default_factory=dict)  # "train", "holdout", "val", "total"
    statistics: dict[str, float] = field(default_factory=dict)  # motion_statistics of every scenario read
    scenario_splits: dict[str, str] = field(default_factory=dict)  # scenario id -> split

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
    splits = scenario_splits(scenarios, options)
    train_seqs = [i for i, s in enumerate(seqs) if s.split == "train"]
    val_seqs = [i for i, s in enumerate(seqs) if s.split == "val"]
    holdout_seqs = [i for i, s in enumerate(seqs) if s.split == "holdout"]
    if not train_seqs or not val_seqs:
        raise InputError(f"toy: {len(scenarios)} scenario(s) with {len(seqs)} usable vehicle sequences: too few "
                         "for a train/val split by scenario (at least 2 scenarios with a moving vehicle each)")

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
    counts = {k: sum(v == k for v in splits.values()) for k in ("train", "holdout", "val")}
    return ToyData(dataset, store, train, val, hashes,
                   {"train": len(train_seqs), "val": len(val_seqs), "holdout": len(holdout_seqs)}, holdout,
                   options.val_hz, dropped, {**counts, "total": len(scenarios)}, motion_statistics(scenarios), splits)


def options_reference(options: ToyOptions) -> list[tuple[str, dict[str, float]]]:
    """The motion statistics of each reference shard (``options.reference``), by file name."""
    return [(Path(p).name, motion_statistics(read_scenarios(Path(p)))) for p in options.reference]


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
    """The protocol runs use: in the ``epochs`` schedule without a step budget; early stopping only when
    ``options.early_stopping`` asks for it (then with the protocol's patience, default
    :data:`EARLY_STOPPING_PATIENCE`, and its ``eval_every``)."""
    proto = options.protocol
    if options.early_stopping:
        proto = replace(proto, early_stopping=proto.early_stopping or EARLY_STOPPING_PATIENCE,
                        eval_every=proto.eval_every or 50)
    else:
        proto = replace(proto, early_stopping=0, eval_every=0)
    if options.schedule == "epochs":
        return replace(proto, steps=None, epochs=options.epochs)
    if proto.steps is None:
        raise OptionError("toy: the steps schedule needs protocol.steps")
    return proto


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

        report_dir = Path(options.out) / "report"
        files = write_report(summary.results, report_dir)
        text = files.markdown.read_text()
        section = toy_section(summary.results, report_dir, options, data)
        stats = statistics_table({f"{data.dataset} ({data.scenarios['total']} scenarios)": data.statistics,
                                  **{f"{name} (reference)": value for name, value in options_reference(options)}})
        files.markdown.write_text(section + "\n## Scenario statistics\n\n" + stats + "\n" + text)
    return summary, data


T_975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228}
"""Two-sided 95 % Student t quantiles by degrees of freedom (beyond 10: 2.0)."""


def _t(df: int) -> float:
    return T_975.get(df, 2.0)


@dataclass
class WidthCurve:
    """One width's frequency response over seeds (ADE@3s), and what it resolves."""

    width: int
    params: int
    hz: list[float]
    mean: list[float]
    std: list[float]
    seeds: list[int]
    best_hz: float
    plausible: list[float]  # frequencies whose mean is not worse than the best's at 95 % (Welch t over seeds)
    spread: float  # max - min of the means across frequencies
    max_std: float  # the largest seed std at any frequency
    val_anchors: int

    @property
    def resolved(self) -> bool:
        """The study's resolution condition: every seed std at most a third of the spread of the means (and at
        least two seeds at every frequency, so there is a std)."""
        return bool(min(self.seeds) >= 2 and self.spread > 0 and self.max_std <= self.spread / 3)

    @property
    def best_mean(self) -> float:
        return self.mean[self.hz.index(self.best_hz)]


def width_curves(results: pl.DataFrame, metric: str = "ade_3s") -> list[WidthCurve]:
    """Per width (model label ``toy-bev@w<W>``): means and stds over seeds per frequency, the best frequency and
    the frequencies it cannot be told from (diverged runs left out)."""
    runs = results.filter((pl.col("schedule") != "baseline") & ~pl.col("diverged").fill_null(False)
                          & pl.col(metric).is_not_null())
    out = []
    for (model,), group in sorted(runs.group_by("model"), key=lambda g: str(g[0][0])):
        label = str(model)
        if "@w" not in label:
            continue
        stats = (group.group_by("hz").agg(pl.col(metric).mean().alias("mean"), pl.col(metric).std().alias("std"),
                                          pl.len().alias("n"), pl.col("val_samples").max().alias("val"),
                                          pl.col("params").first().alias("params"))
                 .sort("hz"))
        hz, mean, n = stats["hz"].to_list(), stats["mean"].to_list(), stats["n"].to_list()
        std = [0.0 if v is None or math.isnan(v) else float(v) for v in stats["std"].to_list()]
        b = int(np.argmin(mean))
        plausible = []
        for i in range(len(hz)):
            se = math.sqrt(std[i] ** 2 / n[i] + std[b] ** 2 / n[b])
            df = max(min(n[i], n[b]) - 1, 1)
            if i == b or mean[i] - mean[b] <= _t(df) * se:
                plausible.append(float(hz[i]))
        out.append(WidthCurve(int(label.rsplit("@w", 1)[1]), int(stats["params"][0]), [float(h) for h in hz],
                              [float(m) for m in mean], std, [int(k) for k in n], float(hz[b]), plausible,
                              float(max(mean) - min(mean)), float(max(std)), int(stats["val"].max() or 0)))  # type: ignore[arg-type]
    out.sort(key=lambda c: c.width)
    return out


def toy_verdict(curves: list[WidthCurve]) -> str:
    """Whether the best frequency rises with width as in the paper (7 Hz at W16, 9 Hz at W48, 10 Hz at W64).

    "rises" needs the 95 % sets of plausible best frequencies ordered (each width's highest plausible
    frequency below the next width's lowest); "nominally" marks best frequencies that rise (or match the
    paper's) while the sets overlap, so the data do not tell them apart.
    """
    matched = [c for c in curves if c.width in PAPER_BEST_HZ]
    if len(curves) < 2:
        return "one width only: nothing to compare"
    best = [c.best_hz for c in curves]
    rising = all(a <= b for a, b in itertools.pairwise(best)) and best[0] < best[-1]
    separated = all(max(a.plausible) < min(b.plausible) for a, b in itertools.pairwise(curves))
    paper = bool(matched) and len(matched) == len(curves) and all(c.best_hz == PAPER_BEST_HZ[c.width]
                                                                  for c in curves)
    if separated and rising:
        return ("reproduced: the best frequency rises with width and the 95 % sets of plausible best frequencies "
                "do not overlap" + (" (at the paper's frequencies)" if paper else " (not at the paper's frequencies)"))
    if paper:
        return ("reproduced only nominally: the best frequencies are the paper's, but their 95 % sets overlap, "
                "so the data do not tell the widths apart")
    if rising:
        return ("not shown: the best frequency rises with width only nominally; the 95 % sets of plausible best "
                "frequencies overlap")
    return "not reproduced: the best frequency does not rise with width"


def _baselines(path: Path) -> dict[str, float]:
    if not path.is_file():
        return {}
    frame = pl.read_csv(path)
    return {str(r["model"]): float(r["ade_3s"]) for r in frame.iter_rows(named=True) if r["ade_3s"] is not None}


def toy_section(results_path: Path, report_dir: Path, options: ToyOptions, data: ToyData) -> str:
    """The toy study's summary for the top of report.md: data, protocol, verdict, per width the evidence."""
    results = pl.read_parquet(results_path)
    curves = width_curves(results)
    verdict = toy_verdict(curves)
    base = _baselines(report_dir / "baselines.csv")
    cv, ca = base.get("constant-velocity"), base.get("constant-acceleration")
    proto = run_protocol(options)
    early = (f"early stopping on the holdout every {proto.eval_every} updates (patience {proto.early_stopping})"
             if proto.early_stopping else "no early stopping")
    length = (f"{proto.steps} updates per run at every frequency (the iteration-matched control)"
              if options.schedule == "steps" else
              f"{options.epochs:g} epochs per run at every frequency (the paper's protocol: a higher f gets more "
              f"samples and more updates)")
    head = "constant-velocity residual head" if options.residual else "plain head (no residual)"
    n_train = {canonical_hz(h): len(a) for h, a in data.train.items()}
    lines = ["# Toy capacity study", "",
             f"Data: {data.dataset}, {data.scenarios['train']} train / {data.scenarios.get('holdout', 0)} holdout / "
             f"{data.scenarios['val']} val scenarios (split by scenario), {data.sequences['train']} / "
             f"{data.sequences.get('holdout', 0)} / {data.sequences['val']} ego sequences; train anchors per f: "
             + ", ".join(f"{k} Hz {v}" for k, v in n_train.items())
             + f"; {len(data.val)} val anchors at {options.val_hz:g} Hz. Raster {options.raster.size} px at "
             f"{options.raster.m_per_px:g} m/px, noise level {options.noise:g}; {head}; {length}; batch "
             f"{proto.batch_size}, {proto.lr_schedule} lr {proto.lr:g}; {early}; seeds "
             f"{', '.join(map(str, options.seeds))}.", "",
             f"**Capacity shift (the paper: best f 7 Hz at W16, 9 Hz at W48, 10 Hz at W64): {verdict}.**", "",
             "Each number is a mean over the seeds shown of the ADE@3s on all val anchors; the plausible set holds "
             "the frequencies whose mean is within a 95 % Welch t interval (over seeds) of the best's. Resolved: "
             "the largest seed std at any frequency is at most a third of the spread of the means across "
             "frequencies.", "",
             "| width | params | best f: ADE@3s mean ± std | plausible best f (95 %) | spread of means | max seed std "
             "| resolved | beats CV | beats CA | seeds × val anchors |",
             "|---:|---:|---|---|---:|---:|---|---|---|---|"]
    for c in curves:
        i = c.hz.index(c.best_hz)
        seeds = str(min(c.seeds)) if min(c.seeds) == max(c.seeds) else f"{min(c.seeds)}-{max(c.seeds)}"
        resolved = "– (one seed)" if max(c.seeds) < 2 else "yes" if c.resolved else "NO"
        beats_cv = "–" if cv is None else ("yes" if max(c.mean) < cv else "at best f" if c.best_mean < cv else "NO")
        beats_ca = "–" if ca is None else ("yes" if max(c.mean) < ca else "at best f" if c.best_mean < ca else "NO")
        lines.append(f"| {c.width} | {c.params:,} | {c.best_hz:g} Hz: {c.best_mean:.3f} ± {c.std[i]:.3f} | "
                     f"{', '.join(f'{h:g}' for h in c.plausible)} Hz | {c.spread:.3f} | {c.max_std:.3f} | "
                     f"{resolved} | {beats_cv} | {beats_ca} | {seeds} × {c.val_anchors} |")
    if cv is not None or ca is not None:
        lines += ["", "Baselines on the same val anchors (ADE@3s): "
                  + ", ".join(f"{k} {v:.3f}" for k, v in sorted(base.items())) + ". \"yes\": every frequency's "
                  "mean beats it; \"at best f\": only some do."]
    lines += ["", "Per-anchor errors and paired intervals are not computed yet; the intervals above are over seeds "
              "only (the val anchors are the same for every run)."]
    return "\n".join(lines) + "\n"
