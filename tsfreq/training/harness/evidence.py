"""Paired evidence over the shared val anchors: is a model better at f than at another frequency?

Every training frequency of a (dataset, model, schedule) is scored on the *same* val
anchors, so two frequencies can be compared anchor by anchor. :func:`paired_bootstrap`
estimates the difference of the mean error (``a - b``; negative: ``a`` is better), in
metres and in percent of ``b``'s mean, with a percentile interval from a bootstrap that

* resamples **scenes**, not anchors: all anchors of one scene (one drive; consecutive
  anchors are strongly correlated) enter or leave a resample together, so the interval
  is not made narrow by counting near-duplicate anchors as independent evidence;
* resamples **seeds** too: with paired seeds (the same seed trained at both frequencies,
  so the same initialisation) one draw of seeds is shared by both sides; otherwise each
  side's seeds are drawn on their own. With one seed the interval covers the val set's
  sampling only, not training noise (the report says how many seeds each comparison has);
* is **seeded** (``seed`` and the comparison's names fix the generator), so a report is
  reproducible;
* gives no interval (NaN, verdict ``no detectable difference``) for one scene and one seed:
  a single draw has nothing to resample.

The verdict (:func:`verdict`) is ``better`` when the whole interval is below zero,
``worse`` when it is above, and ``no detectable difference`` otherwise. It replaces the
old rule that called two frequencies a tie when their seed means were within one seed std.

:func:`group_evidence` applies this to a report's runs: each frequency against the
highest one and against the best one (lowest mean of the primary metric), reading each
run's per-anchor file (:func:`tsfreq.training.harness.results.read_anchor_file`, which checks
its sha256).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from tsfreq.errors import InputError
from tsfreq.training.harness.config import METRIC_COLUMNS

BETTER, WORSE, SAME = "better", "worse", "no detectable difference"
LEVEL = 0.95
DEFAULT_RESAMPLES = 2000
DEFAULT_SEED = 0


ANCHORS_DIR = "anchors"
ANCHORS = pa.schema(
    [
        pa.field("anchor", pa.string(), nullable=False),  # the manifest's sample_id ("#<i>": val position)
        pa.field("scene", pa.string(), nullable=False),  # the anchor's scene: the bootstrap's cluster
        *[pa.field(c, pa.float64()) for c in METRIC_COLUMNS],  # null: the anchor does not count there
    ]
)
"""One row per val anchor, in val order: the errors a run (or a baseline) made on it."""


def scene_of(anchor: str) -> str:
    """The scene of a ``<dataset>/<scene_id>/<t_us>`` sample id (the id itself when it has no scene part)."""
    head, sep, _ = anchor.rpartition("/")
    return head if sep and head else anchor


def _safe_part(text: str) -> bool:
    return bool(text) and text not in (".", "..") and not text.startswith(".") and "/" not in text and "\\" not in text


def anchor_rel(results_name: str, run_id: str) -> str:
    """The per-anchor file of ``run_id`` in the results file ``results_name``, relative to that file's folder:
    ``anchors/<results file stem>/<run_id>.parquet`` (two results files in one folder never share one)."""
    stem = results_name.rsplit("/", 1)[-1].removesuffix(".parquet")
    if not _safe_part(run_id) or not _safe_part(stem):
        raise InputError(f"run id {run_id!r} of {results_name} cannot name a per-anchor file")
    return f"{ANCHORS_DIR}/{stem}/{run_id}.parquet"


def anchor_path(results: Path, row: dict[str, Any]) -> Path:
    """Where ``row``'s per-anchor file lies (it must stay inside the results file's ``anchors/`` folder)."""
    rel = row.get("anchors_path")
    if not rel:
        raise InputError(f"{results}: run {row.get('run_id')} has no per-anchor errors (written before they existed)")
    parts = str(rel).split("/")
    if len(parts) != 3 or parts[0] != ANCHORS_DIR or not all(_safe_part(p) for p in parts[1:]):
        raise InputError(f"{results}: run {row.get('run_id')}, field anchors_path: {rel!r} leaves the results "
                         f"file's {ANCHORS_DIR}/ folder")
    return Path(results).parent / ANCHORS_DIR / parts[1] / parts[2]


def read_anchor_file(results: Path, row: dict[str, Any]) -> pa.Table:
    """A row's per-anchor table, its sha256 checked against the row's ``anchors_sha256``."""
    path = anchor_path(results, row)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: missing (run {row.get('run_id')} of {results}, field anchors_path)") from None
    digest = hashlib.sha256(data).hexdigest()
    if digest != row.get("anchors_sha256"):
        raise InputError(f"{path}: sha256 {digest[:16]}... differs from the {row.get('anchors_sha256')!s:.16}... "
                         f"recorded in {results} (run {row.get('run_id')}, field anchors_sha256): the file changed")
    table = pq.read_table(pa.BufferReader(data))
    missing = [f.name for f in ANCHORS if f.name not in table.column_names]
    if missing:
        raise InputError(f"{path}: not a per-anchor file (missing columns {', '.join(missing)})")
    return table.select([f.name for f in ANCHORS])


def anchor_errors(results: Path, row: dict[str, Any]) -> tuple[list[str], list[str], dict[str, np.ndarray]]:
    """(anchor keys, scenes, metric -> errors with NaN for not counted) of a row's checked per-anchor file."""
    table = read_anchor_file(results, row)
    columns = {c: table.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in METRIC_COLUMNS}
    return table.column("anchor").to_pylist(), table.column("scene").to_pylist(), columns


