"""Nothing a caller or a network hands an estimator leaves its state non-finite
or raises: bad lags, bad commands, absurd measurements and batches that do not
pair up are refused and counted, and the estimator goes on (issue 13's review)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from estimator.base import Estimator
from operator_site.estimators import ESTIMATORS, make_estimators
from tp_common.config import RunConfig
from tp_common.model.delays import ConstantDelay

#: Every registered estimator: one that joins the registry is tested here too.
ESTIMATOR_NAMES = tuple(ESTIMATORS)
DT_S = 0.002
LAG = 20


def _all(cfg: RunConfig, gate_chi2: float | None = None) -> dict[str, Estimator]:
    est_cfg = cfg.estimator
    if gate_chi2 is not None:
        est_cfg = dataclasses.replace(est_cfg, gate_chi2=gate_chi2)
    delay = ConstantDelay(LAG * DT_S)
    return make_estimators(est_cfg, np.zeros(3), DT_S, delay.cdf, ESTIMATOR_NAMES)


def _drive(est: Estimator, ticks: int = 60) -> None:
    for _ in range(ticks):
        est.predict(np.array([0.3, 0.1]), DT_S)


def _finite(est: Estimator) -> bool:
    return bool(np.all(np.isfinite(est.x)) and np.all(np.isfinite(est.P)))


@pytest.mark.parametrize("name", ESTIMATOR_NAMES)
def test_a_nan_or_non_number_lag_is_refused(cfg: RunConfig, name: str) -> None:
    est = _all(cfg)[name]
    _drive(est)
    z = est.estimate_at(0) if name != "measured" else np.zeros(3)
    assert est.update(z, float("nan")) is False  # type: ignore[arg-type]
    assert est.update(z, "3") is True or name == "measured"  # type: ignore[arg-type]
    assert est.stats.rejected_lag == 1
    assert _finite(est)


@pytest.mark.parametrize("name", ["ekf", "asekf", "asekf_pmf", "replay", "dead_reckoning"])
def test_a_fractional_lag_is_rounded_not_truncated(cfg: RunConfig, name: str) -> None:
    a, b = _all(cfg)[name], _all(cfg)[name]
    rng = np.random.default_rng(1)
    for _ in range(80):
        u = np.array([0.3, rng.normal(0.0, 0.5)])
        a.predict(u, DT_S)
        b.predict(u, DT_S)
    z = np.array([0.02, -0.01, 0.05])
    a.update(z, 10.6)  # type: ignore[arg-type]
    b.update(z, 11)
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-15)


@pytest.mark.parametrize("name", ESTIMATOR_NAMES)
@pytest.mark.parametrize("bad", [(np.nan, 0.0), (0.0, np.inf), (1e308, 0.0), (0.3, -500.0)])
def test_a_bad_command_is_refused_and_the_last_valid_one_holds(
    cfg: RunConfig, name: str, bad: tuple[float, float]
) -> None:
    est, ref = _all(cfg)[name], _all(cfg)[name]
    _drive(est)
    _drive(ref)
    est.predict(np.array(bad), DT_S)
    ref.predict(np.array([0.3, 0.1]), DT_S)  # the last valid command, as the gate keeps it
    assert est.stats.rejected_commands == 1
    assert _finite(est)
    np.testing.assert_allclose(est.x, ref.x, rtol=0, atol=1e-12)
    # Updates go on working afterwards: counted and fused, state finite.
    if name != "measured":
        fused_before = est.stats.updates
        assert est.update(est.estimate_at(5) + 0.001, 5)
        assert est.stats.updates == fused_before + 1 and _finite(est)


@pytest.mark.parametrize("name", ESTIMATOR_NAMES)
def test_a_batch_that_does_not_pair_up_is_refused_not_raised(cfg: RunConfig, name: str) -> None:
    est = _all(cfg)[name]
    _drive(est)
    newest_only = getattr(est, "fuses_newest_only", False)  # they take one of a batch
    z = np.zeros((2, 3))
    assert est.update_batch(z, [1, 2, 3]) == (1 if newest_only else 2)  # a lag too many
    assert est.stats.rejected_malformed == 1
    assert est.update_batch(np.zeros((3, 3)), [0], [7, 8]) == 1  # one lag: one pair
    assert est.stats.rejected_malformed == 3
    assert est.update_batch(np.zeros((2, 4)), [1, 2]) == 0  # not (x, y, yaw) rows
    assert est.update_batch([["a", "b", "c"]], [1]) == 0  # type: ignore[arg-type]
    assert _finite(est)


@pytest.mark.parametrize("name", ESTIMATOR_NAMES)
def test_an_absurd_finite_measurement_never_reaches_the_state(cfg: RunConfig, name: str) -> None:
    est = _all(cfg, gate_chi2=0.0)[name]  # the gate off: admission alone must hold
    _drive(est)
    for z in ([1e308, 0.0, 0.0], [0.0, -1e7, 0.0], [0.0, 0.0, 1e6]):
        assert est.update(np.array(z), 3) is False
    assert est.stats.rejected_nonfinite == 3
    assert _finite(est) and np.all(np.abs(est.x) < 10.0)


@pytest.mark.parametrize("name", ESTIMATOR_NAMES)
def test_a_batch_of_predictions_is_exactly_the_steps_one_at_a_time(
    cfg: RunConfig, name: str
) -> None:
    """``predict_batch`` (the live loop's batches of ticks) gives, bit for bit,
    the estimates and covariance of ``predict`` row by row, measurements
    between batches included, and admits commands the same way (an absurd or
    non-finite one is refused and the last valid one applied)."""
    one, batch = _all(cfg)[name], _all(cfg)[name]
    rng = np.random.default_rng(11)
    us = np.column_stack([rng.uniform(-0.5, 0.5, 400), rng.uniform(-0.5, 0.5, 400)])
    us[[37, 38, 201]] = [[np.nan, 0.0], [1e9, 0.1], [0.1, np.inf]]
    zs = np.cumsum(rng.normal(0, 1e-3, (400, 3)), axis=0)
    start = 0
    for stop in (1, 8, 9, 60, 61, 150, 250, 400):
        x_rows = []
        for u in us[start:stop]:
            one.predict(u, 0.002)
            x_rows.append(one.x)
        xs = batch.predict_batch(us[start:stop], 0.002)
        np.testing.assert_array_equal(xs, np.array(x_rows))
        for est in (one, batch):
            est.update(zs[stop - 1], 5, stop)
        start = stop
    np.testing.assert_array_equal(one.x, batch.x)
    np.testing.assert_array_equal(one.P, batch.P)
    assert one.stats.as_dict() == batch.stats.as_dict()
    assert batch.stats.rejected_commands == 3 and batch.stats.predicts == 400
