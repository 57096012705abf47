"""Synthetic Waymo Motion scenarios in the native format: varied maps, turns, stops and interacting traffic.

Each scenario draws one of three map kinds (:data:`MAP_KINDS`):

- ``road``: a winding two-way road (1-2 lanes per direction) built by integrating a
  piecewise-constant curvature profile; some vehicles change lanes;
- ``cross`` / ``tee``: a four-arm or three-arm junction (arms at perturbed right angles,
  1-2 lanes per direction) with turn connectors (left from the inner lane, right from the
  outer one, straight from every lane), road edges with rounded corners, and a control
  drawn per scenario: an all-way stop, a two-way stop (the minor arms) or none. A
  stop-controlled approach carries a crosswalk polygon just before its stop line, so the
  stop is visible in the BEV.

Moving vehicles and cyclists follow a route (a lane, or entry lane -> connector -> exit
lane) with the intelligent driver model (IDM): each has its own desired speed (which
may change once during the scenario), maximum acceleration, comfortable braking and time
headway; it slows for curvature ahead (lateral acceleration at most 2-3 m/s^2), follows
the nearest vehicle ahead on its path (any agent within 1.6 m of its route ahead and
heading the same way), stops at a stop line for 1-4 s at least and enters the junction
only when no other vehicle is inside it. Vehicles enter at the arms' ends during the
scenario and leave at the far ends (their tracks are valid only while on the map).
Parked vehicles stand along kerbs; pedestrians walk along the sidewalks. Track 0 is the
SDC. Steps are ~10 Hz with a small timestamp jitter, like the real data (91 steps, step
10 current). Everything is a pure function of the seed.

:func:`tsfreq.training.toy.motion.statistics_table` compares these scenarios with real
ones (docs/study.md shows the table for the bundled real scenario).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tsfreq.training.toy.scenario import STATE_COLUMNS, MapFeature, Scenario, Track, write_scenarios

STEPS = 91
CURRENT = 10
DT = 0.1
LANE_WIDTH = 3.7
ROAD_LENGTH = 700.0
ARM_LENGTH = 160.0
VEHICLE, PEDESTRIAN, CYCLIST = 1, 2, 3
MAP_KINDS = ("road", "cross", "tee")
MAP_WEIGHTS = (0.3, 0.4, 0.3)
GENERATOR_VERSION = 3
"""Bumped whenever the scenarios a seed gives change (the toy's cache file names carry it)."""

MOVING_VEHICLES = 29  # the default count of other moving vehicles besides the SDC (drawn around it per scenario)
PARKED_VEHICLES = 30
PEDESTRIANS = 10
CYCLISTS = 3


def _wrap(angle: np.ndarray) -> np.ndarray:
    return np.asarray(np.angle(np.exp(1j * angle)))


def _resample(points: np.ndarray, step: float = 1.0) -> np.ndarray:
    """A polyline resampled every ``step`` metres of arc length (first and last points kept)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    points, s = points[keep], np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
    grid = np.concatenate([np.arange(0.0, s[-1], step), [s[-1]]])
    return np.stack([np.interp(grid, s, points[:, 0]), np.interp(grid, s, points[:, 1])], 1)


@dataclass
class Route:
    """A path a vehicle follows: points every metre, their headings and curvatures, and its stop line."""

    points: np.ndarray  # [N, 2]
    stop_s: float | None = None  # arc length of the stop line (None: no stop)
    junction: tuple[float, float] | None = None  # arc-length span inside the junction
    lane_change: float = 0.0  # lateral offset (m, left +) to an adjacent same-direction lane, 0: none

    def __post_init__(self) -> None:
        d = np.gradient(self.points, axis=0)
        self.heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        self.curvature = np.abs(np.gradient(self.heading))  # per metre (points are 1 m apart)
        self.length = float(len(self.points) - 1)
        self.normal = np.stack([-np.sin(self.heading), np.cos(self.heading)], 1)

    def at(self, s: np.ndarray, offset: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        s = np.clip(s, 0.0, self.length)
        idx = np.arange(len(self.points), dtype=np.float64)
        x = np.interp(s, idx, self.points[:, 0]) + offset * np.interp(s, idx, self.normal[:, 0])
        y = np.interp(s, idx, self.points[:, 1]) + offset * np.interp(s, idx, self.normal[:, 1])
        return np.stack([x, y], -1), np.interp(s, idx, self.heading)


@dataclass
class MapLayout:
    kind: str
    routes: list[Route]
    entries: list[int]  # route indices that start at the map's boundary (where new vehicles enter)
    features: list[MapFeature]
    kerbs: list[tuple[np.ndarray, np.ndarray]]  # (kerb polyline [N, 2], outward normal [N, 2]) for parking
    centre: np.ndarray
    junction_radius: float


def _features(lines: list[tuple[str, np.ndarray, int]]) -> list[MapFeature]:
    out = []
    for i, (kind, pts, kind_type) in enumerate(lines):
        xyz = np.concatenate([pts, np.zeros((len(pts), 1))], 1)
        out.append(MapFeature(i + 1, kind, xyz, kind_type))
    return out


def _road_layout(rng: np.random.Generator) -> MapLayout:
    """A winding road with ``lanes`` per direction; every lane is a route over the whole road."""
    lanes = int(rng.integers(1, 3))
    s = np.arange(0.0, ROAD_LENGTH + 1.0, 1.0)
    curvature = np.zeros_like(s)
    at = 0.0
    while at < ROAD_LENGTH:
        span = rng.uniform(40.0, 150.0)
        k = 0.0 if rng.random() < 0.5 else rng.uniform(-1 / 60, 1 / 60)
        curvature[(s >= at) & (s < at + span)] = k
        at += span
    heading = rng.uniform(-np.pi, np.pi) + np.concatenate([[0.0], np.cumsum(curvature[:-1])])
    xy = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], 1), axis=0)
    xy = xy - xy[0] + rng.uniform(-500, 500, size=2)
    normal = np.stack([-np.sin(heading), np.cos(heading)], 1)
    routes, lines = [], []
    for j in range(lanes):
        off = (j + 0.5) * LANE_WIDTH
        forward = xy - normal * off  # right-hand traffic: +s on the right of the centreline
        backward = (xy + normal * off)[::-1]
        change = LANE_WIDTH if lanes == 2 else 0.0
        routes.append(Route(forward, lane_change=change * (1 if j == 1 else -1) if lanes == 2 else 0.0))
        routes.append(Route(backward, lane_change=change * (1 if j == 1 else -1) if lanes == 2 else 0.0))
        lines += [("lane", forward, 2), ("lane", backward, 2)]
    lines.append(("road_line", xy, 7))
    for j in range(1, lanes):
        lines += [("road_line", xy - normal * j * LANE_WIDTH, 1), ("road_line", xy + normal * j * LANE_WIDTH, 1)]
    edge = lanes * LANE_WIDTH
    lines += [("road_edge", xy - normal * edge, 1), ("road_edge", xy + normal * edge, 1)]
    kerbs = [(xy - normal * (edge - 1.1), -normal), (xy + normal * (edge - 1.1), normal)]
    return MapLayout("road", routes, list(range(len(routes))), _features(lines), kerbs, xy[len(xy) // 2],
                     0.0)


def _bezier(p0: np.ndarray, d0: np.ndarray, p3: np.ndarray, d3: np.ndarray) -> np.ndarray:
    reach = 0.45 * float(np.linalg.norm(p3 - p0))
    p1, p2 = p0 + d0 * reach, p3 - d3 * reach
    t = np.linspace(0.0, 1.0, 60)[:, None]
    return np.asarray((1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t ** 2 * p2 + t ** 3 * p3)


def _junction_layout(rng: np.random.Generator, arms: int) -> MapLayout:
    """A junction of ``arms`` straight arms; routes run entry lane -> connector -> exit lane."""
    lanes = int(rng.integers(1, 3))
    centre = rng.uniform(-500, 500, size=2)
    base = rng.uniform(-np.pi, np.pi)
    angles = base + np.arange(4) * np.pi / 2 + rng.uniform(-0.25, 0.25, 4)
    if arms == 3:
        angles = np.delete(angles, int(rng.integers(0, 4)))
    u = np.stack([np.cos(angles), np.sin(angles)], 1)  # outward directions
    n = np.stack([-u[:, 1], u[:, 0]], 1)  # left normals of the outward direction
    half = lanes * LANE_WIDTH
    radius = half + 5.0
    control = str(rng.choice(["all-stop", "two-stop", "none"], p=[0.5, 0.35, 0.15]))
    stops = [control == "all-stop" or (control == "two-stop" and k % 2 == 1) for k in range(arms)]
    lines: list[tuple[str, np.ndarray, int]] = []
    kerbs = []
    inbound, outbound = {}, {}
    for k in range(arms):
        for j in range(lanes):
            off = (j + 0.5) * LANE_WIDTH
            inbound[k, j] = np.stack([centre + u[k] * ARM_LENGTH + n[k] * off, centre + u[k] * radius + n[k] * off])
            outbound[k, j] = np.stack([centre + u[k] * radius - n[k] * off, centre + u[k] * ARM_LENGTH - n[k] * off])
            lines += [("lane", _resample(inbound[k, j], 2.0), 2), ("lane", _resample(outbound[k, j], 2.0), 2)]
        lines.append(("road_line", np.stack([centre + u[k] * radius, centre + u[k] * ARM_LENGTH]), 7))
        for j in range(1, lanes):
            for side in (1, -1):
                lines.append(("road_line", np.stack([centre + u[k] * radius + side * n[k] * j * LANE_WIDTH,
                                                     centre + u[k] * ARM_LENGTH + side * n[k] * j * LANE_WIDTH]), 1))
        for side in (1, -1):
            kerbs.append((np.stack([centre + u[k] * (radius + 25) + side * n[k] * (half - 1.1),
                                    centre + u[k] * ARM_LENGTH + side * n[k] * (half - 1.1)]), side * n[k]))
        if stops[k]:
            a, b = centre + u[k] * (radius + 0.5), centre + u[k] * (radius + 3.5)
            lines.append(("crosswalk", np.stack([a + n[k] * half, b + n[k] * half, b - n[k] * half,
                                                 a - n[k] * half]), 0))
    order = np.argsort(_wrap(angles - base))
    for a_i, b_i in zip(order, np.roll(order, -1), strict=True):  # rounded corners between neighbouring arms
        gap = _wrap(np.array(angles[b_i] - angles[a_i]))
        if gap <= 0:
            gap = gap + 2 * np.pi
        if gap > 2.5:  # the open side of a T-junction: a straight edge across
            p0 = centre + u[a_i] * ARM_LENGTH + n[a_i] * half
            p1 = centre + u[a_i] * radius + n[a_i] * half
            p2 = centre + u[b_i] * radius - n[b_i] * half
            p3 = centre + u[b_i] * ARM_LENGTH - n[b_i] * half
            lines.append(("road_edge", np.stack([p0, p1, p2, p3]), 1))
            continue
        p0 = centre + u[a_i] * radius + n[a_i] * half
        p3 = centre + u[b_i] * radius - n[b_i] * half
        corner = _bezier(p0, -u[a_i], p3, u[b_i])
        edge = np.concatenate([[centre + u[a_i] * ARM_LENGTH + n[a_i] * half], corner,
                               [centre + u[b_i] * ARM_LENGTH - n[b_i] * half]])
        lines.append(("road_edge", edge, 1))
    routes: list[Route] = []
    for k in range(arms):
        for m in range(arms):
            if m == k:
                continue
            turn = float(_wrap(np.array(angles[m] - (angles[k] + np.pi))))
            kind = "straight" if abs(turn) < 0.6 else "left" if turn > 0 else "right"
            for j in range(lanes):
                if (kind == "left" and j != 0) or (kind == "right" and j != lanes - 1):
                    continue
                exit_lane = 0 if kind == "left" else lanes - 1 if kind == "right" else j
                p_in, p_out = inbound[k, j], outbound[m, exit_lane]
                connector = _bezier(p_in[1], -u[k], p_out[0], u[m])
                lines.append(("lane", connector[::3], 2))
                path = _resample(np.concatenate([p_in, connector[1:-1], p_out]))
                entry_len = ARM_LENGTH - radius
                span = (entry_len, len(path) - 1 - (ARM_LENGTH - radius))
                routes.append(Route(path, entry_len - 1.0 if stops[k] else None, span))
    return MapLayout("cross" if arms == 4 else "tee", routes, list(range(len(routes))), _features(lines), kerbs,
                     centre, radius)


@dataclass
class Driver:
    """One IDM agent: its route, parameters and state."""

    route: int
    s: float
    v: float
    v0: float
    a_max: float
    b: float
    headway: float
    length: float
    width: float
    kind: int
    start: int  # the step it enters
    v0_change: tuple[int, float] | None = None  # (step, new desired speed)
    lane_change_at: float | None = None  # time (s) the lane change starts
    stop_wait: float = 1.0  # seconds it stands at a stop line at least
    stop_done: bool = False
    stopped_for: float = 0.0


def _simulate(layout: MapLayout, drivers: list[Driver], lateral_limit: np.ndarray) -> tuple[np.ndarray, ...]:
    """IDM over STEPS steps, all drivers at once: positions [D, T, 2], headings [D, T], validity [D, T]."""
    count = len(drivers)
    routes = layout.routes
    longest = max(len(r.points) for r in routes)
    pts = np.zeros((len(routes), longest + 1, 2))
    nrm = np.zeros_like(pts)
    hdg = np.zeros((len(routes), longest + 1))
    curv = np.zeros_like(hdg)
    for k, r in enumerate(routes):  # padded with the last point
        n = len(r.points)
        pts[k, :n], pts[k, n:] = r.points, r.points[-1]
        nrm[k, :n], nrm[k, n:] = r.normal, r.normal[-1]
        hdg[k, :n], hdg[k, n:] = r.heading, r.heading[-1]
        curv[k, :n] = r.curvature
    route = np.array([d.route for d in drivers])
    length = np.array([routes[d.route].length for d in drivers])
    stop_s = np.array([_or(routes[d.route].stop_s, np.inf) for d in drivers])
    j_lo = np.array([routes[d.route].junction[0] if routes[d.route].junction else np.inf  # type: ignore[index]
                     for d in drivers])
    j_hi = np.array([routes[d.route].junction[1] if routes[d.route].junction else -np.inf  # type: ignore[index]
                     for d in drivers])
    change = np.array([routes[d.route].lane_change if d.lane_change_at is not None else 0.0 for d in drivers])
    change_at = np.array([_or(d.lane_change_at, 0.0) for d in drivers])
    s = np.array([d.s for d in drivers], dtype=np.float64)
    v = np.array([d.v for d in drivers], dtype=np.float64)
    v0 = np.array([d.v0 for d in drivers], dtype=np.float64)
    a_max = np.array([d.a_max for d in drivers])
    brake = np.array([d.b for d in drivers])
    headway = np.array([d.headway for d in drivers])
    size = np.array([d.length for d in drivers])
    start = np.array([d.start for d in drivers])
    wait = np.array([d.stop_wait for d in drivers])
    stopped_for = np.zeros(count)
    stop_done = ~np.isfinite(stop_s)
    gone = np.zeros(count, dtype=bool)
    xy = np.zeros((count, STEPS, 2))
    heading = np.zeros((count, STEPS))
    valid = np.zeros((count, STEPS), dtype=bool)
    ahead = np.arange(4.0, 62.0, 2.0)
    look = np.arange(0.0, 30.0, 2.0)

    def sample(at: np.ndarray, table: np.ndarray) -> np.ndarray:
        """``table[route]`` at arc lengths ``at`` [D, ...] (linear between the 1 m points)."""
        at = np.clip(at, 0.0, longest - 1.0)
        i = np.floor(at).astype(np.int64)
        f = at - i
        r = route.reshape((-1,) + (1,) * (at.ndim - 1))
        lo, hi = table[r, i], table[r, i + 1]
        if table.ndim == 3:
            f = f[..., None]
        return np.asarray(lo + (hi - lo) * f)

    def offset(t: float) -> np.ndarray:
        return np.asarray(change / (1.0 + np.exp(-(t - change_at - 2.5) * 1.6)))

    changes: dict[int, list[int]] = {}
    for i, d in enumerate(drivers):
        if d.v0_change is not None:
            changes.setdefault(d.v0_change[0], []).append(i)
    for step in range(STEPS):
        t = step * DT
        active = (step >= start) & ~gone
        for i in changes.get(step, []):
            v0[i] = drivers[i].v0_change[1]  # type: ignore[index]
        off = offset(t)
        lateral_rate = (offset(t + 0.05) - offset(t - 0.05)) / 0.1
        pos = sample(s, pts) + off[:, None] * sample(s, nrm)
        head = sample(s, hdg) + np.arctan2(lateral_rate, np.maximum(v, 0.5))
        xy[active, step], heading[active, step], valid[active, step] = pos[active], head[active], True
        in_junction = active & (s >= j_lo - 1.0) & (s <= j_hi)
        # desired speed: the slowest the curvature ahead allows
        bend = sample(s[:, None] + look[None, :], curv).max(axis=1)
        v_des = np.maximum(np.minimum(v0, np.sqrt(lateral_limit / np.maximum(bend, 1e-4))), 1.0)
        # the nearest agent ahead on the path, heading the same way
        path = sample(s[:, None] + ahead[None, :], pts)  # [D, A, 2]
        diff = path[:, :, None, :] - pos[None, None, :, :]
        near = diff[..., 0] ** 2 + diff[..., 1] ** 2 < 1.6 ** 2  # [D, A, D]
        same_way = np.abs(_wrap(head[None, :] - head[:, None])) < 0.8
        np.fill_diagonal(same_way, False)
        hit = near & (same_way & active[None, :])[:, None, :]
        any_at = hit.any(axis=2)  # [D, A]
        has = any_at.any(axis=1)
        first = np.argmax(any_at, axis=1)
        leader = np.argmax(hit[np.arange(count), first], axis=1)
        gap = np.where(has, ahead[first] - 0.5 * (size + size[leader]), np.inf)
        v_lead = np.where(has, v[leader], 0.0)
        # stop lines: stand for the driver's wait, then go once the junction is empty
        to_line = stop_s - s
        waiting = active & ~stop_done & (to_line > -0.5)
        standing = waiting & (v < 0.3) & (to_line < 4.0)
        stopped_for = np.where(standing, stopped_for + DT, stopped_for)
        others_inside = in_junction.sum() - in_junction
        stop_done = stop_done | (standing & (stopped_for >= wait) & (others_inside == 0))
        line_first = waiting & ~stop_done & (to_line < gap)
        gap = np.where(line_first, np.maximum(to_line, 0.1), gap)
        v_lead = np.where(line_first, 0.0, v_lead)
        dv = v - v_lead
        s_star = np.maximum(2.0 + v * headway + v * dv / (2 * np.sqrt(a_max * brake)), 0.0)
        accel = a_max * (1 - (v / v_des) ** 4 - (s_star / np.maximum(gap, 0.1)) ** 2)
        accel = np.clip(accel, -8.0, a_max)
        v_new = np.maximum(v + accel * DT, 0.0)
        s = np.where(active, s + 0.5 * (v + v_new) * DT, s)
        v = np.where(active, v_new, v)
        gone = gone | (active & (s >= length))
    return xy, heading, valid


def _or(value: float | None, default: float) -> float:
    return default if value is None else value


def _track(track_id: int, kind: int, xy: np.ndarray, heading: np.ndarray, t: np.ndarray,
           size: tuple[float, ...], valid: np.ndarray) -> Track:
    states = np.zeros((len(t), len(STATE_COLUMNS)))
    states[:, 0:2] = xy
    states[:, 3:6] = size
    states[:, 6] = _wrap(heading)
    if valid.sum() >= 2:
        idx = np.flatnonzero(valid)
        states[idx, 7:9] = np.gradient(xy[idx], t[idx], axis=0)
    states[~valid] = 0.0
    return Track(track_id, kind, states, valid.copy())


def _place(rng: np.random.Generator, layout: MapLayout, taken: dict[int, list[float]], route: int,
           lo: float, hi: float) -> float | None:
    """An arc length on ``route`` in [lo, hi] at least 12 m from the vehicles already placed on it."""
    for _ in range(8):
        s = rng.uniform(lo, min(hi, layout.routes[route].length - 5.0))
        if all(abs(s - o) > 12.0 for o in taken.setdefault(route, [])):
            taken[route].append(s)
            return s
    return None


def generate_scenario(seed: int, agents: int = MOVING_VEHICLES, parked: int = PARKED_VEHICLES,
                      pedestrians: int = PEDESTRIANS, cyclists: int = CYCLISTS, kind: str | None = None) -> Scenario:
    """One synthetic scenario: a map (``kind`` or drawn), the SDC (track 0), about ``agents`` other moving
    vehicles (the count is drawn per scenario, between half and the full number), ``parked`` parked vehicles
    at most, ``cyclists`` and ``pedestrians``."""
    rng = np.random.default_rng([seed, 20261222])
    kind = kind or str(rng.choice(MAP_KINDS, p=MAP_WEIGHTS))
    if kind not in MAP_KINDS:
        raise ValueError(f"map kind {kind!r} is not one of {', '.join(MAP_KINDS)}")
    layout = _road_layout(rng) if kind == "road" else _junction_layout(rng, 4 if kind == "cross" else 3)
    t = np.arange(STEPS) * DT + rng.normal(0.0, 3e-4, STEPS)
    t[0] = 0.0
    t = np.maximum.accumulate(t)
    drivers: list[Driver] = []
    taken: dict[int, list[float]] = {}
    road = kind == "road"

    def driver(route: int, s: float, kind_: int, start: int, sdc: bool = False) -> Driver:
        cyclist = kind_ == CYCLIST
        v0 = rng.uniform(3.0, 6.5) if cyclist else rng.uniform(10.0, 20.0) if road else rng.uniform(8.0, 16.0)
        change = (int(rng.integers(15, 75)), v0 * rng.uniform(0.4, 1.3)) if rng.random() < 0.3 else None
        lane_change = float(rng.uniform(0.5, 5.0)) if road and layout.routes[route].lane_change and \
            rng.random() < 0.25 else None
        length, width = (1.8, 0.7) if cyclist else (4.8, 2.1) if sdc else (rng.uniform(4.0, 5.5), rng.uniform(1.8, 2.2))
        return Driver(route, s, v0 * rng.uniform(0.6, 1.05), v0, rng.uniform(1.0, 2.2), rng.uniform(1.5, 3.0),
                      rng.uniform(1.0, 2.0), length, width, kind_, start, change, lane_change,
                      float(rng.uniform(1.0, 4.0)))

    routes = len(layout.routes)
    sdc_route = int(rng.integers(0, routes))
    span = layout.routes[sdc_route].junction
    entry_len = span[0] if span is not None else 300.0
    sdc_s = _place(rng, layout, taken, sdc_route, max(entry_len - 110.0, 5.0), max(entry_len - 20.0, 10.0))
    drivers.append(driver(sdc_route, sdc_s if sdc_s is not None else 10.0, VEHICLE, 0, sdc=True))
    n_moving = int(rng.integers(max(agents // 2, 0), agents + 1))
    kinds = [VEHICLE] * n_moving + [CYCLIST] * cyclists
    for kind_ in kinds:
        route = int(rng.integers(0, routes))
        span = layout.routes[route].junction
        if rng.random() < 0.7:  # on the map from the start (on a junction map, often queued near it)
            near = span is not None and rng.random() < 0.5
            lo, hi = (span[0] - 60.0, span[0] - 2.0) if near and span is not None else (0.0, layout.routes[route].length)
            s = _place(rng, layout, taken, route, lo, hi)
            if s is None:
                continue
            drivers.append(driver(route, s, kind_, 0))
        else:  # enters at the route's start later on
            drivers.append(driver(route, 0.0, kind_, int(rng.integers(1, STEPS - 20))))
    lateral = rng.uniform(2.0, 3.0, len(drivers))
    xy, heading, valid = _simulate(layout, drivers, lateral)
    tracks = [_track(1000 + i, d.kind, xy[i], heading[i], t, (d.length, d.width, 1.6), valid[i])
              for i, d in enumerate(drivers)]
    tracks[0].states[:, 5] = 1.7
    for i in range(parked if layout.kerbs else 0):
        kerb, normal = layout.kerbs[int(rng.integers(0, len(layout.kerbs)))]
        dense = _resample(kerb)
        at = int(rng.integers(0, len(dense)))
        d = np.gradient(dense, axis=0)[at]
        h = math.atan2(d[1], d[0]) + (0.0 if rng.random() < 0.5 else math.pi)
        pos = np.broadcast_to(dense[at] + normal[0] * 0.0, (STEPS, 2))
        tracks.append(_track(1500 + i, VEHICLE, pos, np.full(STEPS, h), t,
                             (rng.uniform(4.0, 5.5), rng.uniform(1.8, 2.2), 1.6), np.ones(STEPS, dtype=bool)))
    for j in range(pedestrians if layout.kerbs else 0):
        kerb, normal = layout.kerbs[int(rng.integers(0, len(layout.kerbs)))]
        dense = _resample(kerb)
        walk = dense + normal[0] * 2.6
        speed = rng.uniform(0.8, 1.6) * (1 if rng.random() < 0.5 else -1)
        s = rng.uniform(0, len(walk) - 1) + speed * (t - t[0])
        idx = np.arange(len(walk), dtype=np.float64)
        pos = np.stack([np.interp(s, idx, walk[:, 0]), np.interp(s, idx, walk[:, 1])], 1)
        d = walk[-1] - walk[0]
        h = math.atan2(d[1], d[0]) + (0.0 if speed > 0 else math.pi)
        tracks.append(_track(2000 + j, PEDESTRIAN, pos, np.full(STEPS, h), t, (0.8, 0.8, 1.8),
                             (s >= 0) & (s <= len(walk) - 1)))
    return Scenario(f"synthetic-{seed:05d}", t, tracks, layout.features, 0, CURRENT)


def generate_shard(path: Path, count: int, seed: int = 0, agents: int = MOVING_VEHICLES,
                   parked: int = PARKED_VEHICLES) -> Path:
    """Write ``count`` synthetic scenarios (seeds ``seed .. seed + count - 1``) as one TFRecord shard."""
    return write_scenarios(Path(path), [generate_scenario(seed + i, agents, parked) for i in range(count)])