@dataclass(frozen=True)
class Interval:
    """A paired difference ``a - b`` (metres; ``pct``: percent of ``b``'s mean) and its bootstrap interval."""

    diff: float
    lo: float
    hi: float
    pct: float
    pct_lo: float
    pct_hi: float
    anchors: int
    scenes: int
    seeds: int
    paired_seeds: bool

    @property
    def verdict(self) -> str:
        return verdict(self.lo, self.hi)


def verdict(lo: float, hi: float) -> str:
    """``better`` (interval below 0), ``worse`` (above 0) or ``no detectable difference`` (also without an
    interval: one scene and one seed leave nothing to resample)."""
    if hi < 0:
        return BETTER
    if lo > 0:
        return WORSE
    return SAME


def rng_for(seed: int, *names: object) -> np.random.Generator:
    """A generator fixed by ``seed`` and the comparison's names (independent of report order)."""
    digest = hashlib.sha256("\x1f".join(map(str, names)).encode()).digest()
    return np.random.default_rng([int(seed), int.from_bytes(digest[:8], "little")])


def _cluster_sums(errors: np.ndarray, codes: np.ndarray, k: int) -> np.ndarray:
    """[S, N] per-anchor errors -> [S, K] sums per cluster."""
    out = np.zeros((errors.shape[0], k))
    for s in range(errors.shape[0]):
        out[s] = np.bincount(codes, weights=errors[s], minlength=k)
    return out


