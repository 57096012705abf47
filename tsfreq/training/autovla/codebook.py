"""The AutoVLA action codebook: 0.5 s ego-motion primitives of a 4.8 x 2.0 m box, learned from manifest futures.

Owns: turning futures into primitives, clustering them into tokens, closed-loop encoding
of a trajectory into tokens, decoding tokens back to poses, the on-disk format, and
the reconstruction metrics ``tsfreq codebook eval`` prints. NumPy only (no torch).

Primitives. A future is ``T`` poses (x, y, heading) at ``step_s`` (the autovla contract:
10 at 0.5 s) in the anchor's ego frame, the anchor itself being (0, 0, 0). Each 0.5 s
step becomes one primitive of 6 sub-poses at 0.1 s (the step's start, which is the
identity in its own frame, and 5 more), expressed in the frame of the step's start
pose. The contract stores only the 0.5 s poses, so the 0.1 s sub-poses are
**interpolated inside the trajectory**: positions by a cubic Hermite curve through the
poses (tangents from finite differences of the positions: central inside, one-sided at
the two ends), headings linearly on the unwrapped angle. Nothing is extrapolated; a
primitive never reaches past the last true pose.

Tokens. A primitive is compared by its *contour*: the 4 corners of the box (4.8 m long
along the heading, 2.0 m wide, centred on the pose) at each of its 6 sub-poses, 48
numbers. Tokens are the k-means clusters of the contours (k-means++ seeding, seeded
Lloyd iterations, so a build is a pure function of its inputs and options); each token is
the *member primitive nearest its cluster centre*, so every token is a motion that was
actually driven (a mean of contours would not be a rigid box). When the data holds fewer
distinct primitives than the requested token count, every distinct primitive becomes a
token (no clustering) and the codebook says so (``tokens`` < ``tokens_requested``). Token
0 is always the zero motion (standing still), which a small sample may otherwise lack.
Beyond ``max_primitives`` primitives (futures x steps) a seeded subsample of the futures
is used, which bounds memory and fit time (the header records ``futures_used``).

Encoding is closed-loop: starting from (0, 0, 0), each step picks the token whose contour,
placed at the pose reached so far, is nearest (sum of squared corner distances) to the
true contour of that step, then moves to the pose that token ends at; so errors do not
accumulate unseen. Decoding chains the tokens' end poses from (0, 0, 0).

File: one Parquet table (one row per token: its 6 sub-poses) whose schema metadata holds
the JSON header (format, options, counts, source manifests) and a sha256 content hash
over the token poses and the options that define them; :func:`load` checks it.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tsfreq.errors import InputError, OptionError
from tsfreq.io import canonical_json, write_parquet
from tsfreq.records import CodebookHeader, SidecarRecord, check_record, load_json, read_record

FORMAT = "tsfreq-action-codebook/1"
BOX_LENGTH_M = 4.8
BOX_WIDTH_M = 2.0
SUB_STEP_S = 0.1
STEP_S = 0.5
SUB_POSES = 6  # the step's start and 5 more at 0.1 s
DEFAULT_TOKENS = 2048
DEFAULT_MAX_PRIMITIVES = 200_000
_CHUNK = 4096


class CodebookError(InputError):
    """A codebook file is missing, not a tsfreq codebook, or its content hash does not match."""


# --------------------------------------------------------------------------- geometry


def wrap_angle(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def compose(base: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Poses ``local`` (in ``base``'s frame) in ``base``'s parent frame; both [..., 3], broadcast."""
    c, s = np.cos(base[..., 2]), np.sin(base[..., 2])
    x = base[..., 0] + c * local[..., 0] - s * local[..., 1]
    y = base[..., 1] + s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y, wrap_angle(base[..., 2] + local[..., 2])], axis=-1)


def relative(base: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """``poses`` (parent frame) in the frame of ``base``; [..., 3], broadcast."""
    c, s = np.cos(base[..., 2]), np.sin(base[..., 2])
    dx, dy = poses[..., 0] - base[..., 0], poses[..., 1] - base[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(poses[..., 2] - base[..., 2])], axis=-1)


_CORNERS = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64) * [BOX_LENGTH_M / 2, BOX_WIDTH_M / 2]


