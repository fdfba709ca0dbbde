"""``tp-calibrate``: what an operator can know of the robot, measured in simulated time.

It extends ``tp-umbmark`` on the configured robot (the pybullet robot with the
``[remote]`` plant, E_d and E_b, on an open floor, no camera, no network), as a
calibration rig with motion capture would:

1. **A step-response test.** Steps in linear speed, then on-the-spot steps in
   yaw rate, each held :data:`HOLD_S`, pass through the driver's limiter (the one
   copy, :class:`~tp_common.model.drive.DriveLimiter`), so every step is a ramp;
   the body speeds measured from the true pose are fitted to a first-order
   response to that *limited* command: ``y[k] = a y[k-1] + (1 - a) g u[k]``,
   ``a = exp(-dt / lag_s)``, one lag for both speeds (it is the wheels' speed
   loop) and a gain each (``g_v``: the tyres' scale error; ``g_w``: the scale
   over E_b). The lag is a bounded scalar search; the gains are linear least
   squares for each lag.
2. **UMBMark's squares** (:mod:`remote_site.umbmark`'s functions, no second
   copy) for E_d and E_b, driven after the step test, so the squares' driver
   knows the lag it has just measured and stops the lagging wheels where it
   means to (each leg its side and each turn 90° by the odometry, as UMBMark's
   model has them). A turn by odometry really turns ``90° s / E_b``, with
   ``s`` the mean wheel radius scale, so the squares alone see only ``E_b / s``
   (3 % tyres on a 0.5 % wheelbase error would read as E_b = 1.036). The rig
   measures ``s`` apart, as Borenstein and Feng's scale error E_s: the true
   path length over the odometry's while the linear steps cruise
   (:func:`cruise_scale`; 0.01 % of ``s`` is 2 % of E_b's error). The encoders
   see the disturbance the floor makes, so this ratio is free of it, unlike
   ``g_v`` (a 3 % speed error correlated over 0.5 s leaves ``g_v`` uncertain by
   about 0.3 %, which is 60 % of E_b's error).
3. **Q from the model's own errors.** What the estimators' kinematic model
   (with the gains just measured) misses over the span it predicts blind, the
   feedback delay (:data:`NOISE_WINDOW_S`), is measured directly: from the true
   pose at the start of each window of the step test, the model is rolled
   through the window's limited commands and its end is compared with the
   true pose. The errors along the heading and in yaw are fitted, by
   non-negative least squares, to the velocity motion model's densities
   (Thrun et al.'s four alphas, :func:`estimator.motion.velocity_noise`):
   ``E[e_along²] = dt Σ (a1 v² + a2 w²)`` and ``E[e_yaw²] = dt Σ (a3 v² + a4 w²)``
   over the window's ticks, plus a floor each (the rate at rest). This is the
   residual spread the issue asks for, taken where it matters: the wheels' lag
   is most of what the kinematic model misses, and its error is correlated
   over the window, which a per-tick residual spread would miss (it read
   three orders of magnitude low). The estimators then get ``Q = floor + G M
   Gᵀ`` every tick, ``G`` the step's Jacobian with respect to ``(v, w)``.

The result is printed and written as a fragment of the run configuration, of
``[estimator]`` keys only, which ``[estimator] calibration = FILE`` merges over
``[estimator]`` (:mod:`tp_common.config`).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
import os
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.optimize import minimize_scalar, nnls
from scipy.signal import lfilter

from estimator import motion
from remote_site.odometry import Odometer
from remote_site.umbmark import UmbmarkResult, analyse, drive_squares, relative_error
from tp_common.cli import EXIT_USAGE
from tp_common.config import ConfigError, PlantConfig, RobotConfig, RunConfig, load_config
from tp_common.files import FileError, check_writable_dir
from tp_common.model.drive import DriveLimiter
from tp_common.task import with_task_room

if TYPE_CHECKING:
    from remote_site.sim import RobotSim

#: Each step of the test is held this long (s): many lags, so the fit sees the
#: settled speed as well as the transient.
HOLD_S = 2.0
#: The steps, as fractions of the driver's speed limits: linear ones, then
#: on-the-spot turns; each ends at rest, so both directions and step sizes are seen.
LINEAR_STEPS = (0.5, 1.0, 0.0, -0.5, 0.0)
ANGULAR_STEPS = (0.5, 1.0, 0.0, -1.0, 0.0)
#: Times the step test is driven by default: each takes 20 s of simulated time.
STEP_REPEATS = 3
#: The lag is searched in this range (s).
LAG_BOUNDS_S = (1e-4, 2.0)
#: The span the process noise is fitted over by default (s): the paper's feedback
#: delay, over which the estimators predict with no measurement.
NOISE_WINDOW_S = 0.1
#: The smallest floor written (m²/s, rad²/s): a robot at rest on the rig does not
#: move at all, and a zero floor would let the covariance collapse while it stands.
MIN_FLOOR = 1e-8


@dataclass(frozen=True)
class StepResponse:
    """The first-order response fitted to the step test.

    Attributes
    ----------
    lag_s : float
        Time constant of the speeds' response (s).
    linear_gain, angular_gain : float
        Settled body speed over the (limited) command, linear and angular.
    linear_residual_std_mps, angular_residual_std_radps : float
        Standard deviations of what the fitted model leaves unexplained, per tick.
    radius_scale : float
        True path length over the odometry's: the mean wheel radius scale.
    ticks : int
        Ticks of the test.
    """

    lag_s: float
    linear_gain: float
    angular_gain: float
    linear_residual_std_mps: float
    angular_residual_std_radps: float
    radius_scale: float
    ticks: int


@dataclass(frozen=True)
class ProcessNoise:
    """The kinematic model's velocity noise, fitted to its errors over a window.

    Attributes
    ----------
    alphas : (a1, a2, a3, a4)
        The densities of :func:`estimator.motion.velocity_noise`.
    q_xy_m2_per_s, q_yaw_rad2_per_s : float
        The floor: the errors' growth rates at rest (at least :data:`MIN_FLOOR`).
    window_s : float
        The window the errors were measured over (s).
    windows : int
        How many windows were fitted.
    consistency : (along, yaw)
        The squared errors summed over the windows, over the fitted variances
        summed: 1 where the fitted model is consistent on the whole.
    """

    alphas: tuple[float, float, float, float]
    q_xy_m2_per_s: float
    q_yaw_rad2_per_s: float
    window_s: float
    windows: int
    consistency: tuple[float, float]


@dataclass(frozen=True)
class Calibration:
    """Everything ``tp-calibrate`` measured."""

    umbmark: UmbmarkResult
    response: StepResponse
    noise: ProcessNoise
    quiet: bool


def step_schedule(robot: RobotConfig, dt_s: float, repeats: int = 1) -> np.ndarray:
    """The test's commands (k, 2) (m/s, rad/s), one a tick, before the limiter:
    the linear steps and the turns, ``repeats`` times."""
    hold = round(HOLD_S / dt_s)
    rows = [(f * robot.max_linear_mps, 0.0) for f in LINEAR_STEPS]
    rows += [(0.0, f * robot.max_angular_radps) for f in ANGULAR_STEPS]
    return np.tile(np.repeat(np.array(rows, dtype=float), hold, axis=0), (repeats, 1))


def body_speeds(poses: np.ndarray, dt_s: float) -> np.ndarray:
    """Body speeds (k, 2) (m/s, rad/s) over each tick from true poses (k+1, 3):
    the inverse of the mid-point unicycle step."""
    d = np.diff(poses, axis=0)
    dyaw = np.pi - np.remainder(np.pi - d[:, 2], 2.0 * np.pi)
    mid = poses[:-1, 2] + 0.5 * dyaw
    v = (d[:, 0] * np.cos(mid) + d[:, 1] * np.sin(mid)) / dt_s
    return np.column_stack([v, dyaw / dt_s])


def run_steps(
    sim: RobotSim, odom: Odometer, robot: RobotConfig, schedule: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """Drive the schedule from rest at the origin through the driver's limiter.

    Returns
    -------
    commands : (k, 2)
        The limited commands the wheels were given (m/s, rad/s).
    poses : (k+1, 3)
        The true poses (m, m, rad), the first before the first command.
    radius_scale : float
        The true path length over the odometry's, cruising (:func:`cruise_scale`).
    """
    dt = sim.dt_s
    sim.reset(0.0, 0.0, 0.0)
    odom.reset(sim.pose())
    limiter = DriveLimiter(robot)
    commands = np.empty_like(schedule)
    poses = np.empty((len(schedule) + 1, 3))
    odometry = np.empty(len(schedule) + 1)
    poses[0] = sim.pose()
    odometry[0] = odom.distance_m
    for k, (v, w) in enumerate(schedule):
        commands[k] = limiter.step(float(v), float(w), dt)
        sim.step(float(commands[k, 0]), float(commands[k, 1]))
        odom.update(*sim.wheel_speeds(), dt)
        poses[k + 1] = sim.pose()
        odometry[k + 1] = odom.distance_m
    return commands, poses, cruise_scale(schedule, poses, odometry)


def cruise_scale(schedule: np.ndarray, poses: np.ndarray, odometry: np.ndarray) -> float:
    """The mean wheel radius scale: true path length over the odometry's, cruising.

    Only the second half of each straight hold counts (``HOLD_S / 2`` after the
    step, many lags: the wheels roll at a steady speed), each as a chord. While
    the robot speeds up and brakes its base moves a little more or less than its
    wheels roll (in the physics, rest to rest, +0.2 % on the test's forward
    drive and -0.3 % on its backward one), so whole drives read the scale 0.04
    to 0.07 % high, which is 8 to 14 % of E_b's error; cruising, it is within
    0.01 %. Spot turns are left out too (they move the base's origin a little
    without any odometry distance).

    Parameters
    ----------
    schedule : (k, 2)
        The test's commands before the limiter (m/s, rad/s).
    poses : (k+1, 3)
        The true poses (m, m, rad), the first before the first command.
    odometry : (k+1,)
        The odometry's distance (m) at the same instants.
    """
    # Holds are the runs of one command: a new one starts wherever the command changes.
    change = np.any(np.diff(schedule, axis=0) != 0.0, axis=1)
    starts = [0, *(np.flatnonzero(change) + 1)]
    true = odo = 0.0
    for i, j in itertools.pairwise([*starts, len(schedule)]):
        v, w = schedule[i]
        if v == 0.0 or w != 0.0:
            continue
        m = i + (j - i) // 2
        true += math.dist(poses[m, :2], poses[j, :2])
        odo += abs(odometry[j] - odometry[m])
    return true / odo


def fit_response(
    commands: np.ndarray, speeds: np.ndarray, dt_s: float, half_track_m: float
) -> tuple[float, float, float, np.ndarray]:
    """Fit one first-order lag and a gain per speed.

    The angular residual is weighed as the wheels' rim speed (times
    ``half_track_m``), so both speeds count in m/s.

    Returns
    -------
    lag_s, linear_gain, angular_gain : float
    residuals : (k, 2)
        Measured minus fitted speeds (m/s, rad/s).
    """

    def filtered(lag: float) -> np.ndarray:
        a = math.exp(-dt_s / lag)
        return np.asarray(lfilter([1.0 - a], [1.0, -a], commands, axis=0))

    def gains(f: np.ndarray) -> np.ndarray:
        return np.array([f[:, j] @ speeds[:, j] / (f[:, j] @ f[:, j]) for j in range(2)])

    weight = np.array([1.0, half_track_m])

    def cost(lag: float) -> float:
        f = filtered(lag)
        r = (speeds - f * gains(f)) * weight
        return float(np.sum(r * r))

    lag = float(minimize_scalar(cost, bounds=LAG_BOUNDS_S, method="bounded",
                                options={"xatol": 1e-5}).x)  # fmt: skip
    f = filtered(lag)
    g = gains(f)
    return lag, float(g[0]), float(g[1]), speeds - f * g


def process_noise(
    commands: np.ndarray,
    poses: np.ndarray,
    gains: tuple[float, float],
    dt_s: float,
    window_s: float = 0.1,
) -> ProcessNoise:
    """Fit the velocity noise to the kinematic model's errors over ``window_s``.

    Parameters
    ----------
    commands : (k, 2) the limited commands the wheels were given.
    poses : (k+1, 3) the true poses.
    gains : the command gains the estimators will predict with.
    dt_s : tick (s); window_s : the span of each prediction (s).
    """
    h = max(1, round(window_s / dt_s))
    starts = range(0, len(commands) - h + 1, max(1, h // 2))  # half-overlapping
    u = commands * np.asarray(gains)
    basis = np.empty((len(starts), 3))  # per window: dt * (ticks, sum v², sum w²)
    along = np.empty(len(starts))
    yaw = np.empty(len(starts))
    for i, s0 in enumerate(starts):
        seg = u[s0 : s0 + h]
        end = motion.roll_forward(poses[s0], seg, dt_s)
        d = poses[s0 + h] - end
        mid = poses[s0 + h // 2, 2]
        along[i] = d[0] * math.cos(mid) + d[1] * math.sin(mid)
        yaw[i] = motion.wrap_angle(float(d[2]))
        basis[i] = dt_s * np.array([h, float(seg[:, 0] @ seg[:, 0]), float(seg[:, 1] @ seg[:, 1])])
    fit_along, _ = nnls(basis, along**2)
    fit_yaw, _ = nnls(basis, yaw**2)
    pred_along = np.maximum(basis @ fit_along, MIN_FLOOR * h * dt_s)
    pred_yaw = np.maximum(basis @ fit_yaw, MIN_FLOOR * h * dt_s)
    return ProcessNoise(
        alphas=(float(fit_along[1]), float(fit_along[2]), float(fit_yaw[1]), float(fit_yaw[2])),
        q_xy_m2_per_s=max(float(fit_along[0]), MIN_FLOOR),
        q_yaw_rad2_per_s=max(float(fit_yaw[0]), MIN_FLOOR),
        window_s=h * dt_s,
        windows=len(starts),
        consistency=(
            float(np.sum(along**2) / np.sum(pred_along)),
            float(np.sum(yaw**2) / np.sum(pred_yaw)),
        ),
    )


def quiet_plant(plant: PlantConfig) -> PlantConfig:
    """``plant`` with its disturbance off (a smooth rig floor)."""
    return dataclasses.replace(plant, disturbance_speed_rel=0.0, disturbance_curvature_per_m=0.0)


def calibrate(
    cfg: RunConfig,
    runs: int = 5,
    side_m: float = 4.0,
    *,
    repeats: int = STEP_REPEATS,
    quiet: bool = False,
    window_s: float = NOISE_WINDOW_S,
) -> Calibration:
    """The step-response test, then UMBMark with the lag it measured, on the configured robot.

    Parameters
    ----------
    cfg : RunConfig
        The robot (nominal geometry, limits) and ``[remote]``: step, E_d, E_b,
        slip, seed and plant (with its disturbance, unless ``quiet``).
    runs : int
        UMBMark's squares each way.
    side_m : float
        Side of the square by odometry (m).
    repeats : int
        Times the step test is driven (the disturbance averages out over them).
    quiet : bool
        Turn the plant's disturbance off for the whole calibration.
    window_s : float
        The span the process noise is fitted over (s): the feedback delay.
    """
    if runs < 1 or repeats < 1:
        raise ValueError(f"runs and repeats must be >= 1, got {runs}, {repeats}")
    if not side_m > 0:
        raise ValueError(f"side_m must be > 0, got {side_m}")
    # pybullet loads (and greets on stderr) only when the robot runs, as in tp-remote.
    from remote_site.sim import RobotSim

    rc = cfg.remote
    plant = quiet_plant(rc.plant_config) if quiet else rc.plant_config
    # The seed's streams as remote_site.loop.make_sim and the loop use them:
    # the slip is the second, the plant's disturbance the third.
    seeds = np.random.SeedSequence(rc.seed).spawn(3)
    with RobotSim(
        cfg.robot,
        rc.dt_s,
        wheel_diameter_ratio=rc.wheel_diameter_ratio,
        wheelbase_scale=rc.wheelbase_scale,
        plant=plant,
        rng=np.random.default_rng(seeds[2]),
    ) as sim:
        odom = Odometer(cfg.robot, rc.wheel_slip_std, np.random.default_rng(seeds[1]))
        commands, poses, scale = run_steps(
            sim, odom, cfg.robot, step_schedule(cfg.robot, rc.dt_s, repeats)
        )
        speeds = body_speeds(poses, rc.dt_s)
        half_track = 0.5 * cfg.robot.track_width_m
        lag, g_v, g_w, res = fit_response(commands, speeds, rc.dt_s, half_track)
        # The squares' driver stops for the lag just measured (umbmark._Driver).
        cw, ccw = drive_squares(sim, odom, cfg.robot, runs, side_m, lag_s=lag)
    std = (float(np.std(res[:, 0])), float(np.std(res[:, 1])))
    response = StepResponse(lag, g_v, g_w, std[0], std[1], scale, len(commands))
    return Calibration(
        umbmark=analyse(cw, ccw, side_m, cfg.robot, radius_scale=scale),
        response=response,
        noise=process_noise(commands, poses, (scale, g_w), rc.dt_s, window_s),
        quiet=quiet,
    )


def true_values(cfg: RunConfig) -> dict[str, float]:
    """What the simulated robot really is, for the report's comparison."""
    rc = cfg.remote
    s = rc.plant_config.wheel_radius_scale
    return {
        "e_d": rc.wheel_diameter_ratio,
        "e_b": rc.wheelbase_scale,
        "lag_s": rc.plant_config.wheel_lag_s,
        "linear_gain": s,
        "angular_gain": s / rc.wheelbase_scale,
        "radius_scale": s,
    }


