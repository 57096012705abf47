"""Valid_m: which native frames can be an anchor for a contract, and with what content.

Everything a contract asks of an anchor (camera roles, context frames at fixed offsets,
a reconstruction frame, calibrations, an ego history and a future covered by the
trajectory) depends only on the anchor's frame and on absolute-time windows around it.
So validity and content are evaluated once per frame of the split
(:func:`evaluate_frames`) and a frequency's manifest is those frames' rows taken at
Sample_f's anchors. This makes the core invariant structural: changing f changes which
anchors are kept, never what a kept sample contains.

Trajectory points come from the frame's embedded past/future where the dataset ships
them, otherwise from the dense pose track (or the timeline's global poses), transformed
into the anchor's ego frame. Points are interpolated linearly inside the trajectory,
never extrapolated: a window the trajectory does not cover drops the anchor.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from tsfreq import geometry
from tsfreq.lazy import lazy_module
from tsfreq.manifests.contracts import Contract
from tsfreq.manifests.sampling import FrameIndex, snap_times
from tsfreq.schema import CAMERA_ROLES, CONTEXT_FRAME, TRAJECTORY_FIELDS, TRAJECTORY_POINT

if TYPE_CHECKING:
    import polars as pl
else:
    pl = lazy_module("polars")  # imported on first use (start-up time)

COVERAGE_EPS_S = 1e-6
_ROLE_BIT = {role: 1 << i for i, role in enumerate(CAMERA_ROLES)}


@dataclass
class FrameValidity:
    """Per frame of the split: the first failed check (or null) and the sample content."""

    reason: np.ndarray  # object array of reason codes, None where valid
    valid: np.ndarray  # bool: no check failed
    detail: np.ndarray  # object array of human-readable details
    content: pa.Table  # one row per frame (valid or not): the contract-specific columns


def role_mask(lists: pa.ChunkedArray | pa.Array, n: int) -> np.ndarray:
    """Bitmask of the canonical roles present in each row's list of camera structs."""
    array = lists.combine_chunks() if isinstance(lists, pa.ChunkedArray) else lists
    mask = np.zeros(n, np.int64)
    if len(array) == 0:
        return mask
    parents = pc.list_parent_indices(array).to_numpy()
    roles = pc.struct_field(array.flatten(), "role").to_numpy(zero_copy_only=False)
    for role, bit in _ROLE_BIT.items():
        hit = parents[roles == role]
        if len(hit):
            mask[np.unique(hit)] |= bit
    return mask


def select_roles(lists: pa.ChunkedArray | pa.Array, roles: tuple[str, ...]) -> pa.ListArray:
    """Each row's list restricted to ``roles``, ordered as ``roles`` (first entry per role)."""
    array = lists.combine_chunks() if isinstance(lists, pa.ChunkedArray) else lists
    n = len(array)
    flat = array.flatten()
    parents = pc.list_parent_indices(array).to_numpy()
    positions = pc.index_in(pc.struct_field(flat, "role"), value_set=pa.array(roles, pa.string()))
    rank = pc.fill_null(positions, -1).to_numpy(zero_copy_only=False).astype(np.int64)
    keep = rank >= 0
    idx = np.flatnonzero(keep)
    order = idx[np.lexsort((rank[idx], parents[idx]))]
    # first entry per (row, role)
    pr = parents[order] * (len(roles) + 1) + rank[order]
    first = np.concatenate([[True], pr[1:] != pr[:-1]]) if len(pr) else np.zeros(0, bool)
    order = order[first]
    counts = np.bincount(parents[order], minlength=n)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    return pa.ListArray.from_arrays(pa.array(offsets), flat.take(pa.array(order, pa.int64())))