def contours(poses: np.ndarray) -> np.ndarray:
    """Box corners of poses [..., P, 3] -> flat contours [..., P * 4 * 2] (float64)."""
    c, s = np.cos(poses[..., 2])[..., None], np.sin(poses[..., 2])[..., None]
    x = poses[..., 0, None] + c * _CORNERS[:, 0] - s * _CORNERS[:, 1]
    y = poses[..., 1, None] + s * _CORNERS[:, 0] + c * _CORNERS[:, 1]
    corners = np.stack([x, y], axis=-1)  # [..., P, 4, 2]
    return corners.reshape(*poses.shape[:-2], poses.shape[-2] * 8)  # explicit: an empty batch reshapes too


def densify(future: np.ndarray, step_s: float = STEP_S, sub_step_s: float = SUB_STEP_S) -> np.ndarray:
    """Poses [B, T, 3] at ``step_s`` (the anchor (0, 0, 0) implied before them) -> [B, T * n + 1, 3] at ``sub_step_s``.

    Cubic Hermite positions with finite-difference tangents, linear unwrapped headings
    (see the module docstring). Index 0 is the anchor; index ``k * n`` is the k-th pose.
    """
    n = round(step_s / sub_step_s)
    if n < 1 or abs(n * sub_step_s - step_s) > 1e-9:
        raise OptionError(f"the future step {step_s} s is not a multiple of the sub-step {sub_step_s} s")
    future = np.asarray(future, dtype=np.float64)
    b, t = future.shape[:2]
    knots = np.concatenate([np.zeros((b, 1, 3)), future[..., :3]], axis=1)  # [B, T + 1, 3]
    pos = knots[..., :2]
    tangent = np.empty_like(pos)  # per step (dt = 1 step)
    tangent[:, 1:-1] = (pos[:, 2:] - pos[:, :-2]) / 2
    tangent[:, 0] = pos[:, 1] - pos[:, 0]
    tangent[:, -1] = pos[:, -1] - pos[:, -2]
    u = np.arange(n) / n  # [n] fractions inside a step
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    p0, p1 = pos[:, :-1, None], pos[:, 1:, None]  # [B, T, 1, 2]
    m0, m1 = tangent[:, :-1, None], tangent[:, 1:, None]
    xy = h00[:, None] * p0 + h10[:, None] * m0 + h01[:, None] * p1 + h11[:, None] * m1  # [B, T, n, 2]
    heading = np.unwrap(knots[..., 2], axis=1)
    hd = heading[:, :-1, None] + u * (heading[:, 1:, None] - heading[:, :-1, None])  # [B, T, n]
    dense = np.concatenate([xy, hd[..., None]], axis=-1).reshape(b, t * n, 3)
    last = np.concatenate([knots[:, -1:, :2], heading[:, -1:, None]], axis=-1)
    dense = np.concatenate([dense, last], axis=1)
    dense[..., 2] = wrap_angle(dense[..., 2])
    return dense


def step_windows(dense: np.ndarray, steps: int, n: int) -> np.ndarray:
    """The 6 (``n + 1``) dense poses of each step: [B, T * n + 1, 3] -> [B, T, n + 1, 3] (parent frame)."""
    index = np.arange(steps)[:, None] * n + np.arange(n + 1)  # [T, n + 1]
    return dense[:, index]


def check_step(step_s: float) -> int:
    """Sub-steps per future step; the primitives are 0.5 s (6 sub-poses at 0.1 s), so ``step_s`` must be 0.5."""
    if not math.isclose(step_s, STEP_S, abs_tol=1e-9):
        raise OptionError(f"a future step of {step_s:g} s: the action codebook's primitives are {STEP_S:g} s "
                          f"({SUB_POSES} sub-poses at {SUB_STEP_S:g} s), so the futures must be {STEP_S:g} s apart "
                          "(the autovla contract's future_step_s)")
    return SUB_POSES - 1


def primitives(future: np.ndarray, step_s: float = STEP_S) -> np.ndarray:
    """Every step of every future as a primitive: [B, T, 3] -> [B * T, 6, 3], each in its start pose's frame."""
    n = check_step(step_s)
    windows = step_windows(densify(future, step_s), future.shape[1], n)  # [B, T, 6, 3]
    local = relative(windows[:, :, :1], windows)
    return local.reshape(-1, n + 1, 3)


# --------------------------------------------------------------------------- the codebook


