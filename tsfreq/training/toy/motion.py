"""Motion statistics of Waymo Motion scenarios: what the synthetic scenarios are matched to.

Owns: :func:`motion_statistics`. Per scenario it counts agents, vehicles and *moving*
vehicles (valid for at least 2 s and displaced at least 5 m between their first and last
valid state); over the moving vehicles' valid states it gives percentiles of speed
(from the recorded velocity), longitudinal acceleration and yaw rate (differences over
0.5 s) and path curvature (yaw rate / speed where the speed exceeds 2 m/s).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from tsfreq.training.toy.scenario import Scenario

VEHICLE = 1
MOVING_MIN_DISPLACEMENT_M = 5.0
_LAG = 5  # native steps (0.5 s) for the finite differences


def _percentiles(values: list[np.ndarray], name: str, out: dict[str, float]) -> None:
    data = np.concatenate(values) if values else np.zeros(0)
    for q in (10, 50, 90):
        out[f"{name}_p{q}"] = float(np.percentile(data, q)) if len(data) else float("nan")


def motion_statistics(scenarios: Iterable[Scenario]) -> dict[str, float]:
    """Agent counts (means per scenario) and percentiles of the moving vehicles' kinematics."""
    agents, vehicles, moving = [], [], []
    speed: list[np.ndarray] = []
    accel: list[np.ndarray] = []
    yaw_rate: list[np.ndarray] = []
    curvature: list[np.ndarray] = []
    for scenario in scenarios:
        t = scenario.timestamps
        agents.append(len(scenario.tracks))
        cars = [tr for tr in scenario.tracks if tr.object_type == VEHICLE]
        vehicles.append(len(cars))
        count = 0
        for track in cars:
            valid = track.valid
            if valid.sum() < 2 * _LAG * 2:
                continue
            states, tt = track.states[valid], t[valid]
            if np.hypot(*(states[-1, :2] - states[0, :2])) < MOVING_MIN_DISPLACEMENT_M:
                continue
            count += 1
            v = np.hypot(states[:, 7], states[:, 8])
            dt = tt[_LAG:] - tt[:-_LAG]
            heading = np.unwrap(states[:, 6])
            w = (heading[_LAG:] - heading[:-_LAG]) / dt
            speed.append(v)
            accel.append((v[_LAG:] - v[:-_LAG]) / dt)
            yaw_rate.append(np.abs(w))
            fast = v[_LAG:] > 2.0
            curvature.append(np.abs(w[fast] / v[_LAG:][fast]))
        moving.append(count)
    out = {"scenarios": float(len(agents)), "agents": float(np.mean(agents)), "vehicles": float(np.mean(vehicles)),
           "moving_vehicles": float(np.mean(moving))}
    _percentiles(speed, "speed", out)
    _percentiles(accel, "accel", out)
    _percentiles(yaw_rate, "yaw_rate", out)
    _percentiles(curvature, "curvature", out)
    return out