def report(cal: Calibration, cfg: RunConfig) -> str:
    """The calibration as a table for the console (millimetres where a person reads them)."""
    rc = cfg.remote
    truth = true_values(cfg)
    u, r, q = cal.umbmark, cal.response, cal.noise
    (xc, yc), (xa, ya) = u.cg_cw_m, u.cg_ccw_m
    lines = [
        f"tp-calibrate: plant {rc.plant!r}{' (disturbance off)' if cal.quiet else ''}, "
        f"{rc.rate_hz:g} Hz, simulated time",
        f"step response: {r.ticks} ticks ({r.ticks / rc.rate_hz:g} s), "
        f"UMBMark: {u.side_m:g} m square, {len(u.cw_m)} runs each way",
        f"centres of gravity: cw ({xc * 1e3:.1f}, {yc * 1e3:.1f}) mm, "
        f"ccw ({xa * 1e3:.1f}, {ya * 1e3:.1f}) mm",
        f"{'':24s}{'measured':>12s}{'simulated':>12s}   error",
    ]

    def row(name: str, est: float, true: float, err: str) -> None:
        lines.append(f"{name:24s}{est:12.5f}{true:12.5f}   {err}")

    g = u.estimate
    row("E_d", g.e_d, truth["e_d"], f"{relative_error(g.e_d, truth['e_d']):.1%} of |E_d - 1|")
    row("E_b", g.e_b, truth["e_b"], f"{relative_error(g.e_b, truth['e_b']):.1%} of |E_b - 1|")
    for name, key, est in (
        ("lag tau (s)", "lag_s", r.lag_s),
        ("linear gain g_v", "linear_gain", r.linear_gain),
        ("angular gain g_w", "angular_gain", r.angular_gain),
        ("radius scale (path)", "radius_scale", r.radius_scale),
    ):
        true = truth[key]
        row(name, est, true, f"{abs(est - true) / true:.2%}" if true > 0 else "")
    lines += [
        f"residual std per tick: linear {r.linear_residual_std_mps:.3e} m/s, "
        f"angular {r.angular_residual_std_radps:.3e} rad/s",
        f"velocity noise over {q.window_s:g} s windows ({q.windows} fitted), "
        "S_v = a1 v^2 + a2 w^2, S_w = a3 v^2 + a4 w^2:",
        "  a1 = {:.3e} s, a2 = {:.3e} m^2 s, a3 = {:.3e} s/m^2, a4 = {:.3e} s".format(*q.alphas),
        f"  floor q_xy_m2_per_s = {q.q_xy_m2_per_s:.3e}, "
        f"q_yaw_rad2_per_s = {q.q_yaw_rad2_per_s:.3e}",
        f"  squared errors over fitted variances: along {q.consistency[0]:.2f}, "
        f"yaw {q.consistency[1]:.2f} (1: consistent)",
    ]
    return "\n".join(lines)


