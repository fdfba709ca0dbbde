"""How the robot really moves: the plant, as both the simulated robot and the
offline lab's truth generator use it, and the estimators never do.

A command reaches the robot's driver, which enforces its speed and acceleration
limits (:class:`~tp_common.model.drive.DriveLimiter`, the one copy) and turns it
into wheel speeds with the *nominal* kinematics. Then, in the robot:

* each wheel's speed loop is first order (``wheel_lag_s``) and saturates at
  ``max_wheel_speed_radps``;
* a correlated disturbance (floor, carpet edges, caster shimmy: an
  Ornstein-Uhlenbeck relative error of the speed and one of the curvature)
  changes what the wheels do, so it moves the robot, not only its encoders; it
  acts on motion only, so a robot at rest stays at rest;
* the wheels are not the nominal ones: UMBMark's two systematic errors
  (``wheel_diameter_ratio`` E_d, ``wheelbase_scale`` E_b) and a mean radius
  ``wheel_radius_scale`` off the datasheet's.

:class:`WheelDrive` is the driver and the wheels' dynamics: the remote's
pybullet simulation turns its wheels at the speeds it gives, and physics (with
the actual geometry of the URDF) does the rest. :class:`Plant` adds the planar
kinematics of the actual geometry, for the offline lab, which has no physics
engine. The ``ideal`` profile (no lag, nominal tyres, no disturbance) is the
estimators' own model: the exact-model limit.
"""

from __future__ import annotations

import math

import numpy as np

from estimator import motion
from tp_common.config import PlantConfig, RobotConfig
from tp_common.model.drive import DriveLimiter
from tp_common.model.robot import actual_geometry

#: Wheels that do at once what they are asked, on nominal tyres, undisturbed.
INSTANT = PlantConfig(
    wheel_lag_s=0.0,
    max_wheel_speed_radps=math.inf,
    wheel_radius_scale=1.0,
    disturbance_speed_rel=0.0,
    disturbance_curvature_per_m=0.0,
    disturbance_tau_s=1.0,
)


class WheelDrive:
    """The robot's driver and wheels, one step at a time: commanded body speeds in,
    the wheels' actual speeds (rad/s) out.

    Parameters
    ----------
    robot : nominal geometry and the driver's limits.
    plant : the wheels' response and the disturbance.
    dt_s : step (s).
    rng : the disturbance's generator (from the configured seed).
    limit : enforce the driver's limits here; False where the caller already has
        (the robot's command gate drives its limiter itself).
    """

    def __init__(
        self,
        robot: RobotConfig,
        plant: PlantConfig,
        dt_s: float,
        rng: np.random.Generator,
        *,
        limit: bool = True,
    ) -> None:
        self._limiter = DriveLimiter(robot) if limit else None
        self._dt = dt_s
        self._half_track = 0.5 * robot.track_width_m
        self._inv_radius = 1.0 / robot.wheel_radius_m
        # Exact discretisation of the first-order lag over one step (1: instant).
        self._alpha = 1.0 - math.exp(-dt_s / plant.wheel_lag_s) if plant.wheel_lag_s > 0 else 1.0
        self._max = plant.max_wheel_speed_radps
        # AR(1) form of the Ornstein-Uhlenbeck disturbance, stationary from the start.
        self._rho = math.exp(-dt_s / plant.disturbance_tau_s)
        self._sigma = np.array([plant.disturbance_speed_rel, plant.disturbance_curvature_per_m])
        self._innovation = self._sigma * math.sqrt(1.0 - self._rho * self._rho)
        self._disturbed = bool(np.any(self._sigma > 0))
        self._rng = rng
        #: The disturbance now: relative speed error, curvature (rad/m).
        self.disturbance = rng.normal(0.0, 1.0, 2) * self._sigma if self._disturbed else np.zeros(2)
        #: The wheels' speeds (left, right) now (rad/s).
        self.left = 0.0
        self.right = 0.0

    def stop(self) -> None:
        """The wheels at rest (a reset of the robot)."""
        self.left = self.right = 0.0
        if self._limiter is not None:
            self._limiter.linear = self._limiter.angular = 0.0

    def _wheels(self, v: float, w: float) -> tuple[float, float]:
        """Nominal inverse kinematics: the driver knows only the nominal geometry."""
        turn = w * self._half_track
        return (v - turn) * self._inv_radius, (v + turn) * self._inv_radius

    def step(self, linear_mps: float, angular_radps: float) -> tuple[float, float]:
        """The wheels' speeds (left, right, rad/s) over the next step, for a command
        of ``linear_mps`` (m/s) and ``angular_radps`` (rad/s) as the gate passes it."""
        v, w = linear_mps, angular_radps
        if self._limiter is not None:
            v, w = self._limiter.step(v, w, self._dt)
        tl, tr = self._wheels(v, w)
        a, m = self._alpha, self._max
        self.left = max(-m, min(m, self.left + a * (tl - self.left)))
        self.right = max(-m, min(m, self.right + a * (tr - self.right)))
        if not self._disturbed:
            return self.left, self.right
        d = self.disturbance
        d *= self._rho
        d += self._innovation * self._rng.standard_normal(2)
        # On the wheels' own motion: a speed error and a curvature, both zero at rest.
        r = 1.0 / self._inv_radius
        v = 0.5 * r * (self.left + self.right)
        w = r * (self.right - self.left) / (2.0 * self._half_track)
        dl, dr = self._wheels(float(d[0]) * v, float(d[0]) * w + float(d[1]) * abs(v))
        return self.left + dl, self.right + dr


class Plant:
    """The robot's planar motion without a physics engine: :class:`WheelDrive`
    and the kinematics of the actual wheels (the offline lab's truth).

    Parameters
    ----------
    robot, plant, dt_s, rng : as :class:`WheelDrive`.
    wheel_diameter_ratio, wheelbase_scale : UMBMark's E_d and E_b.
    x0 : the start pose (3,) (m, m, rad).
    """

    def __init__(
        self,
        robot: RobotConfig,
        plant: PlantConfig,
        dt_s: float,
        rng: np.random.Generator,
        *,
        wheel_diameter_ratio: float = 1.0,
        wheelbase_scale: float = 1.0,
        x0: np.ndarray | None = None,
    ) -> None:
        self.drive = WheelDrive(robot, plant, dt_s, rng)
        g = actual_geometry(
            robot,
            wheel_diameter_ratio=wheel_diameter_ratio,
            wheelbase_scale=wheelbase_scale,
            wheel_radius_scale=plant.wheel_radius_scale,
        )
        self._rl, self._rr, self._track = g.left_radius_m, g.right_radius_m, g.track_width_m
        self._dt = dt_s
        self.x = np.zeros(3) if x0 is None else np.array(x0, dtype=float)

    def step(self, linear_mps: float, angular_radps: float) -> np.ndarray:
        """The pose (3,) after one step with the command; also the body speeds the
        robot really had are in :attr:`body`."""
        left, right = self.drive.step(linear_mps, angular_radps)
        vl, vr = left * self._rl, right * self._rr
        self.body = ((vl + vr) * 0.5, (vr - vl) / self._track)
        self.x = motion.step(self.x, np.array(self.body), self._dt)
        return self.x

    def run(self, commands: np.ndarray) -> np.ndarray:
        """Truth (k+1, 3) from the start pose through ``commands`` (k, 2), one a step."""
        out = np.empty((len(commands) + 1, 3))
        out[0] = self.x
        for i, (v, w) in enumerate(np.asarray(commands, dtype=float)):
            out[i + 1] = self.step(float(v), float(w))
        return out


__all__ = ["INSTANT", "Plant", "WheelDrive"]
