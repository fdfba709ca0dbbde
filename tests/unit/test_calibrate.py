"""tp-calibrate in process, in simulated time: it recovers a plant's known lag,
gains, E_d and E_b on a quiet floor (on the default, disturbed and slipping one:
tests/soak/test_calibration_soak.py), and its file loads through
``[estimator] calibration``.

"Within 10 %" of E_d and E_b is of the error itself (as in test_umbmark.py):
``|E_est - E_true| <= 0.1 |E_true - 1|``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from remote_site.calibrate import (
    Calibration,
    body_speeds,
    calibrate,
    calibration_toml,
    fit_response,
    process_noise,
    true_values,
)
from remote_site.umbmark import relative_error
from tp_common.config import ConfigError, RunConfig, load_config

pytestmark = pytest.mark.unit


def _known_robot() -> RunConfig:
    """The beam plant on a quiet floor, no slip, and errors of a few per cent."""
    cfg = load_config()
    plant = dataclasses.replace(
        cfg.remote.plants.beam, disturbance_speed_rel=0.0, disturbance_curvature_per_m=0.0
    )
    remote = dataclasses.replace(
        cfg.remote,
        plant="beam",
        wheel_diameter_ratio=1.01,
        wheelbase_scale=1.02,
        wheel_slip_std=0.0,
        plants=dataclasses.replace(cfg.remote.plants, beam=plant),
    )
    return dataclasses.replace(cfg, remote=remote)


@pytest.fixture(scope="module")
def known() -> tuple[RunConfig, Calibration]:
    cfg = _known_robot()
    # One run each way on a 2 m square and one step test keep this to seconds.
    return cfg, calibrate(cfg, runs=1, side_m=2.0, repeats=1)


def test_calibration_recovers_the_known_plant(known: tuple[RunConfig, Calibration]) -> None:
    cfg, cal = known
    truth = true_values(cfg)
    assert cal.response.lag_s == pytest.approx(truth["lag_s"], rel=0.1)
    assert cal.response.linear_gain == pytest.approx(truth["linear_gain"], rel=0.01)
    assert cal.response.angular_gain == pytest.approx(truth["angular_gain"], rel=0.01)
    # Without the tyres' scale the squares would read E_b / s: far off; with it,
    # on a quiet floor without slip, nothing random is left and the errors are
    # recovered to a few per cent of themselves (0.04 % and 0.1 % when written).
    assert relative_error(truth["e_b"] / truth["radius_scale"], truth["e_b"]) > 1.0
    assert relative_error(cal.umbmark.estimate.e_b, truth["e_b"]) <= 0.02
    assert relative_error(cal.umbmark.estimate.e_d, truth["e_d"]) <= 0.02
    # A quiet floor leaves little unexplained: a few mm/s per tick.
    assert 0 < cal.response.linear_residual_std_mps < 0.02
    assert cal.noise.q_xy_m2_per_s > 0 and cal.noise.q_yaw_rad2_per_s > 0


def test_the_fit_recovers_a_synthetic_first_order_response() -> None:
    dt, lag, g = 0.002, 0.12, np.array([0.95, 0.9])
    u = np.zeros((4000, 2))
    u[500:2000, 0], u[2500:3500, 1] = 0.4, -0.5
    a = np.exp(-dt / lag)
    y = np.zeros_like(u)
    prev = np.zeros(2)
    for k in range(len(u)):
        prev = a * prev + (1 - a) * g * u[k]
        y[k] = prev
    fit_lag, gv, gw, res = fit_response(u, y, dt, 0.21)
    assert fit_lag == pytest.approx(lag, rel=1e-3)
    assert (gv, gw) == pytest.approx(tuple(g), rel=1e-4)
    assert np.max(np.abs(res)) < 1e-4


def test_the_noise_fit_recovers_known_velocity_noise() -> None:
    """A robot whose speeds carry white noise of known densities (linear
    a1 v², yaw rate a4 w²), driven through steps: the fit over 0.1 s windows
    finds both within 25 %, nothing where there is none, and the errors
    consistent with it."""
    from estimator import motion

    dt, a1, a4 = 0.002, 4e-3, 2e-3
    rng = np.random.default_rng(8)
    u = np.zeros((60000, 2))
    u[:30000, 0] = np.repeat(rng.choice([0.0, 0.25, 0.5], 30), 1000)
    u[30000:, 1] = np.repeat(rng.choice([0.0, -0.5, 0.5], 30), 1000)
    poses = np.zeros((len(u) + 1, 3))
    for k in range(len(u)):
        v = u[k, 0] * (1 + rng.normal(0.0, np.sqrt(a1 / dt)))
        w = u[k, 1] * (1 + rng.normal(0.0, np.sqrt(a4 / dt)))
        poses[k + 1] = motion.step(poses[k], np.array([v, w]), dt)
    q = process_noise(u, poses, (1.0, 1.0), dt, 0.1)
    assert q.alphas[0] == pytest.approx(a1, rel=0.25)
    assert q.alphas[3] == pytest.approx(a4, rel=0.25)
    assert q.alphas[1] < 0.1 * a1 and q.alphas[2] < 0.1 * a4
    assert q.consistency == pytest.approx((1.0, 1.0), abs=0.2)


def test_body_speeds_invert_the_motion_model() -> None:
    from estimator import motion

    x = np.zeros((101, 3))
    for k in range(100):
        x[k + 1] = motion.step(x[k], np.array([0.3, 0.4]), 0.01)
    assert body_speeds(x, 0.01) == pytest.approx(np.tile([0.3, 0.4], (100, 1)), abs=1e-9)


def test_the_calibration_file_sets_the_estimator(
    known: tuple[RunConfig, Calibration], tmp_path: Path
) -> None:
    cfg, cal = known
    (tmp_path / "cal.toml").write_text(calibration_toml(cal, cfg))
    run = tmp_path / "run.toml"
    # Relative to the run config's directory, not the working directory.
    run.write_text('[estimator]\ncalibration = "cal.toml"\n')
    loaded = load_config(run).estimator
    assert loaded.calibration == str((tmp_path / "cal.toml").resolve())
    assert loaded.q_xy_m2_per_s == pytest.approx(cal.noise.q_xy_m2_per_s, rel=1e-5)
    assert loaded.q_yaw_rad2_per_s == pytest.approx(cal.noise.q_yaw_rad2_per_s, rel=1e-5)
    assert loaded.dynamics.source == "calibration"
    assert loaded.dynamics.lag_s == pytest.approx(cal.response.lag_s, rel=1e-5)
    assert loaded.velocity_noise == pytest.approx(cal.noise.alphas, rel=1e-5)
    assert loaded.command_gains == pytest.approx(
        (cal.response.radius_scale, cal.response.angular_gain), rel=1e-5
    )
    # The settled linear gain is the radius scale, measured without the floor's pull.
    assert loaded.dynamics.linear_gain == pytest.approx(cal.response.radius_scale, rel=1e-5)
    assert loaded.dynamics.angular_gain == pytest.approx(cal.response.angular_gain, rel=1e-5)
    default = load_config().estimator
    assert default.calibration == "" and default.dynamics.source != "calibration"


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[remote]\nrate_hz = 100.0\n", "remote.rate_hz"),
        ("q_xy_m2_per_s = 1.0\n", "q_xy_m2_per_s"),
        ('[estimator]\ncalibration = "other.toml"\n', "estimator.calibration"),
        ("[estimator]\nq_xy_m2_per_s = -1.0\n", "estimator.q_xy_m2_per_s"),
        ("[estimator.dynamics]\nbogus = 1\n", "estimator.dynamics.bogus"),
        ("[estimator\n", "estimator.calibration"),
    ],
)
def test_a_bad_calibration_file_is_a_config_error(tmp_path: Path, text: str, key: str) -> None:
    (tmp_path / "cal.toml").write_text(text)
    run = tmp_path / "run.toml"
    run.write_text('[estimator]\ncalibration = "cal.toml"\n')
    with pytest.raises(ConfigError) as exc:
        load_config(run)
    assert exc.value.key == key
    assert len(str(exc.value).splitlines()) == 1


def test_a_missing_calibration_file_is_a_config_error(tmp_path: Path) -> None:
    run = tmp_path / "run.toml"
    run.write_text('[estimator]\ncalibration = "nowhere.toml"\n')
    with pytest.raises(ConfigError, match=r"estimator\.calibration"):
        load_config(run)
