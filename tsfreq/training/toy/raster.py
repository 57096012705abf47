"""Ego-centric BEV rasterisation of a scenario: map polylines and agent boxes, with render-space noise.

The frame is the anchor ego's pose (x forward, y left): x points up the image, y to the
left, the ego sits at column ``size / 2`` and row ``ego_row`` (default three quarters
down, so the image shows more road ahead than behind). A point at ego-frame (x, y) m
falls in the pixel ``(floor(ego_row - x / m_per_px), floor(size / 2 - y / m_per_px))``.

Channels (:data:`CHANNELS`): lane centres and lane lines; road edges and the outlines of
crosswalks, speed bumps and driveways; every valid agent's oriented box at the rendered
step (the ego included, so a frame rendered before the anchor shows the ego behind its
current position).

Render-space noise (:class:`RenderNoise`) corrupts only the image, never trajectories or
labels: ``background`` is the std of Gaussian noise added to every pixel, ``jitter_m`` and
``jitter_rad`` the std of one global shift and rotation of the whole rendered world per
image (rasterisation jitter). :meth:`RenderNoise.at_level` scales all three by one user
level.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tsfreq.training.toy.scenario import Scenario

CHANNELS = ("lanes", "edges", "agents")
_LINE_KINDS = {"lane": 0, "road_line": 0, "road_edge": 1, "crosswalk": 1, "speed_bump": 1, "driveway": 1}


@dataclass(frozen=True)
class RasterSpec:
    size: int = 64
    m_per_px: float = 1.0
    ego_row: float = 48.0

    @property
    def radius_m(self) -> float:
        """Distance from the ego beyond which nothing can be in the image."""
        far = max(self.ego_row, self.size - self.ego_row, self.size / 2)
        return float(np.hypot(far, self.size / 2) * self.m_per_px + 5.0)


@dataclass(frozen=True)
class RenderNoise:
    background: float = 0.0  # std of additive per-pixel Gaussian noise (pixel values are 0..1)
    jitter_m: float = 0.0  # std of a global shift of the rendered world, metres (each axis)
    jitter_rad: float = 0.0  # std of a global rotation, radians

    @classmethod
    def at_level(cls, level: float) -> RenderNoise:
        """One knob: level 1 is background std 0.5, jitter 1 m and 0.05 rad (about 3 degrees)."""
        if level < 0:
            raise ValueError(f"noise level must be >= 0, got {level}")
        return cls(0.5 * level, 1.0 * level, 0.05 * level)


class MapSegments:
    """A scenario's map as line segments per channel, prepared once for many renders."""

    def __init__(self, scenario: Scenario) -> None:
        starts: list[list[np.ndarray]] = [[] for _ in CHANNELS]
        ends: list[list[np.ndarray]] = [[] for _ in CHANNELS]
        for feature in scenario.map_features:
            channel = _LINE_KINDS.get(feature.kind)
            pts = feature.points[:, :2]
            if channel is None or len(pts) == 0:
                continue
            if feature.kind in ("crosswalk", "speed_bump", "driveway") and len(pts) > 2:
                pts = np.concatenate([pts, pts[:1]])  # close the polygon
            if len(pts) == 1:
                pts = np.concatenate([pts, pts])
            starts[channel].append(pts[:-1])
            ends[channel].append(pts[1:])
        self.starts = [np.concatenate(s) if s else np.zeros((0, 2)) for s in starts]
        self.ends = [np.concatenate(e) if e else np.zeros((0, 2)) for e in ends]
        self.mids = [(a + b) / 2 for a, b in zip(self.starts, self.ends, strict=True)]
        self.half = [np.linalg.norm(b - a, axis=1) / 2 for a, b in zip(self.starts, self.ends, strict=True)]
        # every track's states stacked, for vectorised selection per rendered step
        steps = max((len(t.valid) for t in scenario.tracks), default=0)
        self.states = np.zeros((len(scenario.tracks), steps, 9))
        self.valid = np.zeros((len(scenario.tracks), steps), dtype=bool)
        for i, track in enumerate(scenario.tracks):
            self.states[i, :len(track.valid)] = track.states[:, :9]
            self.valid[i, :len(track.valid)] = track.valid


def _to_pixels(xy_ego: np.ndarray, spec: RasterSpec) -> np.ndarray:
    """Ego-frame metres [N, 2] -> continuous (row, col) [N, 2]."""
    return np.stack([spec.ego_row - xy_ego[:, 0] / spec.m_per_px, spec.size / 2 - xy_ego[:, 1] / spec.m_per_px], 1)


def _world_to_ego(xy: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    x0, y0, h = pose
    c, s = np.cos(h), np.sin(h)
    d = xy - np.array([x0, y0])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1)


