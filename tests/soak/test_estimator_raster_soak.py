"""The estimators compared on the raster run (9000 ticks each, every
estimator run on its own): with a known lag the AS-EKF matches the replay and
beats the EKF, and the pmf mode, from the delay model or learned online, comes
close to the replay under an uncertain delay. Seconds each: outside the unit
layer's inner loop (``pytest -m unit``), which keeps the filters' own checks
(tests/unit/test_estimator.py) and the loop's AS-EKF against the EKF
(tests/unit/test_operator_loop.py)."""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest
from test_estimator import DT

from operator_site.estimators import make_estimators
from operator_site.metrics import pose_errors
from operator_site.paths import raster_path
from tp_common.config import load_config
from tp_common.model.delays import make_delay
from tp_lab.offline import late_measurements, run_estimators, simulate_trajectory

#: The estimators of the raster runs; only ``asekf_pmf`` reads ``pmf_source``.
RASTER_NAMES = ("ekf", "asekf", "asekf_pmf", "replay", "dead_reckoning")


@functools.cache
def _raster_error(
    delay_model: str, mean_s: float, std_s: float, pmf_source: str, name: str
) -> float:
    """One estimator's RMSE (mm) on the raster run with this delay. Each is run
    on its own and kept: an estimator gives the same estimates alone or with the
    others (tests/unit/test_experiment.py), and tests that share a run (the gamma
    delay's replay) compute it once."""
    cfg = load_config()
    cfg = dataclasses.replace(
        cfg, estimator=dataclasses.replace(cfg.estimator, pmf_source=pmf_source)
    )
    rng = np.random.default_rng(1234)
    path = raster_path(cfg.operator.raster, cfg.robot, DT)
    traj = simulate_trajectory(path.commands[:9000], DT, rng)
    delay = make_delay(delay_model, mean_s, std_s)
    arrivals = late_measurements(traj, delay, rng)
    est = make_estimators(cfg.estimator, traj.truth[0], DT, delay.cdf, [name])
    tracks = run_estimators(est, traj, arrivals)
    return float(pose_errors(tracks[name], traj.truth)["rmse_mm"])


def _raster_errors(
    delay_model: str,
    mean_s: float,
    std_s: float,
    pmf_source: str = "model",
    names: tuple[str, ...] = RASTER_NAMES,
) -> dict[str, float]:
    """The RMSE (mm) of each of ``names`` on the raster run with this delay."""
    return {
        n: _raster_error(delay_model, mean_s, std_s, pmf_source if n == "asekf_pmf" else "model", n)
        for n in names
    }


@pytest.fixture(scope="module")
def certain() -> dict[str, float]:
    return _raster_errors("constant", 0.1, 0.0)


def test_known_lag_asekf_matches_replay_and_beats_ekf(certain: dict[str, float]) -> None:
    """Raster run, certain delay of 50 steps."""
    assert certain["ekf"] > 15.0  # about v * delay: the lag is visible
    assert abs(certain["asekf"] - certain["replay"]) <= 0.02 * certain["replay"]
    assert certain["asekf"] < 0.15 * certain["ekf"]
    assert certain["dead_reckoning"] < certain["ekf"]


@pytest.mark.parametrize(("model", "std_s"), [("gamma", 0.02), ("gaussian", 0.01)])
def test_pmf_mode_is_close_to_replay_under_uncertain_delay(model: str, std_s: float) -> None:
    e = _raster_errors(model, 0.1, std_s, names=("ekf", "asekf", "asekf_pmf", "replay"))
    assert e["asekf_pmf"] <= 1.2 * e["replay"], e
    assert e["asekf"] < 0.15 * e["ekf"], e
    assert math.isfinite(e["asekf_pmf"])


def test_pmf_learned_online_is_as_good_as_the_model() -> None:
    """The delay model unknown: the pmf is learned from stamped arrivals."""
    e = _raster_errors("gamma", 0.1, 0.02, pmf_source="online", names=("asekf_pmf", "replay"))
    assert e["asekf_pmf"] <= 1.2 * e["replay"], e