def paired_bootstrap(a: np.ndarray, b: np.ndarray, clusters: np.ndarray | list[str] | None = None,
                     n_resamples: int = DEFAULT_RESAMPLES, rng: np.random.Generator | None = None,
                     paired_seeds: bool = True, level: float = LEVEL) -> Interval:
    """The difference of mean errors ``a - b`` over shared anchors, with a scene-clustered bootstrap interval.

    ``a`` [Sa, N] and ``b`` [Sb, N]: per-seed errors on the same N anchors (columns in the
    same anchor order; anchors with a NaN in any seed of either side are left out).
    ``clusters``: N scene labels (None: every anchor its own cluster). ``paired_seeds``:
    row s of ``a`` and of ``b`` come from the same seed (then Sa == Sb and one seed draw is
    shared by both sides).
    """
    a, b = np.atleast_2d(np.asarray(a, dtype=np.float64)), np.atleast_2d(np.asarray(b, dtype=np.float64))
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"a has {a.shape[1]} anchors, b {b.shape[1]}: a paired comparison needs the same ones")
    if paired_seeds and a.shape[0] != b.shape[0]:
        raise ValueError("paired seeds need as many seeds on both sides")
    if n_resamples < 1:
        raise ValueError("n_resamples must be at least 1")
    keep = np.isfinite(a).all(0) & np.isfinite(b).all(0)
    a, b = a[:, keep], b[:, keep]
    labels = np.arange(keep.size)[keep] if clusters is None else np.asarray(clusters)[keep]
    _, codes = np.unique(labels, return_inverse=True)
    k = int(codes.max()) + 1 if codes.size else 0
    n = a.shape[1]
    if n == 0:
        nan = math.nan
        return Interval(nan, nan, nan, nan, nan, nan, 0, 0, a.shape[0], paired_seeds)
    rng = rng or np.random.default_rng(DEFAULT_SEED)
    sum_a, sum_b = _cluster_sums(a, codes, k), _cluster_sums(b, codes, k)
    size = np.bincount(codes, minlength=k).astype(np.float64)
    w = rng.multinomial(k, np.full(k, 1.0 / k), size=n_resamples).astype(np.float64)  # scene draws [B, K]
    va = rng.multinomial(a.shape[0], np.full(a.shape[0], 1.0 / a.shape[0]), size=n_resamples).astype(np.float64)
    vb = va if paired_seeds else rng.multinomial(b.shape[0], np.full(b.shape[0], 1.0 / b.shape[0]),
                                                 size=n_resamples).astype(np.float64)
    anchors = w @ size  # anchors in each resample
    mean_a = ((va @ sum_a) * w).sum(1) / (a.shape[0] * anchors)
    mean_b = ((vb @ sum_b) * w).sum(1) / (b.shape[0] * anchors)
    diffs, pcts = mean_a - mean_b, 100.0 * (mean_a - mean_b) / mean_b
    q = ((1 - level) / 2 * 100, (1 + level) / 2 * 100)
    lo, hi = np.percentile(diffs, q)
    plo, phi = np.percentile(pcts, q)
    point_a, point_b = float(a.mean()), float(b.mean())
    if k < 2 and a.shape[0] < 2 and b.shape[0] < 2:  # one scene, one seed: nothing to resample, no interval
        lo = hi = plo = phi = math.nan
    return Interval(point_a - point_b, float(lo), float(hi), 100.0 * (point_a - point_b) / point_b, float(plo),
                    float(phi), n, k, a.shape[0], paired_seeds)


def mean_interval(errors: np.ndarray, clusters: np.ndarray | list[str] | None = None,
                  n_resamples: int = DEFAULT_RESAMPLES, rng: np.random.Generator | None = None,
                  level: float = LEVEL) -> tuple[float, float, float]:
    """(mean, lo, hi): a mean error over seeds and anchors, with the same scene- and seed-resampling interval."""
    x = np.atleast_2d(np.asarray(errors, dtype=np.float64))
    keep = np.isfinite(x).all(0)
    x = x[:, keep]
    if x.shape[1] == 0:
        return math.nan, math.nan, math.nan
    labels = np.arange(keep.size)[keep] if clusters is None else np.asarray(clusters)[keep]
    _, codes = np.unique(labels, return_inverse=True)
    k = int(codes.max()) + 1
    rng = rng or np.random.default_rng(DEFAULT_SEED)
    sums, size = _cluster_sums(x, codes, k), np.bincount(codes, minlength=k).astype(np.float64)
    w = rng.multinomial(k, np.full(k, 1.0 / k), size=n_resamples).astype(np.float64)
    v = rng.multinomial(x.shape[0], np.full(x.shape[0], 1.0 / x.shape[0]), size=n_resamples).astype(np.float64)
    means = ((v @ sums) * w).sum(1) / (x.shape[0] * (w @ size))
    lo, hi = np.percentile(means, ((1 - level) / 2 * 100, (1 + level) / 2 * 100))
    return float(x.mean()), float(lo), float(hi)


# --------------------------------------------------------------------------- a report's runs


@dataclass
class RunErrors:
    """One run's per-anchor errors of one metric (val order) and where they came from."""

    hz: float
    seed: int
    anchors: list[str]
    scenes: list[str]
    values: np.ndarray
    source: str


ErrorLoader = Callable[[dict[str, Any]], "tuple[list[str], list[str], dict[str, np.ndarray]] | None"]


def _stack(runs: list[RunErrors], seeds: list[int]) -> np.ndarray:
    by_seed = {r.seed: r.values for r in runs}
    return np.stack([by_seed[s] for s in seeds])


def compare_runs(a: list[RunErrors], b: list[RunErrors], n_resamples: int, rng: np.random.Generator,
                 level: float = LEVEL) -> Interval:
    """``a``'s frequency against ``b``'s: paired by seed where they share seeds, else unpaired."""
    common = sorted({r.seed for r in a} & {r.seed for r in b})
    if common:
        xa, xb, paired = _stack(a, common), _stack(b, common), True
    else:
        xa = np.stack([r.values for r in sorted(a, key=lambda r: r.seed)])
        xb = np.stack([r.values for r in sorted(b, key=lambda r: r.seed)])
        paired = False
    return paired_bootstrap(xa, xb, a[0].scenes, n_resamples, rng, paired, level)