def _segment_distance(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Distance from ``p`` to each segment a[i]-b[i] (a long segment can cross the image with both ends outside)."""
    d = b - a
    t = np.clip(((p - a) * d).sum(1) / np.maximum((d * d).sum(1), 1e-12), 0.0, 1.0)
    return np.asarray(np.linalg.norm(a + t[:, None] * d - p, axis=1))


def _draw_segments(image: np.ndarray, a: np.ndarray, b: np.ndarray, spec: RasterSpec) -> None:
    """Set every pixel a segment passes through (samples every half pixel along it)."""
    if len(a) == 0:
        return
    pa, pb = _to_pixels(a, spec), _to_pixels(b, spec)
    n = np.ceil(np.linalg.norm(pb - pa, axis=1) * 2).astype(np.int64) + 1
    n = np.minimum(n, 4 * spec.size)
    seg = np.repeat(np.arange(len(n)), n)
    first = np.repeat(np.cumsum(n) - n, n)
    frac = (np.arange(int(n.sum())) - first) / np.maximum(np.repeat(n, n) - 1, 1)
    pts = pa[seg] + (pb[seg] - pa[seg]) * frac[:, None]
    rc = np.floor(pts).astype(np.int64)
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < spec.size) & (rc[:, 1] >= 0) & (rc[:, 1] < spec.size)
    image[rc[inside, 0], rc[inside, 1]] = 1.0


def _draw_boxes(image: np.ndarray, centres: np.ndarray, headings: np.ndarray, sizes: np.ndarray,
                spec: RasterSpec) -> None:
    """Fill each oriented box (ego-frame centre, heading, (length, width)) and its centre pixel.

    Each box is tested only on the pixel window around its centre that can hold it."""
    if len(centres) == 0:
        return
    reach = int(np.ceil(float(np.hypot(sizes[:, 0], sizes[:, 1]).max()) / 2 / spec.m_per_px)) + 1
    offsets = np.arange(-reach, reach + 1)
    centre_rc = np.floor(_to_pixels(centres, spec)).astype(np.int64)  # [K, 2]
    rows = centre_rc[:, 0, None, None] + offsets[None, :, None]  # [K, W, 1]
    cols = centre_rc[:, 1, None, None] + offsets[None, None, :]  # [K, 1, W]
    px = (spec.ego_row - (rows + 0.5)) * spec.m_per_px  # ego x of each window pixel's centre
    py = (spec.size / 2 - (cols + 0.5)) * spec.m_per_px
    c, s = np.cos(headings)[:, None, None], np.sin(headings)[:, None, None]
    dx, dy = px - centres[:, 0, None, None], py - centres[:, 1, None, None]  # [K, W, W]
    u, v = c * dx + s * dy, -s * dx + c * dy
    inside_box = (np.abs(u) <= sizes[:, 0, None, None] / 2) & (np.abs(v) <= sizes[:, 1, None, None] / 2)
    rr, cc = np.broadcast_to(rows, inside_box.shape), np.broadcast_to(cols, inside_box.shape)
    keep = inside_box & (rr >= 0) & (rr < spec.size) & (cc >= 0) & (cc < spec.size)
    image[rr[keep], cc[keep]] = 1.0
    rc = np.floor(_to_pixels(centres, spec)).astype(np.int64)
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < spec.size) & (rc[:, 1] >= 0) & (rc[:, 1] < spec.size)
    image[rc[inside, 0], rc[inside, 1]] = 1.0


def rasterise(scenario: Scenario, segments: MapSegments, step: int, pose: tuple[float, float, float],
              spec: RasterSpec = RasterSpec(), noise: RenderNoise = RenderNoise(),
              rng: np.random.Generator | None = None) -> np.ndarray:
    """[len(CHANNELS), size, size] float32 BEV of ``step`` in the ego frame ``pose`` = (x, y, heading).

    With noise, ``rng`` draws the jitter and the background (pass a generator seeded per
    image so the same image is rendered the same way wherever it is used).
    """
    x0, y0, h0 = pose
    if noise.jitter_m > 0 or noise.jitter_rad > 0:
        if rng is None:
            raise ValueError("rasterise: noise needs an rng")
        shift = rng.normal(0.0, noise.jitter_m, 2) if noise.jitter_m > 0 else np.zeros(2)
        turn = float(rng.normal(0.0, noise.jitter_rad)) if noise.jitter_rad > 0 else 0.0
        # the world as seen from a slightly wrong pose: everything moves together
        x0, y0, h0 = x0 + float(shift[0]), y0 + float(shift[1]), h0 + turn
    render_pose = (x0, y0, h0)
    image = np.zeros((len(CHANNELS), spec.size, spec.size), dtype=np.float32)
    radius = spec.radius_m
    centre = np.array([x0, y0])
    for channel in range(len(CHANNELS) - 1):
        a, b = segments.starts[channel], segments.ends[channel]
        if len(a) == 0:
            continue
        near = np.linalg.norm(segments.mids[channel] - centre, axis=1) < radius + segments.half[channel]
        _draw_segments(image[channel], _world_to_ego(a[near], render_pose), _world_to_ego(b[near], render_pose), spec)
    if step < segments.valid.shape[1]:
        states = segments.states[:, step]
        keep = segments.valid[:, step] & (np.hypot(states[:, 0] - x0, states[:, 1] - y0) <= radius)
        if keep.any():
            chosen = states[keep]
            _draw_boxes(image[len(CHANNELS) - 1], _world_to_ego(chosen[:, :2], render_pose), chosen[:, 6] - h0,
                        chosen[:, 3:5], spec)
    if noise.background > 0:
        if rng is None:
            raise ValueError("rasterise: noise needs an rng")
        image += rng.normal(0.0, noise.background, image.shape).astype(np.float32)
    return image
