"""Planned paths: the scripted command sequences, one command per tick.

The scripted raster scan of the paper is planned as trapezoidal velocity
profiles inside the robot's acceleration limits (at :data:`ACCEL_MARGIN` of
them), so the robot can follow each command exactly as sent and the command a
filter predicts with is the one the wheels get.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tp_common.config import RasterConfig, RobotConfig

#: Fraction of the robot's acceleration limits a planned path uses.
ACCEL_MARGIN = 0.8
#: Rest between the segments of a path (s).
PAUSE_S = 0.2


def trapezoid(distance: float, v_max: float, a_max: float, dt_s: float) -> np.ndarray:
    """Speeds (k,) of a rest-to-rest trapezoidal profile covering ``|distance|``.

    Sampled at the middle of each tick of ``dt_s`` so the sum of ``speed * dt``
    matches the distance to within one tick's worth of acceleration; the sign
    of ``distance`` is carried by the speeds.
    """
    d = abs(distance)
    if d == 0.0:
        return np.zeros(0)
    v_peak = min(v_max, math.sqrt(d * a_max))
    t_acc = v_peak / a_max
    t_total = 2.0 * t_acc + (d - v_peak * t_acc) / v_peak
    k = max(1, math.ceil(t_total / dt_s))
    t = (np.arange(k) + 0.5) * dt_s
    v = np.minimum.reduce([np.full(k, v_peak), a_max * t, a_max * (t_total - t)])
    v = np.clip(v, 0.0, None)
    v *= d / (v.sum() * dt_s)  # exact distance after sampling
    return math.copysign(1.0, distance) * v


@dataclass(frozen=True)
class PlannedPath:
    """A precomputed command sequence, one row (linear, angular) per tick."""

    commands: np.ndarray

    def command(self, tick: int) -> tuple[float, float]:
        if 0 <= tick < len(self.commands):
            row = self.commands[tick]
            return float(row[0]), float(row[1])
        return 0.0, 0.0

    def done(self, tick: int) -> bool:
        return tick >= len(self.commands)

    @property
    def ticks(self) -> int:
        """Length of the path in ticks."""
        return len(self.commands)


def raster_path(raster: RasterConfig, robot: RobotConfig, dt_s: float) -> PlannedPath:
    """The paper's raster scan: ``legs`` legs along +x/-x joined by ``step_m``
    steps along +y, with 90-degree turns in place.

    Speeds are capped by the robot's limits; accelerations stay at
    :data:`ACCEL_MARGIN` of them.
    """
    v = min(raster.linear_mps, robot.max_linear_mps)
    w = min(raster.angular_radps, robot.max_angular_radps)
    a = ACCEL_MARGIN * robot.max_linear_accel_mps2
    alpha = ACCEL_MARGIN * robot.max_angular_accel_radps2
    pause = np.zeros((round(PAUSE_S / dt_s), 2))
    parts: list[np.ndarray] = [pause]

    def straight(distance: float) -> None:
        s = trapezoid(distance, v, a, dt_s)
        parts.append(np.column_stack([s, np.zeros_like(s)]))
        parts.append(pause)

    def turn(angle: float) -> None:
        s = trapezoid(angle, w, alpha, dt_s)
        parts.append(np.column_stack([np.zeros_like(s), s]))
        parts.append(pause)

    for i in range(raster.legs):
        straight(raster.leg_m)
        if i == raster.legs - 1:
            break
        side = 1.0 if i % 2 == 0 else -1.0  # left after an outbound leg, right after a return
        turn(side * math.pi / 2)
        straight(raster.step_m)
        turn(side * math.pi / 2)
    return PlannedPath(np.concatenate(parts))