def calibration_toml(cal: Calibration, cfg: RunConfig) -> str:
    """The calibration file: a fragment of the run configuration, ``[estimator]`` keys only."""
    u, r, q = cal.umbmark, cal.response, cal.noise
    rc = cfg.remote
    return "\n".join(
        [
            "# Written by tp-calibrate; load it with [estimator] calibration = FILE.",
            f"# Robot: plant {rc.plant!r}{' (disturbance off)' if cal.quiet else ''}, "
            f"seed {rc.seed}, {len(u.cw_m)} UMBMark runs each way on a {u.side_m:g} m square.",
            f"# UMBMark: E_d = {u.estimate.e_d:.6f}, E_b = {u.estimate.e_b:.6f} (corrected "
            f"wheels {u.estimate.left_diameter_m * 1e3:.3f} / "
            f"{u.estimate.right_diameter_m * 1e3:.3f} mm, wheelbase "
            f"{u.estimate.wheelbase_m * 1e3:.3f} mm); radius scale {r.radius_scale:.6f}.",
            f"# The kinematic model's errors over {q.window_s:g} s windows of the step test, "
            "fitted as velocity",
            "# noise (Q = floor + G M G^T; [estimator] velocity_noise in config/default.toml);",
            f"# squared error over fitted variance: along {q.consistency[0]:.2f}, "
            f"yaw {q.consistency[1]:.2f}.",
            f"# Step-response gains: g_v = {r.linear_gain:.6f}, g_w = {r.angular_gain:.6f}; "
            "the linear gain below is",
            "# the radius scale (path lengths), the same settled gain without the floor's "
            "disturbance in it.",
            "[estimator]",
            f"q_xy_m2_per_s = {q.q_xy_m2_per_s:.6e}",
            f"q_yaw_rad2_per_s = {q.q_yaw_rad2_per_s:.6e}",
            "velocity_noise = [{}]".format(", ".join(f"{a:.6e}" for a in q.alphas)),
            f"command_gains = [{r.radius_scale:.6f}, {r.angular_gain:.6f}]",
            "",
            "[estimator.dynamics]",
            'source = "calibration"',
            f"lag_s = {r.lag_s:.6f}",
            f"linear_gain = {r.radius_scale:.6f}",
            f"angular_gain = {r.angular_gain:.6f}",
            "",
        ]
    )