def _segment_interp(
    key_t: np.ndarray, values: np.ndarray, starts: np.ndarray, seg: np.ndarray, q: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate per segment: query times ``q`` in segments ``seg`` over sorted ``key_t``.

    Returns (values at q [len(q), values.shape[1]], covered mask). Segments are the
    ranges starts[i]:starts[i+1] of ``key_t``, each sorted ascending.
    """
    lo_bound, hi_bound = starts[seg], starts[seg + 1]
    nonempty = hi_bound > lo_bound
    if not len(key_t):
        return np.full((len(q), values.shape[1]), np.nan), np.zeros(len(q), bool)
    t_first = key_t[np.clip(lo_bound, 0, len(key_t) - 1)]
    t_last = key_t[np.clip(hi_bound - 1, 0, len(key_t) - 1)]
    covered = nonempty & (q >= t_first - COVERAGE_EPS_S) & (q <= t_last + COVERAGE_EPS_S)
    qc = np.clip(q, t_first, t_last)
    # search within each segment, exactly: sort keys and queries together by (segment, time,
    # key before query) and count the keys before each query (searchsorted side="right").
    # Offsetting times by segment for one float searchsorted loses precision as the segment
    # number grows (epoch seconds x hundreds of scenes), so the result depended on which
    # scenes shared a chunk; comparisons of the values themselves do not.
    seg_of_key = np.repeat(np.arange(len(starts) - 1), np.diff(starts))
    is_query = np.concatenate([np.zeros(len(key_t), np.int8), np.ones(len(q), np.int8)])
    order = np.lexsort((is_query, np.concatenate([key_t, qc]), np.concatenate([seg_of_key, seg])))
    keys_before = np.cumsum(order < len(key_t))
    queries = order >= len(key_t)
    pos = np.empty(len(q), np.int64)
    pos[order[queries] - len(key_t)] = keys_before[queries]
    hi = np.clip(pos, lo_bound + 1, np.maximum(hi_bound - 1, lo_bound + 1))
    hi = np.minimum(hi, len(key_t) - 1)
    lo = np.maximum(hi - 1, 0)
    t_lo, t_hi = key_t[lo], key_t[hi]
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(t_hi > t_lo, (qc - t_lo) / (t_hi - t_lo), 0.0)
    w = np.clip(w, 0.0, 1.0)[:, None]
    single = (hi_bound - lo_bound) == 1
    # in place: the arrays are large and every temporary costs page faults
    interp = values[lo]
    interp *= 1 - w
    upper = values[hi]
    upper *= w
    interp += upper
    del upper
    # a zero weight must not carry a neighbour's NaN in (NaN * 0 is NaN): a field missing on
    # the far side of a step (future velocities absent, past ones present) stays where it is
    # (only NaN cells are replaced, so every finite result keeps its exact bits)
    for weight, side in ((0.0, lo), (1.0, hi)):
        rows = np.flatnonzero((w[:, 0] == weight) & np.isnan(interp).any(axis=1))
        if len(rows):
            block = interp[rows]
            leaked = np.isnan(block)
            block[leaked] = values[side[rows]][leaked]
            interp[rows] = block
    interp[single] = values[np.clip(lo_bound[single], 0, len(key_t) - 1)]
    interp[~covered] = np.nan
    return interp, covered


def _interp_heading(values: np.ndarray, heading_col: int) -> np.ndarray:
    """Columns to interpolate: heading replaced by its (cos, sin) pair, appended."""
    sin, cos = geometry.sincos(values[:, heading_col])
    return np.column_stack([values, cos, sin])


def embedded_points(timeline: pa.Table, offsets: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points at ``offsets`` from each frame's embedded past+future.

    Returns (points [n, K, 8] in TRAJECTORY_FIELDS order, covered [n, K], available [n]).
    """
    n = timeline.num_rows
    past = timeline["past"].combine_chunks()
    future = timeline["future"].combine_chunks()
    available = (past.is_valid().to_numpy(zero_copy_only=False) | future.is_valid().to_numpy(zero_copy_only=False))
    merged_parts = []
    seg_parts = []
    for lists in (past, future):
        flat = lists.flatten()
        parents = pc.list_parent_indices(lists).to_numpy()
        cols = np.column_stack(
            [pc.struct_field(flat, f).to_numpy(zero_copy_only=False).astype(np.float64) for f in TRAJECTORY_FIELDS]
        ) if len(flat) else np.zeros((0, len(TRAJECTORY_FIELDS)))
        merged_parts.append(cols)
        seg_parts.append(parents)
    values = np.concatenate(merged_parts)
    seg_of_point = np.concatenate(seg_parts)
    order = np.lexsort((values[:, 0], seg_of_point))
    values, seg_of_point = values[order], seg_of_point[order]
    starts = np.concatenate([[0], np.cumsum(np.bincount(seg_of_point, minlength=n))])
    k = len(offsets)
    q = np.tile(np.asarray(offsets, np.float64), n)
    seg = np.repeat(np.arange(n), k)
    data = _interp_heading(values[:, 1:], TRAJECTORY_FIELDS.index("heading") - 1)
    out, covered = _segment_interp(values[:, 0], data, starts, seg, q)
    points = np.empty((n * k, len(TRAJECTORY_FIELDS)))
    points[:, 0] = q
    points[:, 1:] = out[:, : len(TRAJECTORY_FIELDS) - 1]
    h = TRAJECTORY_FIELDS.index("heading")
    points[:, h] = geometry.atan2(out[:, -1], out[:, -2])
    return points.reshape(n, k, -1), covered.reshape(n, k), available


def _segment_gradient(t: np.ndarray, v: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """d v / d t within each segment (central inside, one-sided at the ends)."""
    n = len(t)
    if n == 0:
        return np.zeros_like(v)
    prev = np.arange(n) - 1
    nxt = np.arange(n) + 1
    prev[starts[:-1][starts[:-1] < n]] = starts[:-1][starts[:-1] < n]
    ends = starts[1:][starts[1:] > 0] - 1
    nxt[ends] = ends
    nxt = np.minimum(nxt, n - 1)
    prev = np.maximum(prev, 0)
    dt = t[nxt] - t[prev]
    with np.errstate(invalid="ignore", divide="ignore"):
        g = (v[nxt] - v[prev]) / dt[:, None] if v.ndim == 2 else (v[nxt] - v[prev]) / dt
    return np.where(np.isfinite(g), g, 0.0)


def pose_points(
    timeline: pa.Table, poses: pa.Table | None, scene_idx: np.ndarray, n_scenes: int, scene_ids: list[str],
    offsets: list[float],
) -> tuple[np.ndarray, np.ndarray]:
    """Points at ``offsets`` from the global pose track, in each frame's ego frame.

    Uses the dense pose table where there is one, else the timeline's own x, y, yaw.
    Returns (points [n, K, 8], covered [n, K]).
    """
    n, k = timeline.num_rows, len(offsets)
    if poses is not None and poses.num_rows:
        track = pl.from_arrow(poses.select(["scene_id", "t_us", "x", "y", "yaw"]))
    else:
        track = pl.from_arrow(timeline.select(["scene_id", "t_us", "x", "y", "yaw"]))
    assert isinstance(track, pl.DataFrame)
    ids = pl.DataFrame({"scene_id": scene_ids, "scene_idx": np.arange(n_scenes)})
    track = (
        track.drop_nulls(["x", "y", "yaw"])
        .join(ids, on="scene_id", how="inner")
        .sort("scene_idx", "t_us")
        .unique(["scene_idx", "t_us"], keep="first", maintain_order=True)
    )
    seg_of_pose = track["scene_idx"].to_numpy().astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(np.bincount(seg_of_pose, minlength=n_scenes))])
    t_s = track["t_us"].to_numpy() / 1e6
    yaw = track["yaw"].to_numpy()
    # unwrap yaw per scene
    dyaw = np.diff(yaw, prepend=yaw[:1] if len(yaw) else yaw)
    dyaw = geometry.wrap_angle(dyaw)
    dyaw[starts[:-1][starts[:-1] < len(yaw)]] = 0.0
    seg_base = np.repeat(yaw[np.clip(starts[:-1], 0, max(len(yaw) - 1, 0))], np.diff(starts)) if len(yaw) else yaw
    yaw_u = seg_base + _segmented_cumsum(dyaw, starts)
    xy = np.column_stack([track["x"].to_numpy(), track["y"].to_numpy()])
    vel = _segment_gradient(t_s, xy, starts)
    acc = _segment_gradient(t_s, vel, starts)
    data = np.column_stack([xy, yaw_u, vel, acc])
    frame_t = timeline["t_us"].to_numpy() / 1e6
    q = (frame_t[:, None] + np.asarray(offsets)[None, :]).ravel()
    seg = np.repeat(scene_idx.astype(np.int64), k)
    at_q, covered = _segment_interp(t_s, data, starts, seg, q)
    at_0, covered0 = _segment_interp(t_s, data, starts, scene_idx.astype(np.int64), frame_t)
    at_0 = np.repeat(at_0, k, axis=0)
    s, c = geometry.sincos(at_0[:, 2])

    def to_ego(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # a rotation by -yaw
        return geometry.rotate(u, v, c, -s)

    px, py = to_ego(at_q[:, 0] - at_0[:, 0], at_q[:, 1] - at_0[:, 1])
    pvx, pvy = to_ego(at_q[:, 3], at_q[:, 4])
    pax, pay = to_ego(at_q[:, 5], at_q[:, 6])
    heading = geometry.wrap_angle(at_q[:, 2] - at_0[:, 2])
    points = np.column_stack([np.tile(np.asarray(offsets, float), n), px, py, heading, pvx, pvy, pax, pay])
    return points.reshape(n, k, -1), (covered & np.repeat(covered0, k)).reshape(n, k)


def _segmented_cumsum(values: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Cumulative sums restarting at each segment, each summed on its own, left to right.

    (A global cumsum minus the sum before the segment rounds differently depending on the
    segments before it, i.e. on how the scenes were chunked.) NumPy's accumulate adds in
    index order by definition (only reductions such as ``np.sum`` are pairwise / SIMD), so the
    result does not depend on threads or vector width; one call per scene.
    """
    values = np.asarray(values, np.float64)
    out = np.empty_like(values)
    for lo, hi in zip(starts[:-1].tolist(), starts[1:].tolist(), strict=True):
        np.cumsum(values[lo:hi], out=out[lo:hi])
    return out


def consumed_finite(
    timeline: pa.Table, points: np.ndarray, n_history: int, contract: Contract
) -> tuple[np.ndarray, np.ndarray]:
    """Per frame: are the fields the contract consumes all finite, and a detail naming the first that is not.

    Only ``contract.history_fields`` of the history points, ``future_fields`` of the
    future points and ``ego_fields`` of the frame's own ego state are checked: a dataset
    that ships future positions without velocities keeps its anchors for a model that
    reads positions only.
    """
    n = timeline.num_rows
    groups = [
        ("history", points[:, :n_history], contract.history_fields),
        ("future", points[:, n_history:], contract.future_fields),
    ]
    finite = np.ones(n, dtype=bool)
    detail = np.full(n, "", dtype=object)
    for what, values, fields in groups:
        for name in fields:
            ok = np.isfinite(values[:, :, TRAJECTORY_FIELDS.index(name)]).all(axis=1)
            detail[finite & ~ok] = f"NaN or infinite {what} {name}"
            finite &= ok
    for name in contract.ego_fields:
        ok = np.isfinite(timeline[name].to_numpy(zero_copy_only=False).astype(float))
        detail[finite & ~ok] = f"NaN or infinite ego state {name}"
        finite &= ok
    return finite, detail


def _points_column(points: np.ndarray) -> pa.ListArray:
    """list<TRAJECTORY_POINT>; a non-finite value (a field the contract does not consume) is written as null."""
    n, k, _ = points.shape
    flat = points.reshape(n * k, -1)
    struct = pa.StructArray.from_arrays(
        [pa.array(flat[:, i], mask=~np.isfinite(flat[:, i])) for i in range(flat.shape[1])],
        fields=list(TRAJECTORY_POINT),
    )
    return pa.ListArray.from_arrays(pa.array(np.arange(n + 1, dtype=np.int32) * k), struct)


def _context_column(
    offsets: list[float], rows: np.ndarray, ok: np.ndarray, timeline: pa.Table, cams: pa.ListArray
) -> pa.ListArray:
    """list<CONTEXT_FRAME> with one entry per offset (rows [n, K]; invalid entries are nulls)."""
    n, k = rows.shape
    safe = np.where(ok, rows, 0).ravel()
    frames = timeline["frame"].combine_chunks().take(pa.array(safe))
    times = timeline["t_us"].combine_chunks().take(pa.array(safe))
    struct = pa.StructArray.from_arrays(
        [pa.array(np.tile(np.asarray(offsets, float), n)), frames, times, cams.take(pa.array(safe))],
        fields=list(CONTEXT_FRAME),
        mask=pa.array(~ok.ravel()),
    )
    return pa.ListArray.from_arrays(pa.array(np.arange(n + 1, dtype=np.int32) * k), struct)


def evaluate_frames(
    timeline: pa.Table,
    index: FrameIndex,
    contract: Contract,
    rig: tuple[str, ...],
    poses: pa.Table | None,
) -> FrameValidity:
    """Run every Valid_m check of ``contract`` on every frame of one split's ``timeline``."""
    n = timeline.num_rows
    roles = contract.roles(rig)
    required = sum(_ROLE_BIT[r] for r in roles)
    cam_mask = role_mask(timeline["cameras"], n)
    calib_mask = role_mask(timeline["calibrations"], n)
    scene_of_row = np.empty(n, np.int64)
    frames_np = index.frames.select("row", "scene_idx").to_numpy()
    scene_of_row[frames_np[:, 0]] = frames_np[:, 1]

    checks: list[tuple[str, np.ndarray, np.ndarray]] = []  # (reason, failed, detail)

    def add(reason: str, failed: Any, detail: np.ndarray | str) -> None:
        failed = np.asarray(failed, dtype=bool)
        det = np.full(n, detail, dtype=object) if isinstance(detail, str) else detail
        checks.append((reason, failed, det))

    def missing_roles(mask: np.ndarray) -> np.ndarray:
        """'missing roles: a b' per row; text is built once per distinct mask, not per row."""
        details = np.full(len(mask), "", dtype=object)
        for value in np.unique(mask & required):
            if value == required:
                continue
            lacking = " ".join(r for r in roles if not value & _ROLE_BIT[r])
            details[(mask & required) == value] = f"missing roles: {lacking}"
        return details

    add("missing_camera", (cam_mask & required) != required, missing_roles(cam_mask))
    if contract.requires_calibration:
        add("missing_calibration", (calib_mask & required) != required, missing_roles(calib_mask))

    # context frames (and the reconstruction frame) snapped with Sample_f's rule
    def resolve(offsets: list[float]) -> tuple[np.ndarray, np.ndarray, pl.DataFrame]:
        k = len(offsets)
        base_t = timeline["t_us"].to_numpy()
        q = pl.DataFrame(
            {
                "scene_idx": np.repeat(scene_of_row, k).astype(np.uint32),
                "q_t_us": (base_t[:, None] + np.round(np.asarray(offsets) * 1e6).astype(np.int64)[None, :]).ravel(),
            }
        )
        margin = int(max(abs(o) for o in offsets) * 1e6) + 1
        snapped = snap_times(index, q, margin_us=margin)
        rows = snapped["row"].fill_null(-1).to_numpy().astype(np.int64).reshape(n, k)
        return rows, rows >= 0, snapped

    ctx_offsets = list(contract.context_offsets_s)
    ctx_rows, ctx_ok, ctx_snap = resolve(ctx_offsets)
    q_t = ctx_snap["q_t_us"].to_numpy().reshape(n, len(ctx_offsets))
    lo = (ctx_snap["t0"].to_numpy() - ctx_snap["tolerance_us"].to_numpy()).reshape(n, -1)
    hi = (ctx_snap["t1"].to_numpy() + ctx_snap["tolerance_us"].to_numpy()).reshape(n, -1)
    outside = (~ctx_ok) & ((q_t < lo) | (q_t > hi))
    add("context_out_of_scene", outside.any(axis=1), "context frame outside the scene")
    add("no_context_frame", ((~ctx_ok) & ~outside).any(axis=1), "no native frame near a context time")
    ctx_cam_ok = np.where(ctx_ok, (cam_mask[np.clip(ctx_rows, 0, None)] & required) == required, True)
    add("context_missing_camera", (~ctx_cam_ok).any(axis=1), "a context frame lacks a required camera")

    recon_rows = np.full(n, -1, np.int64)
    if contract.recon_offset_s is not None:
        r_rows, r_ok, r_snap = resolve([contract.recon_offset_s])
        r_q = r_snap["q_t_us"].to_numpy()
        r_out = (~r_ok[:, 0]) & (
            (r_q > r_snap["t1"].to_numpy() + r_snap["tolerance_us"].to_numpy())
            | (r_q < r_snap["t0"].to_numpy() - r_snap["tolerance_us"].to_numpy())
        )
        add("recon_out_of_scene", r_out, "reconstruction frame outside the scene")
        add("no_recon_frame", (~r_ok[:, 0]) & ~r_out, "no native frame near the reconstruction time")
        r_cam = np.where(r_ok[:, 0], (cam_mask[np.clip(r_rows[:, 0], 0, None)] & required) == required, True)
        add("context_missing_camera", ~r_cam, "the reconstruction frame lacks a required camera")
        recon_rows = r_rows[:, 0]

    # trajectories: embedded where shipped, else the pose track
    hist_off, fut_off = contract.history_offsets_s(), contract.future_offsets_s()
    all_off = hist_off + fut_off
    points, covered, available = embedded_points(timeline, all_off)
    if not available.all():
        scene_ids = index.scenes["scene_id"].to_list()
        p_points, p_cov = pose_points(timeline, poses, scene_of_row, len(scene_ids), scene_ids, all_off)
        points = np.where(available[:, None, None], points, p_points)
        covered = np.where(available[:, None], covered, p_cov)
    nh = len(hist_off)
    add("history_short", ~covered[:, :nh].all(axis=1), f"trajectory does not reach {hist_off[0]:g} s")
    add("future_short", ~covered[:, nh:].all(axis=1), f"trajectory does not reach +{fut_off[-1]:g} s")
    finite, which = consumed_finite(timeline, points, nh, contract)
    add("nonfinite_state", ~finite, which)

    reason = np.full(n, None, dtype=object)
    detail = np.full(n, None, dtype=object)
    valid = np.ones(n, dtype=bool)
    for code, failed, det in reversed(checks):  # the first check in order wins
        reason[failed] = code
        detail[failed] = det[failed]
        valid &= ~failed

    cams = select_roles(timeline["cameras"], roles)
    # calibrations travel only with contracts that use them: they are the widest column
    calibs = (
        select_roles(timeline["calibrations"], roles)
        if contract.requires_calibration
        else pa.nulls(n, timeline.schema.field("calibrations").type)
    )
    recon_ok = recon_rows >= 0
    recon_col = _context_column([contract.recon_offset_s or 0.0], recon_rows[:, None], recon_ok[:, None], timeline, cams)
    recon_flat = recon_col.flatten() if contract.recon_offset_s is not None else pa.nulls(n, CONTEXT_FRAME)
    content = pa.table(
        {
            "context_frames": _context_column(ctx_offsets, ctx_rows, ctx_ok, timeline, cams),
            "recon_frame": recon_flat,
            "calibrations": calibs,
            "history": _points_column(points[:, :nh]),
            "future": _points_column(points[:, nh:]),
        }
    )
    return FrameValidity(reason, valid, detail, content)
