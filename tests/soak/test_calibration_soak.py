"""UMBMark and tp-calibrate on the real sim, the long runs: square runs of
4 m each way, and a calibration of the default (disturbed, slipping) robot.
Seconds each, in simulated time; outside the unit layer's inner loop
(``pytest -m unit``), which keeps the error model, its inversion, the driver
and a calibration of a quiet robot (tests/unit/test_umbmark.py,
tests/unit/test_calibrate.py).

"Within 10 %" is of the error itself: ``|E_est - E_true| <= 0.1 |E_true - 1|``
for both E_d and E_b (:func:`remote_site.umbmark.relative_error`).
"""

from __future__ import annotations

import dataclasses
import math

import pytest
from test_umbmark import SIDE_M

from remote_site.calibrate import calibrate, true_values
from remote_site.umbmark import relative_error, run_umbmark
from tp_common.config import RunConfig, load_config


@pytest.fixture(scope="module")
def cfg() -> RunConfig:
    return load_config()


def test_umbmark_recovers_the_simulated_errors(cfg: RunConfig) -> None:
    # The real algorithm on the real sim with the default errors and slip; two
    # runs each way instead of five to keep the test short (the runs differ by
    # the slip only, a few millimetres).
    result = run_umbmark(cfg, runs=2, side_m=SIDE_M)
    rc = cfg.remote
    assert relative_error(result.estimate.e_d, rc.wheel_diameter_ratio) <= 0.1
    assert relative_error(result.estimate.e_b, rc.wheelbase_scale) <= 0.1
    # The clusters sit where the model says, and the runs differ only a little.
    assert result.e_max_syst_m > 0.3
    spread = max(math.dist(p, result.cg_cw_m) for p in result.cw_m)
    assert spread < 0.05


def test_umbmark_recovers_errors_of_the_other_sign(cfg: RunConfig) -> None:
    remote = dataclasses.replace(
        cfg.remote, wheel_diameter_ratio=0.997, wheelbase_scale=0.99, wheel_slip_std=0.0
    )
    result = run_umbmark(dataclasses.replace(cfg, remote=remote), runs=1, side_m=SIDE_M)
    assert relative_error(result.estimate.e_d, 0.997) <= 0.1
    assert relative_error(result.estimate.e_b, 0.99) <= 0.1


def test_calibration_of_the_default_robot_is_within_10_percent() -> None:
    # The default config as it is: the beam plant's lagging wheels, small tyres,
    # the floor's disturbance and the wheels' slip. One run each way on a 2 m
    # square and one step test keep it to seconds; a small square is also the
    # better one here (the slip's random walk grows faster with the side than
    # the return errors do): over seeds 1 to 8 this reads E_b within 7.5 %, E_d
    # within 3.2 % and the lag within 8.5 %, and the default seed 2.8 %, 3.2 %
    # and 2.6 %.
    cfg = load_config()
    assert cfg.remote.plant == "beam" and cfg.remote.plant_config.disturbance_speed_rel > 0
    cal = calibrate(cfg, runs=1, side_m=2.0, repeats=1)
    truth = true_values(cfg)
    assert relative_error(cal.umbmark.estimate.e_b, truth["e_b"]) <= 0.1
    assert relative_error(cal.umbmark.estimate.e_d, truth["e_d"]) <= 0.1
    assert cal.response.lag_s == pytest.approx(truth["lag_s"], rel=0.1)
