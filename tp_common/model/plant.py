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
engine; given the room (a :class:`Contact`, the task's
:class:`~tp_common.task.RoomContact`), it does not drive through what it hits.
The ``ideal`` profile (no lag, nominal tyres, no disturbance) is the
estimators' own model: the exact-model limit.
"""

from __future__ import annotations

import math
from typing import Protocol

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


#: Fractions of a step tried, largest first, when the room refuses the whole
#: step (the first, 1): the robot advances along its own arc up to the obstacle
#: (to within an eighth of a step, an eighth of a millimetre at the top speed
#: and 500 Hz) rather than stopping short of it.
STEP_FRACTIONS = np.arange(8, 0, -1) / 8.0


class Contact(Protocol):
    """What the room lets the robot do (:class:`~tp_common.task.RoomContact`)."""

    def allowed(self, x_from: np.ndarray, x_to: np.ndarray, sim_t_s: float) -> np.ndarray:
        """Whether a step from ``x_from`` (3,) to each of ``x_to`` (k, 3), ending at
        simulation time ``sim_t_s`` (s), may be taken: (k,) booleans."""
        ...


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
    contact : the room's contact response; ``None``: nothing stops the robot.
        Time 0 of the room (where its people are) is the start pose's.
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
        contact: Contact | None = None,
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
        self._contact = contact
        self._steps = 0
        #: The body speeds (m/s, rad/s) the robot really had over the last step.
        self.body = (0.0, 0.0)
        #: Whether the room held the robot back over the last step.
        self.blocked = False

    def step(self, linear_mps: float, angular_radps: float) -> np.ndarray:
        """The pose (3,) after one step with the command; also the body speeds the
        robot really had are in :attr:`body`, and whether an obstacle held it
        back in :attr:`blocked`."""
        left, right = self.drive.step(linear_mps, angular_radps)
        vl, vr = left * self._rl, right * self._rr
        body = np.array([(vl + vr) * 0.5, (vr - vl) / self._track])
        self._steps += 1
        f = 1.0
        if self._contact is not None:
            f = self._allowed_fraction(body, self._steps * self._dt)
        self.blocked = f < 1.0
        # The wheels keep the speeds the driver gives them whatever the room
        # does (self.drive is not touched): a robot pushing a wall spins its
        # wheels (slip), and wheel encoders would count that turning. The
        # offline robot has no encoders (it reports its true pose plus noise);
        # body is the motion it really made.
        body = f * body
        self.body = (float(body[0]), float(body[1]))
        if f > 0.0:
            self.x = motion.step(self.x, body, self._dt)
        return self.x

    def _allowed_fraction(self, body: np.ndarray, t_s: float) -> float:
        """The largest of :data:`STEP_FRACTIONS` of the step with body speeds
        ``body`` the room allows (0: none), the step ending at ``t_s`` (s).

        A refused step is cut short along its own arc, not slid along the
        obstacle: the wheels' grip resists sideways motion, and live (pybullet)
        a robot driven into the doorway's wall is held there too."""
        assert self._contact is not None
        # A robot held back last step is likely held again: then every fraction
        # is tried at once (one look at the room a step while it pushes).
        fractions = STEP_FRACTIONS if self.blocked else STEP_FRACTIONS[:1]
        for tried in (fractions, STEP_FRACTIONS[1:]):
            ends = np.array([motion.step(self.x, f * body, self._dt) for f in tried])
            ok = np.flatnonzero(self._contact.allowed(self.x, ends, t_s))
            if len(ok):
                return float(tried[ok[0]])
            if len(fractions) > 1:
                break  # every fraction was tried
        return 0.0

    def run(self, commands: np.ndarray) -> np.ndarray:
        """Truth (k+1, 3) from the start pose through ``commands`` (k, 2), one a step."""
        out = np.empty((len(commands) + 1, 3))
        out[0] = self.x
        for i, (v, w) in enumerate(np.asarray(commands, dtype=float)):
            out[i + 1] = self.step(float(v), float(w))
        return out


__all__ = ["INSTANT", "STEP_FRACTIONS", "Contact", "Plant", "WheelDrive"]
