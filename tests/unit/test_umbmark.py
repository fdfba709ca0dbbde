"""UMBMark: the error model, its inversion, and the driver on the real sim (the
errors recovered from full square runs: tests/soak/test_calibration_soak.py).

"Within 10 %" is of the error itself: ``|E_est - E_true| <= 0.1 |E_true - 1|`` for
both E_d and E_b (:func:`remote_site.umbmark.relative_error`).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from remote_site.calibrate import quiet_plant
from remote_site.odometry import Odometer
from remote_site.umbmark import (
    Errors,
    _Driver,
    first_order_errors,
    geometry,
    relative_error,
    solve_errors,
    square_return,
)
from tp_common.config import RobotConfig, RunConfig, load_config
from tp_common.model.robot import actual_geometry

SIDE_M = 4.0


@pytest.fixture(scope="module")
def cfg() -> RunConfig:
    return load_config()


def _true_errors(robot: RobotConfig, e_d: float, e_b: float, side_m: float) -> Errors:
    """Alpha and beta of a robot with E_d and E_b, from its geometry."""
    geo = actual_geometry(robot, wheel_diameter_ratio=e_d, wheelbase_scale=e_b)
    # A straight leg by odometry turns both wheels by side / r; a turn by odometry
    # of 90° really turns 90° / E_b.
    phi = side_m / robot.wheel_radius_m
    beta = phi * (geo.right_radius_m - geo.left_radius_m) / geo.track_width_m
    return Errors(0.5 * math.pi * (1.0 - 1.0 / e_b), beta)


def test_a_perfect_robot_returns_to_its_start() -> None:
    for clockwise in (True, False):
        assert square_return(Errors(0.0, 0.0), SIDE_M, clockwise=clockwise) == pytest.approx(
            (0.0, 0.0), abs=1e-12
        )


def test_first_order_forms_match_the_model_for_small_errors() -> None:
    truth = Errors(1e-4, -2e-4)
    cw = square_return(truth, SIDE_M, clockwise=True)
    ccw = square_return(truth, SIDE_M, clockwise=False)
    # Borenstein and Feng's signs: both clusters move against the errors.
    assert cw == pytest.approx((-2 * SIDE_M * 1e-4 + 2 * SIDE_M * 2e-4,) * 2, rel=0.01)
    est = first_order_errors(cw, ccw, SIDE_M)
    assert est.alpha_rad == pytest.approx(truth.alpha_rad, rel=0.01)
    assert est.beta_rad == pytest.approx(truth.beta_rad, rel=0.01)


@pytest.mark.parametrize(("e_d", "e_b"), [(1.005, 1.005), (0.995, 1.01), (1.01, 0.99)])
def test_the_model_is_inverted_exactly_where_first_order_is_not(
    cfg: RunConfig, e_d: float, e_b: float
) -> None:
    truth = _true_errors(cfg.robot, e_d, e_b, SIDE_M)
    cw = square_return(truth, SIDE_M, clockwise=True)
    ccw = square_return(truth, SIDE_M, clockwise=False)
    solved = solve_errors(cw, ccw, SIDE_M)
    assert solved.alpha_rad == pytest.approx(truth.alpha_rad, rel=1e-6)
    assert solved.beta_rad == pytest.approx(truth.beta_rad, rel=1e-6)
    g = geometry(solved, SIDE_M, cfg.robot)
    assert relative_error(g.e_d, e_d) < 0.002
    assert relative_error(g.e_b, e_b) < 1e-4
    # The corrected geometry keeps the nominal mean diameter, with the ratio E_d.
    assert g.right_diameter_m / g.left_diameter_m == pytest.approx(g.e_d)
    assert g.left_diameter_m + g.right_diameter_m == pytest.approx(4 * cfg.robot.wheel_radius_m)
    assert g.wheelbase_m == pytest.approx(e_b * cfg.robot.track_width_m, rel=1e-6)


def test_first_order_is_not_good_enough_for_this_robot(cfg: RunConfig) -> None:
    # Why the model is solved exactly: with E_d = 1.005 on a 0.42 m wheelbase the
    # closed forms miss E_b's error by more than 10 %.
    truth = _true_errors(cfg.robot, 1.005, 1.005, SIDE_M)
    cw = square_return(truth, SIDE_M, clockwise=True)
    ccw = square_return(truth, SIDE_M, clockwise=False)
    first = geometry(first_order_errors(cw, ccw, SIDE_M), SIDE_M, cfg.robot)
    assert relative_error(first.e_b, 1.005) > 0.1


def _legs_and_turn(cfg: RunConfig, lag_s: float) -> tuple[float, float, tuple[float, float]]:
    """A 1 m leg and a 90° left turn on the beam plant's lagging wheels (quiet floor,
    no slip), driven for ``lag_s``: the odometry's leg (m), turn (rad) and the
    encoders' wheel speeds at the end (rad/s)."""
    from remote_site.sim import RobotSim

    rc = cfg.remote
    plant = quiet_plant(rc.plants.beam)
    assert plant.wheel_lag_s > 0.1
    with RobotSim(cfg.robot, rc.dt_s, plant=plant) as sim:
        odom = Odometer(cfg.robot, 0.0, np.random.default_rng(0))
        odom.reset(sim.pose())
        drive = _Driver(sim, odom, cfg.robot, lag_s)
        drive.straight(1.0)
        leg = odom.distance_m
        drive.turn_to(0.5 * math.pi)
        return leg, odom.yaw_unwrapped_rad, (odom.wheel_left, odom.wheel_right)


def test_the_driver_stops_lagging_wheels_where_it_means_to(cfg: RunConfig) -> None:
    # UMBMark's model has each leg its side and each turn 90° by the odometry.
    lag = cfg.remote.plants.beam.wheel_lag_s
    leg, turn, wheels = _legs_and_turn(cfg, lag)
    assert leg == pytest.approx(1.0, abs=1e-3)
    assert turn == pytest.approx(0.5 * math.pi, abs=5e-4)
    assert max(map(abs, wheels)) < 2e-3
    # Closed on the odometry alone, the same wheels run on past the end.
    leg, turn, _ = _legs_and_turn(cfg, 0.0)
    assert leg > 1.01
