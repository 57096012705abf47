"""Synthetic Waymo Motion scenarios in the native format, for tests and the default toy study.

Each scenario is a gently winding two-way road (2 lanes per direction) built by
integrating a piecewise-constant curvature profile, with its lane centres, lane lines and
road edges as polylines. Moving vehicles follow a lane with a piecewise-constant
acceleration (speeds kept in [0, 20] m/s) and a few change lanes over several seconds;
parked vehicles stand along the kerbs; pedestrians walk along the road edges. Track 0 is
the SDC. Steps are ~10 Hz with a small timestamp jitter, like the real data (91 steps,
step 10 current). Everything is a pure function of the seed.

The defaults are matched to the bundled real Waymo Motion scenario
(``motion_data_one_scenario.tfrecord``; :func:`tsfreq.training.toy.motion.motion_statistics`
measures both, docs/study.md lists the numbers): 83 agents (70 vehicles of which 30 move
at least 5 m, 10 pedestrians, 3 cyclists), moving-vehicle speed median ~11 m/s and
90th percentile ~17 m/s, longitudinal acceleration mostly within [-1.7, 1.0] m/s^2,
curvature 90th percentile ~0.01 1/m.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tsfreq.training.toy.scenario import STATE_COLUMNS, MapFeature, Scenario, Track, write_scenarios

STEPS = 91
CURRENT = 10
LANE_WIDTH = 3.7
ROAD_LENGTH = 700.0
VEHICLE, PEDESTRIAN, CYCLIST = 1, 2, 3
LANE_OFFSETS = (-0.5 * LANE_WIDTH, -1.5 * LANE_WIDTH, 0.5 * LANE_WIDTH, 1.5 * LANE_WIDTH)  # right side drives +s


class Road:
    """A reference centreline sampled every metre: points, tangent headings, left normals."""

    def __init__(self, rng: np.random.Generator, length: float = ROAD_LENGTH) -> None:
        s = np.arange(0.0, length + 1.0, 1.0)
        curvature = np.zeros_like(s)
        at = 0.0
        while at < length:
            span = rng.uniform(40.0, 150.0)
            k = 0.0 if rng.random() < 0.6 else rng.uniform(-1 / 80, 1 / 80)
            curvature[(s >= at) & (s < at + span)] = k
            at += span
        heading = rng.uniform(-np.pi, np.pi) + np.concatenate([[0.0], np.cumsum(curvature[:-1])])
        xy = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], 1), axis=0)
        xy = xy - xy[0] + rng.uniform(-500, 500, size=2)
        self.s, self.xy, self.heading = s, xy, heading
        self.normal = np.stack([-np.sin(heading), np.cos(heading)], 1)

    def at(self, s: np.ndarray, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions [N, 2] and tangent headings [N] at arc lengths ``s`` and lateral ``offset`` (left +)."""
        x = np.interp(s, self.s, self.xy[:, 0]) + offset * np.interp(s, self.s, self.normal[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1]) + offset * np.interp(s, self.s, self.normal[:, 1])
        h = np.interp(s, self.s, np.unwrap(self.heading))
        return np.stack([x, y], 1), h

    def polyline(self, offset: float, reverse: bool = False) -> np.ndarray:
        xy, _ = self.at(self.s, np.full_like(self.s, offset))
        pts = np.concatenate([xy, np.zeros((len(xy), 1))], 1)
        return pts[::-1] if reverse else pts


def _speed_profile(rng: np.random.Generator, t: np.ndarray, v0: float) -> np.ndarray:
    accel = np.zeros_like(t)
    at = 0.0
    while at < t[-1] + 1e-9:
        span = rng.uniform(1.0, 4.0)
        accel[(t >= at) & (t < at + span)] = 0.0 if rng.random() < 0.3 else rng.uniform(-2.2, 1.5)
        at += span
    v = np.empty_like(t)
    v[0] = v0
    for i in range(1, len(t)):
        v[i] = np.clip(v[i - 1] + accel[i - 1] * (t[i] - t[i - 1]), 0.0, 20.0)
    return v


def _track(track_id: int, kind: int, xy: np.ndarray, heading: np.ndarray, t: np.ndarray, size: tuple[float, ...],
           valid: np.ndarray) -> Track:
    states = np.zeros((len(t), len(STATE_COLUMNS)))
    states[:, 0:2] = xy
    states[:, 3:6] = size
    states[:, 6] = np.angle(np.exp(1j * heading))
    vel = np.gradient(xy, t, axis=0)
    states[:, 7:9] = vel
    states[~valid] = 0.0
    return Track(track_id, kind, states, valid.copy())