def write_atomically(path: Path, text: str, *, force: bool) -> None:
    """Write ``text`` to ``path`` all at once: a reader sees the old file or the new.

    Raises
    ------
    FileExistsError
        ``path`` exists and ``force`` is false (checked atomically).
    """
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent or Path("."))
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        if force:
            os.replace(tmp, path)
        else:
            # A hard link fails if the name exists, where a rename would replace it.
            os.link(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``tp-calibrate``."""
    parser = argparse.ArgumentParser(
        prog="tp-calibrate",
        description="Calibrate the simulated robot (UMBMark, step response, Q) and write "
        "a calibration file for [estimator] calibration.",
    )
    parser.add_argument("--config", metavar="FILE", help="run configuration (TOML)")
    parser.add_argument("--runs", type=int, default=5, help="UMBMark squares each way (default 5)")
    parser.add_argument("--side-m", type=float, default=4.0, help="side of the square (m)")
    parser.add_argument("--step-repeats", type=int, default=STEP_REPEATS,
                        help="times the 20 s step test is driven")  # fmt: skip
    parser.add_argument("--quiet-rig", action="store_true",
                        help="turn the plant's disturbance off (a smooth rig floor)")  # fmt: skip
    parser.add_argument("--out", metavar="FILE", default="calibration.toml",
                        help="calibration file to write (default calibration.toml)")  # fmt: skip
    parser.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    args = parser.parse_args(argv)
    if args.runs < 1 or args.step_repeats < 1 or not args.side_m > 0:
        print("tp-calibrate: --runs and --step-repeats must be >= 1, --side-m > 0", file=sys.stderr)
        return EXIT_USAGE
    out = Path(args.out)
    if out.exists() and not args.force:
        print(f"tp-calibrate: {out} exists (use --force to overwrite)", file=sys.stderr)
        return EXIT_USAGE
    try:
        cfg = with_task_room(load_config(args.config))
        # Checked before the minutes of calibrating, not after them.
        try:
            check_writable_dir(out.parent)
            if not out.parent.is_dir():
                raise FileError(f"{out.parent} does not exist")
        except FileError as exc:
            raise ConfigError("--out", str(out), exc.reason) from None
    except ConfigError as exc:
        print(f"tp-calibrate: {exc}", file=sys.stderr)
        return EXIT_USAGE
    cal = calibrate(cfg, args.runs, args.side_m, repeats=args.step_repeats, quiet=args.quiet_rig)
    print(report(cal, cfg), flush=True)
    try:
        write_atomically(out, calibration_toml(cal, cfg), force=args.force)
    except FileExistsError:
        print(f"tp-calibrate: {out} exists (use --force to overwrite)", file=sys.stderr)
        return EXIT_USAGE
    print(f"wrote {out}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
