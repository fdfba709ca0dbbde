"""``tp-umbmark``: Borenstein and Feng's UMBMark on the simulated robot.

UMBMark (J. Borenstein and L. Feng, "Measurement and correction of systematic
odometry errors in mobile robots", IEEE Trans. Robotics and Automation 12(6),
1996) drives a square of side ``L`` n times clockwise and n times
counter-clockwise, each time from the same start, steering by the robot's own
odometry, and measures where the robot really stops against where its odometry
says it stopped. Two systematic errors explain the centres of gravity of the
clockwise and counter-clockwise clusters of those return errors:

* type A, the wheelbase error E_b (actual / nominal wheelbase): every 90° turn
  by odometry really turns ``90° - alpha`` (alpha > 0 for E_b > 1, in both
  directions);
* type B, the wheel diameter ratio E_d = D_right / D_left: every straight leg by
  odometry really curves by ``beta`` (counter-clockwise positive, beta > 0 for
  E_d > 1).

To first order in alpha and beta (REP 103 axes, x along the first leg)::

    x_cw = -2L (alpha + beta)     y_cw = -2L (alpha + beta)
    x_ccw = 2L (beta - alpha)     y_ccw = -2L (beta - alpha)

whence Borenstein and Feng's closed forms (:func:`first_order_errors`) for
alpha and beta from the x (and, averaged here, the y) coordinates, and::

    R = (L / 2) / sin(beta / 2)        E_d = (R + b/2) / (R - b/2)
    E_b = (pi/2) / (pi/2 - alpha)

This robot's legs curve by about 2.7° (E_d = 1.005 on a 0.42 m wheelbase), so
the second-order terms are not negligible: the first-order alpha is off by more
than 10 %. :func:`solve_errors` therefore solves the same error model (legs as
arcs of heading change beta, turns of ``90° - alpha``) exactly, by Gauss-Newton
from the closed-form answer. Both answers are reported. In ``E_d``, ``b`` is the
corrected (actual) wheelbase, which is what the wheels' paths are apart.

The robot drives the square on an open floor in simulated time, through the
same :class:`~remote_site.safety.CommandGate` (speed and acceleration limits) as
the remote site, with the configured E_d, E_b and wheel slip, closing each leg
and turn on its odometry as a real robot does, holding its heading by odometry
on the legs and resting after each leg and turn until the encoders read the
wheels still. Wheels whose speed loops lag (``tp-calibrate``'s plant, whose lag
it measures first) are stopped for that lag (:class:`_Driver`).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from remote_site.odometry import Odometer
from remote_site.safety import CommandGate
from tp_common.cli import EXIT_USAGE
from tp_common.config import ConfigError, RobotConfig, RunConfig, load_config
from tp_common.task import with_task_room
from tp_common.wire import BadMessages, CmdVel

if TYPE_CHECKING:
    from remote_site.sim import RobotSim

log = logging.getLogger("tp-umbmark")

#: Fraction of the driver's acceleration limits the stopping profile plans with, so
#: the gate's rate limiter never cuts a deceleration short.
ACCEL_MARGIN = 0.8
#: A leg or turn ends when this little of it is left (m, rad) ...
DONE_M = 1e-4
DONE_RAD = 1e-4
#: ... and is approached no slower than this (m/s, rad/s), so it does end.
CREEP_MPS = 0.005
CREEP_RADPS = 0.01
#: After each leg and turn the driver commands nothing for at least this long (s)
#: and until the encoders read both wheels slower than ``REST_RADPS`` (rad/s: 0.2
#: mm/s at the rim), so the next starts from standstill; it waits at most
#: ``SETTLE_MAX_S`` (s).
REST_S = 0.3
REST_RADPS = 2e-3
SETTLE_MAX_S = 5.0
#: A straight leg holds its heading by odometry with this gain (rad/s per rad).
#: The floor's disturbance would otherwise turn each 4 m leg of the beam plant by
#: 4° rms (0.4° with the hold), the squares would not be UMBMark's, and E_b came
#: out up to 31 % off its error (5 % with the hold; 3 runs, 4 seeds). Holding the
#: odometry's heading keeps E_d's curvature: the encoders then read both wheels
#: turning alike, as with no turn commanded.
HEADING_GAIN_PER_S = 2.0


@dataclass(frozen=True)
class Errors:
    """The two systematic errors of UMBMark's model.

    Attributes
    ----------
    alpha_rad : float
        How much each 90° turn falls short (rad; > 0: under-turns).
    beta_rad : float
        Heading change over each straight leg (rad, counter-clockwise positive).
    """

    alpha_rad: float
    beta_rad: float


def first_order_errors(cw: tuple[float, float], ccw: tuple[float, float], side_m: float) -> Errors:
    """Borenstein and Feng's closed forms for alpha and beta.

    Parameters
    ----------
    cw, ccw : (x, y)
        Centres of gravity of the clockwise and counter-clockwise return errors
        (m), true minus odometry position, in the start frame.
    side_m : float
        Side of the square (m).

    Returns
    -------
    Errors
        The averages of the estimates from x and from y.
    """
    (xcw, ycw), (xccw, yccw) = cw, ccw
    k = -4.0 * side_m
    alpha = 0.5 * ((xcw + xccw) / k + (ycw - yccw) / k)
    beta = 0.5 * ((xcw - xccw) / k + (ycw + yccw) / k)
    return Errors(alpha, beta)


def square_return(errors: Errors, side_m: float, *, clockwise: bool) -> tuple[float, float]:
    """Where UMBMark's error model puts the robot at the end of one square.

    Each leg is an arc of length ``side_m`` and heading change ``beta``; each turn
    is ``90° - alpha`` to the right (clockwise) or left. The robot starts at the
    origin facing +x.

    Returns
    -------
    tuple of float
        End position ``(x, y)`` (m), which is the return error.
    """
    a, b, L = errors.alpha_rad, errors.beta_rad, side_m
    turn = (-1.0 if clockwise else 1.0) * (0.5 * math.pi - a)
    x = y = th = 0.0
    for _ in range(4):
        if abs(b) > 1e-12:
            r = L / b
            x += r * (math.sin(th + b) - math.sin(th))
            y -= r * (math.cos(th + b) - math.cos(th))
        else:
            x += L * math.cos(th)
            y += L * math.sin(th)
        th += b + turn
    return x, y


def solve_errors(
    cw: tuple[float, float], ccw: tuple[float, float], side_m: float, iterations: int = 20
) -> Errors:
    """Alpha and beta that make UMBMark's model return exactly to ``cw`` and ``ccw``.

    Gauss-Newton least squares over the four coordinates, started from
    :func:`first_order_errors`.

    Parameters
    ----------
    cw, ccw : (x, y)
        Centres of gravity of the return errors (m).
    side_m : float
        Side of the square (m).
    iterations : int
        Most Gauss-Newton steps; it stops when a step changes nothing.
    """
    target = np.array([*cw, *ccw], dtype=float)

    def model(v: np.ndarray) -> np.ndarray:
        e = Errors(float(v[0]), float(v[1]))
        return np.array(
            [*square_return(e, side_m, clockwise=True), *square_return(e, side_m, clockwise=False)]
        )

    start = first_order_errors(cw, ccw, side_m)
    v = np.array([start.alpha_rad, start.beta_rad])
    h = 1e-7
    for _ in range(iterations):
        f = model(v)
        jac = np.column_stack([(model(v + h * np.eye(2)[j]) - f) / h for j in range(2)])
        delta = np.linalg.lstsq(jac, target - f, rcond=None)[0]
        v = v + delta
        if np.max(np.abs(delta)) < 1e-12:
            break
    return Errors(float(v[0]), float(v[1]))


@dataclass(frozen=True)
class Geometry:
    """E_d and E_b and the drive geometry they imply.

    Attributes
    ----------
    e_d, e_b : float
        Wheel diameter ratio D_right / D_left, and actual / nominal wheelbase.
    left_diameter_m, right_diameter_m, wheelbase_m : float
        Corrected wheel diameters (their mean stays nominal) and wheelbase (m).
    """

    e_d: float
    e_b: float
    left_diameter_m: float
    right_diameter_m: float
    wheelbase_m: float


def geometry(
    errors: Errors, side_m: float, robot: RobotConfig, radius_scale: float = 1.0
) -> Geometry:
    """E_d, E_b and the corrected geometry from alpha and beta (Borenstein and Feng).

    Parameters
    ----------
    errors : Errors
        Alpha and beta (rad).
    side_m : float
        Side of the square as the robot really drove it (m).
    robot : RobotConfig
        Nominal wheel radius and wheelbase (m).
    radius_scale : float
        Mean actual / nominal wheel radius, if measured apart (Borenstein and
        Feng's scale error E_s). A turn by odometry really turns
        ``90° * radius_scale / E_b``: the squares alone see only the wheelbase
        relative to the mean wheel radius, and 1 (the default) reads that ratio
        as E_b.
    """
    e_b = radius_scale * (0.5 * math.pi) / (0.5 * math.pi - errors.alpha_rad)
    b = robot.track_width_m * e_b
    if errors.beta_rad == 0.0:
        e_d = 1.0
    else:
        r = (0.5 * side_m) / math.sin(0.5 * errors.beta_rad)
        e_d = (r + 0.5 * b) / (r - 0.5 * b)
    d = 2.0 * robot.wheel_radius_m
    # Borenstein and Feng's correction factors c_L = 2 / (E_d + 1), c_R = 2 / (1/E_d + 1).
    return Geometry(
        e_d=e_d,
        e_b=e_b,
        left_diameter_m=d * 2.0 / (e_d + 1.0),
        right_diameter_m=d * 2.0 / (1.0 / e_d + 1.0),
        wheelbase_m=b,
    )


def relative_error(estimate: float, truth: float) -> float:
    """How far an estimated E is from the true one, relative to the true error.

    ``|estimate - truth| / |truth - 1|``: 0.1 means the error (``E - 1``) was
    recovered to within 10 % of itself. Infinite when there is no true error.
    """
    err = abs(truth - 1.0)
    return abs(estimate - truth) / err if err > 0 else math.inf


class _Driver:
    """Drives the simulated robot by its odometry, in simulated time, through the gate.

    Wheels whose speed loops lag their commands (first order, ``lag_s``) still
    turn after the command stops: their speed decays as ``exp(-t / lag_s)``, so
    they still cover ``lag_s`` times their speed by the encoders. The driver
    closes each leg and turn on where the wheels will stop, the odometry plus
    that owed travel, so a leg is its side and a turn 90° by the odometry, as
    UMBMark's model has them. Closed on the odometry alone, the beam plant's
    wheels (0.15 s) overshot each leg by 55 mm and each turn by up to 1.6°, and
    the driver then hunted back for some turns and not for others (which, the
    slip decided), so E_b came out 8 to 38 % off its error.

    Parameters
    ----------
    sim, odom : the robot and its odometry.
    robot : nominal geometry and the driver's limits.
    lag_s : time constant of the wheels' speed loops (s); 0: wheels that do at
        once what they are asked.
    """

    def __init__(self, sim: RobotSim, odom: Odometer, robot: RobotConfig, lag_s: float) -> None:
        self.sim = sim
        self.odom = odom
        self._robot = robot
        self._dt = sim.dt_s
        self._lag_s = lag_s
        # Simulated time never waits, so the watchdog only sees the commands below.
        self._gate = CommandGate(robot, math.inf, BadMessages(log))
        self._t = 0.0
        self._seq = 0
        # Body speeds (m/s, rad/s) over the last step, by the encoders.
        self._speed = (0.0, 0.0)
        # The odometry yaw the straight legs hold (rad): the last turn's target.
        self._heading = odom.yaw_unwrapped_rad

    def _step(self, linear: float, angular: float) -> None:
        self._seq += 1
        self._gate.offer(CmdVel(self._seq, 0, linear, angular, "umbmark"), self._t)
        motor = self._gate.output(self._t, self._dt)
        distance, yaw = self.odom.distance_m, self.odom.yaw_unwrapped_rad
        self.sim.step(motor.linear_mps, motor.angular_radps)
        self.odom.update(*self.sim.wheel_speeds(), self._dt)
        self._speed = (
            (self.odom.distance_m - distance) / self._dt,
            (self.odom.yaw_unwrapped_rad - yaw) / self._dt,
        )
        self._t += self._dt

    def _distance_ahead_m(self) -> float:
        """Odometry distance where the wheels stop if no more is commanded (m)."""
        return self.odom.distance_m + self._lag_s * self._speed[0]

    def _yaw_ahead_rad(self) -> float:
        """Odometry yaw (unwrapped) where the wheels stop if no more is commanded (rad)."""
        return self.odom.yaw_unwrapped_rad + self._lag_s * self._speed[1]

    def rest(self) -> None:
        """Command nothing until the encoders read the wheels at rest (:data:`REST_S`)."""
        for k in range(round(SETTLE_MAX_S / self._dt)):
            left, right = self.odom.wheel_left, self.odom.wheel_right
            if k * self._dt >= REST_S and max(abs(left), abs(right)) < REST_RADPS:
                return
            self._step(0.0, 0.0)
        log.warning("the wheels still turn %g s after a stop", SETTLE_MAX_S)

    def straight(self, distance_m: float) -> None:
        """Drive ``distance_m`` forward by odometry, holding the odometry heading."""
        r = self._robot
        a = ACCEL_MARGIN * r.max_linear_accel_mps2
        end = self.odom.distance_m + distance_m
        while (left := end - self._distance_ahead_m()) > DONE_M:
            v = min(r.max_linear_mps, max(CREEP_MPS, math.sqrt(2.0 * a * left)))
            # On the yaw ahead, whose rate is the command itself, the hold is a
            # first-order loop whatever the lag: it cannot ring.
            w = HEADING_GAIN_PER_S * (self._heading - self._yaw_ahead_rad())
            self._step(v, max(-r.max_angular_radps, min(r.max_angular_radps, w)))
        self.rest()

    def turn_to(self, yaw_rad: float) -> None:
        """Turn on the spot until the (unwrapped) odometry yaw is ``yaw_rad``."""
        r = self._robot
        a = ACCEL_MARGIN * r.max_angular_accel_radps2
        while abs(left := yaw_rad - self._yaw_ahead_rad()) > DONE_RAD:
            w = min(r.max_angular_radps, max(CREEP_RADPS, math.sqrt(2.0 * a * abs(left))))
            self._step(0.0, math.copysign(w, left))
        self.rest()
        self._heading = yaw_rad


def drive_square(
    sim: RobotSim,
    odom: Odometer,
    robot: RobotConfig,
    side_m: float,
    *,
    clockwise: bool,
    lag_s: float = 0.0,
) -> tuple[float, float]:
    """Drive one UMBMark square from the origin; return the return error.

    Parameters
    ----------
    sim : RobotSim
        The simulated robot; it is reset to the origin facing +x first.
    odom : Odometer
        Its odometry; reset to the same pose.
    robot : RobotConfig
        Nominal geometry and driver limits.
    side_m : float
        Side of the square (m).
    clockwise : bool
        Turn right (clockwise) or left at each corner.
    lag_s : float
        Time constant of the wheels' speed loops (s), as measured (0: wheels that
        do at once what they are asked); the driver stops for it.

    Returns
    -------
    tuple of float
        True minus odometry position at the end ``(x, y)`` (m), in the start frame.
    """
    sim.reset(0.0, 0.0, 0.0)
    odom.reset(sim.pose())
    drive = _Driver(sim, odom, robot, lag_s)
    sign = -1.0 if clockwise else 1.0
    for corner in range(1, 5):
        drive.straight(side_m)
        # Turn targets are absolute (multiples of 90° by odometry), so the small
        # stopping errors of one turn do not add up over the square.
        drive.turn_to(sign * corner * 0.5 * math.pi)
    x, y, _ = sim.pose()
    ox, oy, _ = odom.pose
    return x - ox, y - oy


@dataclass(frozen=True)
class UmbmarkResult:
    """The outcome of UMBMark.

    Attributes
    ----------
    side_m : float
        Side of the square (m).
    cw_m, ccw_m : tuple of (x, y)
        Return errors of each clockwise and counter-clockwise run (m).
    errors : Errors
        Alpha and beta solved from the model.
    estimate, estimate_first_order : Geometry
        E_d, E_b and corrected geometry from each.
    """

    side_m: float
    cw_m: tuple[tuple[float, float], ...]
    ccw_m: tuple[tuple[float, float], ...]
    errors: Errors
    estimate: Geometry
    estimate_first_order: Geometry

    @property
    def cg_cw_m(self) -> tuple[float, float]:
        """Centre of gravity of the clockwise return errors (m)."""
        return _mean(self.cw_m)

    @property
    def cg_ccw_m(self) -> tuple[float, float]:
        """Centre of gravity of the counter-clockwise return errors (m)."""
        return _mean(self.ccw_m)

    @property
    def e_max_syst_m(self) -> float:
        """Borenstein and Feng's measure of systematic odometry error: the larger
        distance of the two centres of gravity from the origin (m)."""
        return max(math.hypot(*self.cg_cw_m), math.hypot(*self.cg_ccw_m))


def _mean(points: Sequence[tuple[float, float]]) -> tuple[float, float]:
    m = np.mean(np.asarray(points, dtype=float), axis=0)
    return float(m[0]), float(m[1])


def analyse(
    cw_m: Sequence[tuple[float, float]],
    ccw_m: Sequence[tuple[float, float]],
    side_m: float,
    robot: RobotConfig,
    radius_scale: float = 1.0,
) -> UmbmarkResult:
    """E_d, E_b and corrected geometry from the return errors of the runs (m).

    ``side_m`` is the side by odometry; with a measured mean wheel radius scale
    (see :func:`geometry`) the legs were really ``radius_scale * side_m`` long,
    and the model is solved for those.
    """
    cg_cw, cg_ccw = _mean(cw_m), _mean(ccw_m)
    driven = radius_scale * side_m
    errors = solve_errors(cg_cw, cg_ccw, driven)
    first = first_order_errors(cg_cw, cg_ccw, driven)
    return UmbmarkResult(
        side_m=side_m,
        cw_m=tuple(cw_m),
        ccw_m=tuple(ccw_m),
        errors=errors,
        estimate=geometry(errors, driven, robot, radius_scale),
        estimate_first_order=geometry(first, driven, robot, radius_scale),
    )


def run_umbmark(cfg: RunConfig, runs: int = 5, side_m: float = 4.0) -> UmbmarkResult:
    """UMBMark on the simulated robot of ``cfg``: ``runs`` squares each way.

    The robot has ``[remote]`` E_d, E_b and wheel slip and steps at ``[remote]
    rate_hz`` in simulated time on an open floor (the room is not loaded).
    """
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    if not side_m > 0:
        raise ValueError(f"side_m must be > 0, got {side_m}")
    # pybullet loads (and greets on stderr) only when the robot runs, as in tp-remote.
    from remote_site.sim import RobotSim

    rc = cfg.remote
    rng = np.random.default_rng(rc.seed)
    with RobotSim(
        cfg.robot,
        rc.dt_s,
        wheel_diameter_ratio=rc.wheel_diameter_ratio,
        wheelbase_scale=rc.wheelbase_scale,
    ) as sim:
        odom = Odometer(cfg.robot, rc.wheel_slip_std, rng)
        cw, ccw = drive_squares(sim, odom, cfg.robot, runs, side_m)
    return analyse(cw, ccw, side_m, cfg.robot)


def drive_squares(
    sim: RobotSim,
    odom: Odometer,
    robot: RobotConfig,
    runs: int,
    side_m: float,
    lag_s: float = 0.0,
) -> tuple[list[tuple[float, float]], list[tuple[float, float]]]:
    """``runs`` squares clockwise, then ``runs`` counter-clockwise (:func:`drive_square`,
    with the wheels' ``lag_s``).

    Returns
    -------
    tuple of list
        The clockwise and the counter-clockwise return errors ``(x, y)`` (m).
    """
    cw = [drive_square(sim, odom, robot, side_m, clockwise=True, lag_s=lag_s) for _ in range(runs)]
    ccw = [
        drive_square(sim, odom, robot, side_m, clockwise=False, lag_s=lag_s) for _ in range(runs)
    ]
    return cw, ccw


def report(result: UmbmarkResult, cfg: RunConfig) -> str:
    """The result as a table for the console (millimetres, where a person reads them)."""
    rc = cfg.remote
    lines = [
        f"UMBMark: {result.side_m:g} m square, {len(result.cw_m)} runs each way, simulated "
        f"E_d = {rc.wheel_diameter_ratio:.5f}, E_b = {rc.wheelbase_scale:.5f}, "
        f"slip std {rc.wheel_slip_std:g}",
        "return errors (true - odometry), mm:",
    ]
    for name, runs in (("cw", result.cw_m), ("ccw", result.ccw_m)):
        for i, (x, y) in enumerate(runs, 1):
            lines.append(f"  {name:3s} {i}: x {x * 1e3:8.1f}  y {y * 1e3:8.1f}")
    (xc, yc), (xa, ya) = result.cg_cw_m, result.cg_ccw_m
    lines.append(
        f"centres of gravity: cw ({xc * 1e3:.1f}, {yc * 1e3:.1f}) mm, "
        f"ccw ({xa * 1e3:.1f}, {ya * 1e3:.1f}) mm; E_max,syst {result.e_max_syst_m * 1e3:.1f} mm"
    )
    lines.append(f"{'':26s}{'E_d':>10s}{'E_b':>10s}   error of the error (E_d, E_b)")
    lines.append(f"{'simulated':26s}{rc.wheel_diameter_ratio:10.5f}{rc.wheelbase_scale:10.5f}")
    for name, g in (
        ("estimated", result.estimate),
        ("first order (closed form)", result.estimate_first_order),
    ):
        rd = relative_error(g.e_d, rc.wheel_diameter_ratio)
        rb = relative_error(g.e_b, rc.wheelbase_scale)
        lines.append(f"{name:26s}{g.e_d:10.5f}{g.e_b:10.5f}   {rd:6.1%}, {rb:6.1%}")
    g = result.estimate
    lines.append(
        f"corrected geometry: left wheel {g.left_diameter_m * 1e3:.2f} mm, right wheel "
        f"{g.right_diameter_m * 1e3:.2f} mm, wheelbase {g.wheelbase_m * 1e3:.2f} mm "
        f"(nominal {2e3 * cfg.robot.wheel_radius_m:.2f} mm wheels, "
        f"{cfg.robot.track_width_m * 1e3:.2f} mm wheelbase)"
    )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``tp-umbmark``."""
    parser = argparse.ArgumentParser(
        prog="tp-umbmark",
        description="Measure the simulated robot's systematic odometry errors with UMBMark.",
    )
    parser.add_argument("--config", metavar="FILE", help="run configuration (TOML)")
    parser.add_argument("--runs", type=int, default=5, help="squares each way (default 5)")
    parser.add_argument("--side-m", type=float, default=4.0, help="side of the square (m)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    if args.runs < 1 or not args.side_m > 0:
        print("tp-umbmark: --runs must be >= 1 and --side-m > 0", file=sys.stderr)
        return EXIT_USAGE
    try:
        cfg = with_task_room(load_config(args.config))
    except ConfigError as exc:
        print(f"tp-umbmark: {exc}", file=sys.stderr)
        return EXIT_USAGE
    result = run_umbmark(cfg, args.runs, args.side_m)
    print(report(result, cfg), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