EVIDENCE_SCHEMA: dict[str, Any] = {
    "dataset": pl.String, "model": pl.String, "schedule": pl.String, "metric": pl.String, "hz": pl.Float64,
    "vs": pl.String, "vs_hz": pl.Float64, "diff": pl.Float64, "lo": pl.Float64, "hi": pl.Float64,
    "diff_pct": pl.Float64, "lo_pct": pl.Float64, "hi_pct": pl.Float64, "verdict": pl.String,
    "seeds": pl.Int64, "paired_seeds": pl.Boolean, "anchors": pl.Int64, "scenes": pl.Int64,
    "resamples": pl.Int64, "bootstrap_seed": pl.Int64,
}


def group_errors(rows: list[dict[str, Any]], metric: str, load: ErrorLoader) -> dict[float, list[RunErrors]] | None:
    """hz -> the group's runs' errors of ``metric`` (None when a run has no per-anchor file).

    Every run must have been scored on the same anchors, in the same order; a mismatch is an
    InputError naming both runs.
    """
    out: dict[float, list[RunErrors]] = {}
    reference: RunErrors | None = None
    for row in rows:
        loaded = load(row)
        if loaded is None:
            return None
        anchors, scenes, columns = loaded
        values = columns.get(metric)
        if values is None:
            raise InputError(f"{row.get('_source')}: run {row.get('run_id')}: per-anchor file has no {metric}")
        run = RunErrors(float(row["hz"]), int(row["seed"]), anchors, scenes, values, str(row.get("_source")))
        if reference is None:
            reference = run
        elif run.anchors != reference.anchors:
            raise InputError(f"{run.source}: run {row.get('run_id')} ({row['hz']:g} Hz seed {row['seed']}) was "
                             f"scored on other val anchors than {reference.source}'s {reference.hz:g} Hz seed "
                             f"{reference.seed} ({len(run.anchors)} vs {len(reference.anchors)} anchors): "
                             "they cannot be compared anchor by anchor")
        out.setdefault(run.hz, []).append(run)
    return out


def group_evidence(key: tuple[str, str, str], errors: dict[float, list[RunErrors]], best_hz: float, metric: str,
                   n_resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED) -> list[dict[str, Any]]:
    """Rows of :data:`EVIDENCE_SCHEMA`: each frequency against the highest and against ``best_hz``."""
    dataset, model, schedule = key
    highest = max(errors)
    rows: list[dict[str, Any]] = []
    for vs, ref in (("highest", highest), ("best", best_hz)):
        if ref not in errors:
            continue
        for hz in sorted(errors):
            base = {"dataset": dataset, "model": model, "schedule": schedule, "metric": metric, "hz": hz, "vs": vs,
                    "vs_hz": ref, "resamples": n_resamples, "bootstrap_seed": seed}
            if hz == ref:
                rows.append({**base, "verdict": "reference" if vs == "highest" else "best",
                             "seeds": len(errors[hz]), "anchors": len(errors[hz][0].anchors),
                             "scenes": len(set(errors[hz][0].scenes))})
                continue
            res = compare_runs(errors[hz], errors[ref], n_resamples,
                               rng_for(seed, dataset, model, schedule, metric, f"{hz:g}", f"{ref:g}"))
            rows.append({**base, "diff": res.diff, "lo": res.lo, "hi": res.hi, "diff_pct": res.pct,
                         "lo_pct": res.pct_lo, "hi_pct": res.pct_hi, "verdict": res.verdict, "seeds": res.seeds,
                         "paired_seeds": res.paired_seeds, "anchors": res.anchors, "scenes": res.scenes})
    return rows


def evidence_frame(rows: list[dict[str, Any]]) -> pl.DataFrame:
    return pl.DataFrame(rows, schema=EVIDENCE_SCHEMA)


def one_std_tie(best_mean: float, best_std: float | None, second_mean: float, second_std: float | None) -> bool:
    """The old rule (kept for results without per-anchor files): within one seed std of the best."""
    spread = max((x for x in (best_std, second_std) if x is not None and not math.isnan(x)), default=None)
    return spread is not None and second_mean - best_mean <= spread
