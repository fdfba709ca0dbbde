"""The AS-EKF's covariance never holds subnormal floats (on which the CPU's
arithmetic is 10-100x slower), whether it is stepped tick by tick or in the
live loop's batches."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from operator_site.estimators import make_estimators
from operator_site.paths import raster_path
from tp_common.config import load_config
from tp_common.model.delays import GammaDelay
from tp_common.model.plant import Plant
from tp_lab.offline import late_measurements, simulate_trajectory

DT = 1.0 / 500.0
#: The smallest normal double.
NORMAL_MIN = np.finfo(float).tiny
#: Table 1's raster up to the end of its second turn (the first leg, a quarter
#: turn in place, the step, another quarter turn).
TICKS = 6000


@pytest.fixture(scope="module")
def turning_run() -> tuple:
    """The raster's first leg and the turn in place at its end, on the beam
    plant, with gamma-delayed measurements: the turn is where position-heading
    cross-covariances decay geometrically towards zero."""
    cfg = load_config()
    raster = dataclasses.replace(cfg.operator.raster, leg_m=2.0, step_m=0.5, legs=2, linear_mps=0.3)
    rng = np.random.default_rng(1)
    commands = raster_path(raster, cfg.robot, DT).commands[:TICKS]
    plant = Plant(cfg.robot, cfg.remote.plant_config, DT, np.random.default_rng(2))
    traj = simulate_trajectory(commands, DT, rng, plant=plant)
    delay = GammaDelay(0.1, 0.02)
    arrivals = late_measurements(traj, delay, rng)
    return cfg, traj, arrivals, delay


@pytest.mark.parametrize("batch", [1, 5])
def test_no_subnormal_covariance_through_a_turn_in_place(turning_run: tuple, batch: int) -> None:
    cfg, traj, arrivals, delay = turning_run
    est = make_estimators(cfg.estimator, traj.truth[0], DT, delay.cdf, ["asekf"])["asekf"]
    k = len(traj.commands)
    worst = np.inf
    t = 1
    while t < k:
        b = min(batch, k - t)
        est.predict_batch(traj.commands[t - 1 : t - 1 + b], DT)
        t += b
        ev = [a for j in range(t - b, t) for a in arrivals[j]]
        if ev:
            zs = np.array([a.z for a in ev])
            est.update_batch(zs, [t - 1 - a.taken_tick for a in ev], [a.seq for a in ev])
        if t % 5 < b:
            P = np.abs(est._P)  # type: ignore[attr-defined]
            worst = min(worst, float(P[P > 0.0].min()))
    assert worst >= NORMAL_MIN, f"a covariance entry went subnormal: {worst:.3g}"
