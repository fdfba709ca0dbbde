"""The robot driver's speed and acceleration limits: what the wheels do with a
target speed.

The one model of it: the robot's command gate drives the simulated robot
through it, and the operator predicts with it what the robot applies.
"""

from __future__ import annotations

from tp_common.config import RobotConfig


def _toward(current: float, target: float, max_delta: float) -> float:
    return current + max(-max_delta, min(max_delta, target - current))


class DriveLimiter:
    """The robot driver's speed and acceleration limits, one step at a time.

    The one model of what the wheels do with a target speed: the command gate
    drives the robot through it, and the operator predicts with it what the
    robot applies.

    Parameters
    ----------
    robot : limits of the robot.
    """

    def __init__(self, robot: RobotConfig) -> None:
        self._robot = robot
        self.linear = 0.0
        self.angular = 0.0

    def step(self, target_linear: float, target_angular: float, dt_s: float) -> tuple[float, float]:
        """Body speeds (m/s, rad/s) of the step of ``dt_s`` (s) toward the target speeds."""
        r = self._robot
        v = max(-r.max_linear_mps, min(r.max_linear_mps, target_linear))
        w = max(-r.max_angular_radps, min(r.max_angular_radps, target_angular))
        self.linear = _toward(self.linear, v, r.max_linear_accel_mps2 * dt_s)
        self.angular = _toward(self.angular, w, r.max_angular_accel_radps2 * dt_s)
        return self.linear, self.angular


__all__ = ["DriveLimiter"]