@dataclass
class Codebook:
    """Tokens as motion primitives (``poses`` [K, 6, 3], each in its start frame) plus the header."""

    poses: np.ndarray
    header: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.poses = np.asarray(self.poses, dtype=np.float64)
        if self.poses.ndim != 3 or self.poses.shape[1:] != (SUB_POSES, 3) or len(self.poses) < 1:
            raise CodebookError(f"codebook poses must be [K, {SUB_POSES}, 3], got {self.poses.shape}")
        self._contours = contours(self.poses)  # [K, 48]
        self._sq = (self._contours**2).sum(-1)
        self.header["content_hash"] = content_hash(self.poses)  # always the poses' own (load checked the file's)

    def __len__(self) -> int:
        return len(self.poses)

    def __repr__(self) -> str:
        return f"Codebook({len(self)} tokens, hash {self.content_hash[:12]})"

    @property
    def content_hash(self) -> str:
        return str(self.header["content_hash"])

    @property
    def ends(self) -> np.ndarray:
        """[K, 3]: the pose each token ends at, in its start frame."""
        return self.poses[:, -1]

    def nearest(self, local_contours: np.ndarray) -> np.ndarray:
        """Token ids whose contours are nearest (squared L2) to ``local_contours`` [N, 48]."""
        out = np.empty(len(local_contours), dtype=np.int64)
        for lo in range(0, len(local_contours), _CHUNK):
            chunk = local_contours[lo:lo + _CHUNK]
            d = self._sq[None, :] - 2.0 * chunk @ self._contours.T
            out[lo:lo + _CHUNK] = np.argmin(d, axis=1)
        return out

    def encode(self, future: np.ndarray, step_s: float = STEP_S) -> np.ndarray:
        """Closed-loop tokens of futures [B, T, 3] (x, y, heading at ``step_s``) -> [B, T] int64.

        Non-finite values are read as 0 (the manifests already drop anchors whose future
        is not covered).
        """
        future = np.nan_to_num(np.asarray(future, dtype=np.float64))
        if future.ndim != 3 or future.shape[-1] < 3:
            raise OptionError(f"futures must be [B, T, 3] (x, y, heading), got {future.shape}")
        n = check_step(step_s)
        b, t = future.shape[:2]
        windows = step_windows(densify(future, step_s), t, n)  # [B, T, 6, 3]
        current = np.zeros((b, 3))
        tokens = np.empty((b, t), dtype=np.int64)
        for k in range(t):  # the loop is over the 10 steps; each step is vectorised over the batch
            true_local = relative(current[:, None], windows[:, k])  # the true contour seen from the reached pose
            tokens[:, k] = self.nearest(contours(true_local))
            current = compose(current, self.ends[tokens[:, k]])
        return tokens

    def decode(self, tokens: np.ndarray) -> np.ndarray:
        """Tokens [B, T] -> poses [B, T, 3] (x, y, heading), chained from (0, 0, 0)."""
        tokens = np.asarray(tokens, dtype=np.int64)
        if tokens.ndim != 2:
            raise OptionError(f"tokens must be [B, T], got shape {tokens.shape}")
        if tokens.size and (tokens.min() < 0 or tokens.max() >= len(self)):
            raise OptionError(f"token ids must be in [0, {len(self)}), got {tokens.min()}..{tokens.max()}")
        b, t = tokens.shape
        out = np.empty((b, t, 3))
        current = np.zeros((b, 3))
        for k in range(t):
            current = compose(current, self.ends[tokens[:, k]])
            out[:, k] = current
        return out

    # ------------------------------------------------------------------ files

    def save(self, path: Path | str) -> Path:
        """Write the codebook (Parquet, header JSON in the schema metadata) atomically; returns the path."""
        path = Path(path)
        if path.is_dir():
            raise InputError(f"{path}: is a folder; give the codebook file to write (e.g. {path / 'codebook.parquet'})")
        k = len(self)
        table = pa.table({
            "token": pa.array(np.arange(k, dtype=np.int32)),
            "x": pa.array(list(self.poses[:, :, 0]), type=pa.list_(pa.float64(), SUB_POSES)),
            "y": pa.array(list(self.poses[:, :, 1]), type=pa.list_(pa.float64(), SUB_POSES)),
            "heading": pa.array(list(self.poses[:, :, 2]), type=pa.list_(pa.float64(), SUB_POSES)),
        })
        table = table.replace_schema_metadata({b"tsfreq.codebook": canonical_json(self.header)})
        write_parquet(path, table)
        return path


