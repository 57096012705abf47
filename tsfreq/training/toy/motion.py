"""Motion statistics of Waymo Motion scenarios: what the synthetic scenarios are compared with.

Owns: :func:`motion_statistics` and :func:`statistics_table`. Per scenario it counts
agents, vehicles, pedestrians, cyclists, *moving* vehicles (valid for at least 2 s and
displaced at least 5 m between their first and last valid state) and lane polylines;
over the moving vehicles' valid states it gives percentiles of speed (from the recorded
velocity), longitudinal acceleration and yaw rate (differences over 0.5 s), path
curvature (yaw rate / speed where the speed exceeds 2 m/s) and the change of
acceleration over 1 s (how far constant acceleration is from the truth); the share of
moving-vehicle states that stand (speed below 0.5 m/s) and the share of moving vehicles
that turn (net heading change above 0.5 rad).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from tsfreq.training.toy.scenario import Scenario

VEHICLE, PEDESTRIAN, CYCLIST = 1, 2, 3
MOVING_MIN_DISPLACEMENT_M = 5.0
_LAG = 5  # native steps (0.5 s) for the finite differences

ROWS: tuple[tuple[str, str, tuple[str, ...], int], ...] = (
    ("scenarios", "", ("scenarios",), 0),
    ("agents per scenario", "", ("agents",), 1),
    ("vehicles / moving vehicles / pedestrians / cyclists", "", ("vehicles", "moving_vehicles", "pedestrians",
                                                                 "cyclists"), 1),
    ("lane polylines per scenario", "", ("lanes",), 1),
    ("speed p10 / p50 / p90", "m/s", ("speed_p10", "speed_p50", "speed_p90"), 2),
    ("longitudinal acceleration p10 / p50 / p90", "m/s²", ("accel_p10", "accel_p50", "accel_p90"), 2),
    ("yaw rate p50 / p90", "rad/s", ("yaw_rate_p50", "yaw_rate_p90"), 3),
    ("curvature p50 / p90 (speed > 2 m/s)", "1/m", ("curvature_p50", "curvature_p90"), 3),
    ("absolute acceleration change over 1 s p50 / p90", "m/s²", ("accel_change_p50", "accel_change_p90"), 2),
    ("standing share of moving-vehicle states", "", ("standing_share",), 3),
    ("turning share of moving vehicles", "", ("turning_share",), 3),
)


def _percentiles(values: list[np.ndarray], name: str, out: dict[str, float], qs: tuple[int, ...] = (10, 50, 90)
                 ) -> None:
    data = np.concatenate(values) if values else np.zeros(0)
    for q in qs:
        out[f"{name}_p{q}"] = float(np.percentile(data, q)) if len(data) else float("nan")


def motion_statistics(scenarios: Iterable[Scenario]) -> dict[str, float]:
    """Agent counts (means per scenario) and percentiles of the moving vehicles' kinematics."""
    agents, vehicles, moving, walkers, cyclists, lanes = [], [], [], [], [], []
    speed: list[np.ndarray] = []
    accel: list[np.ndarray] = []
    accel_change: list[np.ndarray] = []
    yaw_rate: list[np.ndarray] = []
    curvature: list[np.ndarray] = []
    standing = states_total = turning = 0
    for scenario in scenarios:
        t = scenario.timestamps
        agents.append(len(scenario.tracks))
        cars = [tr for tr in scenario.tracks if tr.object_type == VEHICLE]
        vehicles.append(len(cars))
        walkers.append(sum(tr.object_type == PEDESTRIAN for tr in scenario.tracks))
        cyclists.append(sum(tr.object_type == CYCLIST for tr in scenario.tracks))
        lanes.append(sum(f.kind == "lane" for f in scenario.map_features))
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
            a = (v[_LAG:] - v[:-_LAG]) / dt
            speed.append(v)
            accel.append(a)
            accel_change.append(np.abs(a[2 * _LAG:] - a[:-2 * _LAG]))
            yaw_rate.append(np.abs(w))
            fast = v[_LAG:] > 2.0
            curvature.append(np.abs(w[fast] / v[_LAG:][fast]))
            standing += int((v < 0.5).sum())
            states_total += len(v)
            turning += int(abs(heading[-1] - heading[0]) > 0.5)
        moving.append(count)
    out = {"scenarios": float(len(agents)), "agents": float(np.mean(agents)), "vehicles": float(np.mean(vehicles)),
           "moving_vehicles": float(np.mean(moving)), "pedestrians": float(np.mean(walkers)),
           "cyclists": float(np.mean(cyclists)), "lanes": float(np.mean(lanes))}
    _percentiles(speed, "speed", out)
    _percentiles(accel, "accel", out)
    _percentiles(yaw_rate, "yaw_rate", out)
    _percentiles(curvature, "curvature", out)
    _percentiles(accel_change, "accel_change", out)
    out["standing_share"] = standing / states_total if states_total else float("nan")
    out["turning_share"] = turning / max(sum(moving), 1) if sum(moving) else float("nan")
    return out


def statistics_table(columns: dict[str, dict[str, float]]) -> str:
    """A Markdown table of :func:`motion_statistics` results, one column per label (deterministic text)."""
    labels = list(columns)
    lines = ["| statistic | " + " | ".join(labels) + " |", "|---|" + "---:|" * len(labels)]
    for name, unit, keys, digits in ROWS:
        cells = []
        for label in labels:
            values = [columns[label].get(k, float("nan")) for k in keys]
            cells.append(" / ".join("–" if math.isnan(v) else f"{v:.{digits}f}" for v in values))
        lines.append(f"| {name}{f' ({unit})' if unit else ''} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