def _vehicle(rng: np.random.Generator, road: Road, t: np.ndarray, lane: int, s0: float, v0: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    v = _speed_profile(rng, t, v0)
    forward = LANE_OFFSETS[lane] < 0
    travelled = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    s = s0 + travelled if forward else s0 - travelled
    offset = np.full_like(t, LANE_OFFSETS[lane])
    if rng.random() < 0.15:  # a lane change to the other lane of the same direction
        other = {0: 1, 1: 0, 2: 3, 3: 2}[lane]
        start = rng.uniform(0.5, t[-1] - 6.0)
        w = 1.0 / (1.0 + np.exp(-(t - start - 3.0) * 1.2))
        offset = (1 - w) * LANE_OFFSETS[lane] + w * LANE_OFFSETS[other]
    xy, h = road.at(s, offset)
    if not forward:
        h = h + np.pi
    lateral_rate = np.gradient(offset, t) * (1 if forward else -1)
    h = h + np.arctan2(lateral_rate, np.maximum(v, 0.5))
    valid = (s >= 0) & (s <= road.s[-1])
    return xy, h, valid


MOVING_VEHICLES = 29  # besides the SDC
PARKED_VEHICLES = 40
PEDESTRIANS = 10
CYCLISTS = 3


def generate_scenario(seed: int, agents: int = MOVING_VEHICLES, parked: int = PARKED_VEHICLES,
                      pedestrians: int = PEDESTRIANS, cyclists: int = CYCLISTS) -> Scenario:
    """One synthetic scenario: a road, the SDC (track 0), ``agents`` other moving vehicles, ``parked``
    parked vehicles, ``cyclists`` and ``pedestrians``."""
    rng = np.random.default_rng([seed, 20240917])
    road = Road(rng)
    t = np.arange(STEPS) * 0.1 + rng.normal(0.0, 3e-4, STEPS)
    t[0] = 0.0
    t = np.maximum.accumulate(t)
    tracks = []
    ego_lane = int(rng.integers(0, 2))
    ego_s = rng.uniform(150.0, 250.0)
    xy, h, valid = _vehicle(rng, road, t, ego_lane, ego_s, rng.uniform(5.0, 16.0))
    tracks.append(_track(1000, VEHICLE, xy, h, t, (4.8, 2.1, 1.7), valid))
    kinds = [VEHICLE] * agents + [CYCLIST] * cyclists
    for i, kind in enumerate(kinds):
        lane = int(rng.integers(0, 4))
        s0 = ego_s + rng.uniform(-120.0, 300.0)
        v0 = rng.uniform(2.0, 6.0) if kind == CYCLIST else rng.uniform(5.0, 18.0)
        xy, h, valid = _vehicle(rng, road, t, lane, s0, v0)
        size = (1.8, 0.7, 1.7) if kind == CYCLIST else (rng.uniform(4.0, 5.5), rng.uniform(1.8, 2.2), 1.6)
        tracks.append(_track(1001 + i, kind, xy, h, t, size, valid))
    for i in range(parked):
        side = 1.0 if rng.random() < 0.5 else -1.0
        s = np.full_like(t, ego_s + rng.uniform(-120.0, 300.0))
        xy, h = road.at(s, np.full_like(t, side * (2 * LANE_WIDTH + 1.2)))
        size = (rng.uniform(4.0, 5.5), rng.uniform(1.8, 2.2), 1.6)
        tracks.append(_track(1500 + i, VEHICLE, xy, h + (0 if side < 0 else np.pi), t, size,
                             (s >= 0) & (s <= road.s[-1])))
    for j in range(pedestrians):
        side = 1.0 if rng.random() < 0.5 else -1.0
        s = ego_s + rng.uniform(-60.0, 200.0) + side * 1.4 * t
        xy, h = road.at(s, np.full_like(t, side * (2 * LANE_WIDTH + 1.5)))
        tracks.append(_track(2000 + j, PEDESTRIAN, xy, h + (0 if side > 0 else np.pi), t, (0.8, 0.8, 1.8),
                             (s >= 0) & (s <= road.s[-1])))
    features: list[MapFeature] = []
    for k, offset in enumerate(LANE_OFFSETS):
        features.append(MapFeature(k + 1, "lane", road.polyline(offset, reverse=offset > 0), 2))
    for k, offset in enumerate((-LANE_WIDTH, 0.0, LANE_WIDTH)):
        features.append(MapFeature(10 + k, "road_line", road.polyline(offset), 7 if offset == 0 else 1))
    for k, offset in enumerate((-2 * LANE_WIDTH, 2 * LANE_WIDTH)):
        features.append(MapFeature(20 + k, "road_edge", road.polyline(offset), 1))
    return Scenario(f"synthetic-{seed:05d}", t, tracks, features, 0, CURRENT)


def generate_shard(path: Path, count: int, seed: int = 0, agents: int = MOVING_VEHICLES,
                   parked: int = PARKED_VEHICLES) -> Path:
    """Write ``count`` synthetic scenarios (seeds ``seed .. seed + count - 1``) as one TFRecord shard."""
    return write_scenarios(Path(path), [generate_scenario(seed + i, agents, parked) for i in range(count)])