def content_hash(poses: np.ndarray) -> str:
    """sha256 over the token poses (float64, little-endian, C order) and the box and step sizes."""
    h = hashlib.sha256()
    h.update(canonical_json({"format": FORMAT, "box_m": [BOX_LENGTH_M, BOX_WIDTH_M], "sub_step_s": SUB_STEP_S,
                             "sub_poses": SUB_POSES, "shape": list(poses.shape)}))
    h.update(np.ascontiguousarray(poses, dtype="<f8").tobytes())
    return h.hexdigest()


def load(path: Path | str, expected_hash: str | None = None) -> Codebook:
    """Read a codebook file, checking its format, its header against its poses and its content hash.

    ``expected_hash`` (a prefix of at least 12 hex digits, case-insensitive) must match when
    given. Every way a file can be wrong (not Parquet, no or malformed header, missing or
    ragged columns, nulls, a header that disagrees with the table, altered poses) is a
    :class:`CodebookError` naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise CodebookError(f"{path}: codebook file not found (make one with `tsfreq codebook build`)")
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as exc:
        raise CodebookError(f"{path}: not a Parquet file ({exc})") from exc
    meta = (table.schema.metadata or {}).get(b"tsfreq.codebook")
    if meta is None:
        raise CodebookError(f"{path}: no tsfreq codebook header in the Parquet metadata")
    try:
        header = load_json(meta, f"{path}: the codebook header", max_bytes=1 << 20)
    except InputError as exc:  # bounded: not JSON, too large or nested too deep
        raise CodebookError(str(exc).replace("not valid JSON", "is not JSON")) from None
    if not isinstance(header, dict):
        raise CodebookError(f"{path}: the codebook header is a JSON {type(header).__name__}, not an object")
    if header.get("format") != FORMAT:
        raise CodebookError(f"{path}: format {header.get('format')!r}, expected {FORMAT!r}")
    try:
        check_record(CodebookHeader, header, f"{path}: codebook header")
    except InputError as exc:
        raise CodebookError(str(exc)) from None
    poses = _read_poses(path, table)
    _check_header(path, header, len(poses))
    actual = content_hash(poses)
    if actual != header.get("content_hash"):
        raise CodebookError(f"{path}: content hash {actual[:16]} does not match the header's "
                            f"{str(header.get('content_hash'))[:16]} (file altered?)")
    if expected_hash is not None and not (len(expected_hash) >= 12 and actual.startswith(expected_hash.lower())):
        raise CodebookError(f"{path}: content hash {actual[:16]} is not the expected {expected_hash[:16]!r} "
                            "(give at least 12 hex digits of the hash `tsfreq codebook build` printed)")
    return Codebook(poses, header)


def _read_poses(path: Path, table: pa.Table) -> np.ndarray:
    """[K, 6, 3] float64 from the x, y, heading list columns; ragged lists, nulls or NaN are refused."""
    columns = []
    for name in ("x", "y", "heading"):
        if name not in table.column_names:
            raise CodebookError(f"{path}: column {name!r} missing")
        column = table.column(name).combine_chunks()
        if not (pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type)) \
                or not pa.types.is_floating(column.type.value_type):
            raise CodebookError(f"{path}: column {name!r} is {column.type}, expected lists of floats")
        lengths = column.value_lengths().to_numpy(zero_copy_only=False)
        if column.null_count or (lengths != SUB_POSES).any() or column.flatten().null_count:
            raise CodebookError(f"{path}: column {name!r} must hold {SUB_POSES} non-null values in every row")
        columns.append(column.flatten().to_numpy(zero_copy_only=False).astype(np.float64).reshape(-1, SUB_POSES))
    poses = np.stack(columns, axis=-1)
    if len(poses) == 0 or not np.isfinite(poses).all():
        raise CodebookError(f"{path}: {'no tokens' if len(poses) == 0 else 'non-finite token poses'}")
    return poses


def _check_header(path: Path, header: dict[str, Any], tokens: int) -> None:
    """The header's geometry and counts must be this module's and the table's (they are not in the hash)."""
    expected = {"tokens": tokens, "future_step_s": STEP_S, "sub_step_s": SUB_STEP_S,
                "box_m": [BOX_LENGTH_M, BOX_WIDTH_M]}
    for key, value in expected.items():
        if header.get(key) != value:
            raise CodebookError(f"{path}: header {key} = {header.get(key)!r}, the file holds {value!r}")


# --------------------------------------------------------------------------- building


def _kmeans_pp(x: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeds (indices into ``x``), vectorised per seed.

    Seeding is sequential (one pass over the points per seed), so on large inputs it runs on
    a seeded sample of 16 k points; Lloyd's iterations then use every point.
    """
    if len(x) > 16 * k:
        pool = np.sort(rng.choice(len(x), 16 * k, replace=False))
        return pool[_kmeans_pp(x[pool], k, rng)]
    n = len(x)
    chosen = [int(rng.integers(n))]
    d2 = ((x - x[chosen[0]]) ** 2).sum(-1)
    for _ in range(1, k):
        total = d2.sum()
        if total <= 0:
            break
        nxt = int(np.searchsorted(np.cumsum(d2), rng.random() * total))
        nxt = min(nxt, n - 1)
        chosen.append(nxt)
        d2 = np.minimum(d2, ((x - x[nxt]) ** 2).sum(-1))
    return np.array(chosen)


def _assign(x: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest centre and squared distance for each row of ``x`` (chunked matmul)."""
    sq = (centres**2).sum(-1)
    labels = np.empty(len(x), dtype=np.int64)
    dist = np.empty(len(x))
    for lo in range(0, len(x), _CHUNK):
        chunk = x[lo:lo + _CHUNK]
        d = sq[None, :] - 2.0 * chunk @ centres.T
        labels[lo:lo + _CHUNK] = np.argmin(d, axis=1)
        dist[lo:lo + _CHUNK] = d[np.arange(len(chunk)), labels[lo:lo + _CHUNK]] + (chunk**2).sum(-1)
    return labels, np.maximum(dist, 0.0)


def kmeans(x: np.ndarray, k: int, seed: int, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Lloyd's k-means from k-means++ seeds: (labels, centres). Empty clusters are reseeded at the worst-fit points."""
    rng = np.random.default_rng(seed)
    centres = x[_kmeans_pp(x, k, rng)].copy()
    labels = np.full(len(x), -1)
    for _ in range(iterations):
        new, dist = _assign(x, centres)
        if np.array_equal(new, labels):
            break
        labels = new
        counts = np.bincount(labels, minlength=len(centres))
        sums = np.zeros_like(centres)
        np.add.at(sums, labels, x)
        empty = counts == 0
        centres[~empty] = sums[~empty] / counts[~empty, None]
        if empty.any():
            worst = np.argsort(-dist)[: int(empty.sum())]
            centres[empty] = x[worst]
    return labels, centres


def medoids(x: np.ndarray, labels: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Per non-empty cluster, the index of the member nearest its centre (ties: the lowest index)."""
    d = ((x - centres[labels]) ** 2).sum(-1)
    order = np.lexsort((np.arange(len(x)), d, labels))  # by cluster, then distance, then index
    first = np.ones(len(order), dtype=bool)
    first[1:] = labels[order][1:] != labels[order][:-1]
    return order[first]


@dataclass
class BuildOptions:
    tokens: int = DEFAULT_TOKENS
    seed: int = 0
    iterations: int = 50
    max_primitives: int = DEFAULT_MAX_PRIMITIVES  # a seeded subsample fits the clusters beyond this
    include_stop: bool = True

    def __post_init__(self) -> None:
        if self.tokens < 2:
            raise OptionError(f"--tokens {self.tokens}: a codebook needs at least 2 tokens")
        if self.iterations < 1 or self.max_primitives < 1:
            raise OptionError("iterations and max_primitives must be at least 1")
        if self.seed < 0:
            raise OptionError(f"--seed {self.seed}: the seed must be a non-negative integer")


def build(futures: np.ndarray, options: BuildOptions | None = None, step_s: float = STEP_S,
          sources: Sequence[dict[str, Any]] = ()) -> Codebook:
    """A codebook from futures [N, T, 3] (see the module docstring); ``sources`` goes into the header."""
    options = options or BuildOptions()
    futures = np.asarray(futures, dtype=np.float64)
    if futures.ndim != 3 or futures.shape[-1] != 3 or len(futures) == 0:
        raise InputError(f"no futures to build a codebook from (got shape {futures.shape})")
    check_step(step_s)
    total = len(futures)
    steps = futures.shape[1]
    rng = np.random.default_rng(options.seed)
    if total * steps > options.max_primitives:  # bounded memory and fit time: a seeded subsample of futures
        keep = max(1, options.max_primitives // steps)
        futures = futures[np.sort(rng.choice(total, keep, replace=False))]
    prims = primitives(futures, step_s)
    flat = np.round(prims, 6).reshape(len(prims), -1)
    distinct, first = np.unique(flat, axis=0, return_index=True)
    fit = prims[np.sort(first)]
    stop = np.zeros((1, SUB_POSES, 3))
    wanted = options.tokens - (1 if options.include_stop else 0)
    if len(fit) <= wanted:
        chosen = fit
        mode = "all distinct primitives (fewer than the requested tokens)"
    else:
        x = contours(fit)
        labels, centres = kmeans(x, wanted, options.seed, options.iterations)
        chosen = fit[medoids(x, labels, centres)]
        mode = "k-means over box-corner contours, medoid per cluster"
    if options.include_stop:
        moving = np.abs(chosen).reshape(len(chosen), -1).max(-1) > 1e-9
        chosen = np.concatenate([stop, chosen[moving]])
    header: dict[str, Any] = {
        "format": FORMAT,
        "tokens": int(len(chosen)),
        "tokens_requested": options.tokens,
        "mode": mode,
        "primitives": int(len(prims)),
        "distinct_primitives": int(len(distinct)),
        "futures": int(total),
        "futures_used": int(len(futures)),
        "future_step_s": step_s,
        "sub_step_s": SUB_STEP_S,
        "box_m": [BOX_LENGTH_M, BOX_WIDTH_M],
        "options": {"seed": options.seed, "iterations": options.iterations, "max_primitives": options.max_primitives,
                    "include_stop": options.include_stop},
        "sources": list(sources),
    }
    return Codebook(chosen, header)


# --------------------------------------------------------------------------- reconstruction error


def reconstruction_errors(book: Codebook, futures: np.ndarray, step_s: float = STEP_S,
                          horizons_s: Sequence[float] = (3.0, 5.0)) -> dict[str, float]:
    """Encode then decode ``futures`` [N, T, 3]; ADE/FDE (metres, x-y) at each horizon, plus the max FDE."""
    futures = np.nan_to_num(np.asarray(futures, dtype=np.float64))
    decoded = book.decode(book.encode(futures, step_s))
    dist = np.linalg.norm(decoded[..., :2] - futures[..., :2], axis=-1)  # [N, T]
    out: dict[str, float] = {"samples": float(len(futures))}
    for h in horizons_s:
        k = round(h / step_s)
        if k < 1 or k > futures.shape[1] or not math.isclose(k * step_s, h):
            continue
        out[f"ade_{h:g}s"] = float(dist[:, :k].mean()) if len(dist) else math.nan
        out[f"fde_{h:g}s"] = float(dist[:, k - 1].mean()) if len(dist) else math.nan
        out[f"max_fde_{h:g}s"] = float(dist[:, k - 1].max()) if len(dist) else math.nan
    return out


# --------------------------------------------------------------------------- manifests -> futures


@dataclass(frozen=True)
class FutureSet:
    """The futures of one partition: [N, T, 3] poses and where they came from."""

    partition: Path
    dataset: str
    split: str
    hz: float
    content_hash: str
    step_s: float
    futures: np.ndarray
    skipped: int  # rows whose future has a non-finite value (left out)

    def source(self) -> dict[str, Any]:
        return {"partition": self.partition.as_posix(), "dataset": self.dataset, "split": self.split, "hz": self.hz,
                "content_hash": self.content_hash, "rows": int(len(self.futures)), "skipped": self.skipped}


def read_futures(partition: Path | str) -> FutureSet:
    """x, y, heading of every row's future in an autovla partition (only the ``future`` column is read)."""
    from tsfreq.training.data.anchors import TRAJECTORY_COLUMNS, _trajectories, open_partition

    part = open_partition(partition)
    contract = part.contract
    if contract.name != "autovla":
        raise InputError(f"{part.manifest}: partition of contract {contract.name!r}; the action codebook is built "
                         "from autovla partitions")
    table = pq.read_table(part.manifest, columns=["future"])
    offsets, values = _trajectories(table.column("future").combine_chunks())
    steps = np.diff(offsets)
    if len(steps) and not (steps == contract.future_steps).all():
        bad = int(np.flatnonzero(steps != contract.future_steps)[0])
        raise InputError(f"{part.manifest}: row {bad} has {steps[bad]} future points, the contract has "
                         f"{contract.future_steps}")
    cols = [TRAJECTORY_COLUMNS[c] for c in ("x", "y", "heading")]
    futures = values[:, cols].reshape(len(steps), contract.future_steps, 3)
    finite = np.isfinite(futures).all(axis=(1, 2))
    sidecar = _sidecar(part.manifest.parent)
    info = sidecar.get("partition", {})
    return FutureSet(part.manifest.parent, part.dataset, str(info.get("split", "")), float(info.get("hz", math.nan)),
                     str(sidecar.get("content_hash", "")), contract.future_step_s, futures[finite],
                     int((~finite).sum()))


def _sidecar(partition: Path) -> dict[str, Any]:
    """The partition's sidecar (empty when absent or unreadable: the manifest itself was checked)."""
    from tsfreq.manifests.layout import SIDECAR_FILE

    try:
        value = read_record(partition / SIDECAR_FILE, SidecarRecord)
    except InputError:
        return {}
    return value


def _partition_info(partition: Path) -> dict[str, Any]:
    info = _sidecar(partition).get("partition", {})
    return info if isinstance(info, dict) else {}


def find_partitions(paths: Sequence[Path | str], split: str, hz: str = "max") -> list[Path]:
    """autovla partitions of ``split`` under manifest folders or given directly.

    A manifests folder contributes, per dataset, its highest-frequency partition
    (``hz="max"``; the densest grid holds nearly every anchor of the sparser ones, so
    stacking all frequencies would only weight primitives by how many grids kept them)
    or every frequency (``hz="all"``).
    """
    from tsfreq.manifests.builder import list_partitions

    found: list[Path] = []
    for raw in paths:
        path = Path(raw)
        if (path / "manifest.parquet").is_file():
            given = str(_partition_info(path).get("split", ""))
            if given != split:
                raise InputError(f"{path}: a {given or 'unknown'} partition, where {split} partitions are wanted "
                                 f"(a codebook is built from train futures only; eval takes --split)")
            found.append(path)
            continue
        if not path.is_dir():
            raise InputError(f"{path}: neither a manifests folder nor a partition")
        rels = [r for r in list_partitions(path) if f"/model=autovla/split={split}/" in r]
        if not rels:
            raise InputError(f"{path}: no autovla {split} partitions (build them with "
                             f"`tsfreq build-manifest --model autovla`)")
        if hz == "all":
            found.extend(path / r for r in rels)
            continue
        if hz != "max":
            raise OptionError(f"hz must be 'max' or 'all', got {hz!r}")
        best: dict[str, tuple[float, str]] = {}
        for r in rels:
            dataset, f = r.split("/")[0], float(r.rsplit("/hz=", 1)[1])
            if dataset not in best or f > best[dataset][0]:
                best[dataset] = (f, r)
        found.extend(path / r for _, r in sorted(best.values(), key=lambda v: v[1]))
    return found


def build_from_partitions(partitions: Sequence[Path], options: BuildOptions | None = None) -> Codebook:
    """A codebook from the futures of ``partitions`` (all with the contract's 0.5 s future step)."""
    sets = [read_futures(p) for p in partitions]
    if not sets:
        raise InputError("no partitions to build a codebook from")
    for s in sets:
        if not math.isclose(s.step_s, STEP_S, abs_tol=1e-9):
            raise InputError(f"{s.partition}: futures {s.step_s:g} s apart; the action codebook's primitives are "
                             f"{STEP_S:g} s (contract autovla with future_step_s = {STEP_S:g})")
    futures = np.concatenate([s.futures for s in sets])
    if len(futures) == 0:
        raise InputError("no futures to build a codebook from: " + "; ".join(
            f"{s.partition}: {len(s.futures)} rows, {s.skipped} skipped (non-finite future)" for s in sets))
    return build(futures, options, sets[0].step_s, [s.source() for s in sets])


def evaluate_partitions(book: Codebook, partitions: Sequence[Path]) -> list[dict[str, Any]]:
    """Reconstruction ADE/FDE at 3 s and 5 s per partition (one row each, with dataset, split and hz)."""
    rows = []
    for p in partitions:
        s = read_futures(p)
        rows.append({"dataset": s.dataset, "split": s.split, "hz": s.hz, "partition": s.partition.as_posix(),
                     "skipped": s.skipped, **reconstruction_errors(book, s.futures, s.step_s)})
    return rows
