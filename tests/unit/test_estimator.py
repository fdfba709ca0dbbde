"""Estimators: exact against a dense reference, robust to bad input, and better than
the EKF on late data by the margins the estimator issue asks for (the raster-run
comparisons, seconds each: tests/soak/test_estimator_raster_soak.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from estimator import (
    AsEkf,
    AsEkfPmf,
    DeadReckoning,
    Ekf,
    OnlinePmf,
    ReplayEkf,
    horizon_from_cdf,
    motion,
    pmf_from_cdf,
    pmf_from_samples,
)
from estimator.reference import DenseAsEkf
from tp_common.model.delays import ConstantDelay, GammaDelay, GaussianDelay

DT = 1.0 / 500.0
Q = motion.process_noise(1e-4, 1e-4, DT)
R = np.diag([3.58e-6, 3.58e-6, 1e-6])
P0 = np.diag([1e-4, 1e-4, 1e-4])


def _u(k: int) -> np.ndarray:
    return np.array([0.3 + 0.1 * np.sin(k / 30), 0.4 * np.cos(k / 50)])


def test_fast_asekf_equals_dense_reference_with_random_delays_drops_duplicates() -> None:
    """2,000 steps; 0-3 measurements a tick of random lag, some dropped, some twice."""
    rng = np.random.default_rng(3)
    N = 12
    x0 = np.array([0.1, -0.2, 0.3])
    fast, dense = (
        AsEkf(x0, P0=P0, Q=Q, R=R, horizon_steps=N),
        DenseAsEkf(x0, P0=P0, Q=Q, R=R, horizon_steps=N),
    )
    seq = 0
    recent: list[tuple[int, np.ndarray, int]] = []
    for k in range(2000):
        u = _u(k)
        fast.predict(u, DT)
        dense.predict(u, DT)
        recent = [(s, z, lag + 1) for s, z, lag in recent if lag + 1 <= N]
        for _ in range(rng.integers(0, 4)):
            lag = int(rng.integers(0, N + 1))
            z = dense.X[3 * lag : 3 * lag + 3] + rng.normal(0, 2e-3, 3)
            seq += 1
            if rng.random() < 0.2:
                continue  # dropped by the link
            assert fast.update(z, lag, seq)
            dense.update(z, lag)
            recent.append((seq, z, lag))
        if recent and rng.random() < 0.3:  # a duplicate of a recent one
            s, z, lag = recent[int(rng.integers(len(recent)))]
            assert not fast.update(z, lag, s)
    X, P = fast.augmented()
    np.testing.assert_allclose(X, dense.X, atol=1e-9)
    np.testing.assert_allclose(P, dense.P, atol=1e-9)
    assert fast.stats.duplicates > 0
    np.testing.assert_array_equal(P, P.T)


def test_batch_update_equals_sequential_updates() -> None:
    rng = np.random.default_rng(5)
    a, b = (
        AsEkf(np.zeros(3), P0=P0, Q=Q, R=R, horizon_steps=20),
        AsEkf(np.zeros(3), P0=P0, Q=Q, R=R, horizon_steps=20),
    )
    for k in range(200):
        a.predict(_u(k), DT)
        b.predict(_u(k), DT)
        lags = [int(v) for v in rng.integers(0, 21, size=int(rng.integers(0, 4)))]
        zs = np.array([a.estimate_at(lag) + rng.normal(0, 2e-3, 3) for lag in lags]).reshape(-1, 3)
        assert a.update_batch(zs, lags) == len(lags)
        for z, lag in zip(zs, lags, strict=True):
            b.update(z, lag)
    Xa, Pa = a.augmented()
    Xb, Pb = b.augmented()
    np.testing.assert_allclose(Xa, Xb, atol=1e-9)
    np.testing.assert_allclose(Pa, Pb, atol=1e-12)


def test_out_of_order_arrivals_give_the_same_estimate() -> None:
    """Measurements of one tick fused in any order end at the same estimate."""
    rng = np.random.default_rng(8)
    zs = rng.normal(0, 2e-3, (3, 3))
    lags = [2, 9, 5]
    results = []
    for order in ([0, 1, 2], [2, 0, 1]):
        f = AsEkf(np.zeros(3), P0=P0, Q=Q, R=R, horizon_steps=10)
        for k in range(10):
            f.predict(_u(k), DT)
        for i in order:
            f.update(zs[i], lags[i])
        results.append(f.augmented())
    np.testing.assert_allclose(results[0][0], results[1][0], atol=1e-12)
    np.testing.assert_allclose(results[0][1], results[1][1], atol=1e-15)


@pytest.mark.parametrize(
    "make",
    [
        lambda: AsEkf(np.zeros(3), P0=P0, Q=Q, R=R, horizon_steps=5, gate_chi2=30.0),
        lambda: AsEkfPmf(np.zeros(3), P0=P0, Q=Q, R=R, pmf=np.ones(6), gate_chi2=30.0),
        lambda: ReplayEkf(np.zeros(3), P0=P0, Q=Q, R=R, horizon_steps=5, dt_s=DT, gate_chi2=30.0),
        lambda: DeadReckoning(np.zeros(3), horizon_steps=5, dt_s=DT),
        lambda: Ekf(np.zeros(3), P0=P0, Q=Q, R=R),
    ],
    ids=["asekf", "asekf_pmf", "replay", "dead_reckoning", "ekf"],
)
def test_bad_measurements_are_refused_and_counted(make) -> None:  # type: ignore[no-untyped-def]
    f = make()
    for k in range(8):
        f.predict(_u(k), DT)
    before = f.x
    assert not f.update(np.array([np.nan, 0.0, 0.0]), 1)
    assert not f.update(np.array([0.0, np.inf, 0.0]), 1)
    assert f.stats.rejected_nonfinite == 2
    if f.max_lag is not None:
        assert not f.update(np.zeros(3), f.max_lag + 1)
        assert f.stats.rejected_lag == 1
    np.testing.assert_array_equal(f.x, before)
    assert f.update(f.x, 0, seq=7)
    assert not f.update(f.x, 0, seq=7)  # a duplicate is applied once
    assert f.stats.duplicates == 1 and f.stats.updates == 1


@pytest.mark.parametrize(
    "make",
    [
        lambda: AsEkf(np.zeros(3), P0=P0, Q=Q, R=R, horizon_steps=5, gate_chi2=30.0),
        lambda: AsEkfPmf(np.zeros(3), P0=P0, Q=Q, R=R, pmf=np.ones(6), gate_chi2=30.0),
        lambda: ReplayEkf(np.zeros(3), P0=P0, Q=Q, R=R, horizon_steps=5, dt_s=DT, gate_chi2=30.0),
    ],
    ids=["asekf", "asekf_pmf", "replay"],
)
def test_gate_rejects_outliers(make) -> None:  # type: ignore[no-untyped-def]
    f = make()
    for k in range(50):
        f.predict(_u(k), DT)
        f.update(f.estimate_at(2) + 1e-3, 2)
    assert f.stats.rejected_gate == 0  # good measurements pass
    x = f.x
    assert not f.update(f.estimate_at(2) + np.array([0.5, 0.0, 0.0]), 2)  # 50 cm off
    assert f.stats.rejected_gate == 1 and f.stats.last_nis > 30.0
    np.testing.assert_array_equal(f.x, x)


def test_delay_pmfs_from_models() -> None:
    rate = 500.0
    for model in (ConstantDelay(0.1), GammaDelay(0.1, 0.02), GaussianDelay(0.1, 0.01)):
        N = horizon_from_cdf(model.cdf, rate)
        p = pmf_from_cdf(model.cdf, rate, N)
        assert p.shape == (N + 1,) and p.sum() == pytest.approx(1.0)
        assert float(np.arange(N + 1) @ p) / rate == pytest.approx(model.mean_s, abs=1e-3)
    assert horizon_from_cdf(ConstantDelay(0.1).cdf, rate) == 50
    g = GammaDelay(0.1, 0.02)
    q999 = stats.gamma.ppf(0.999, g.shape, scale=g.scale_s)  # 0.175 s
    assert horizon_from_cdf(g.cdf, rate) == math.ceil(q999 * rate - 0.5)
    rng = np.random.default_rng(0)
    samples = np.array([round(GammaDelay(0.1, 0.02).sample(rng) * rate) for _ in range(20000)])
    emp = pmf_from_samples(samples, 100)
    exact = pmf_from_cdf(GammaDelay(0.1, 0.02).cdf, rate, 100)
    assert np.abs(np.cumsum(emp) - np.cumsum(exact)).max() < 0.015


def test_online_pmf_learns_and_follows_a_changing_delay() -> None:
    rng = np.random.default_rng(2)
    pmf = OnlinePmf(100, forgetting=0.995)
    for _ in range(3000):
        pmf.observe(round(rng.normal(50, 3)))
    assert abs(float(np.arange(101) @ pmf.pmf) - 50) < 1.0
    for _ in range(3000):
        pmf.observe(round(rng.normal(20, 3)))
    assert abs(float(np.arange(101) @ pmf.pmf) - 20) < 1.0


def test_gate_does_not_lock_the_filter_out_for_good() -> None:
    """The robot is carried 1 m away: every measurement fails the gate at first,
    then the gate opens and the filter follows it again."""
    f = AsEkf(np.zeros(3), P0=P0, Q=Q, R=R, horizon_steps=5, gate_chi2=30.0)
    u = np.zeros(2)
    for _ in range(50):
        f.predict(u, DT)
        f.update(np.zeros(3), 0)
    moved = np.array([1.0, 0.0, 0.0])
    for _ in range(400):
        f.predict(u, DT)
        f.update(moved, 0)
    assert f.stats.rejected_gate >= 100 and f.stats.gate_recoveries >= 1
    assert np.hypot(*(f.x[:2] - moved[:2])) < 0.005


def test_closed_form_nis_matches_a_linear_solve() -> None:
    from estimator.base import nis3

    rng = np.random.default_rng(3)
    for _ in range(500):
        a = rng.normal(size=(3, 3))
        S = a @ a.T + 1e-6 * np.eye(3)
        y = rng.normal(size=3)
        assert nis3(y, S) == pytest.approx(float(y @ np.linalg.solve(S, y)), rel=1e-8)
    assert nis3(np.ones(3), np.zeros((3, 3))) == math.inf


def _residual31(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return motion.residual(a.ravel(), b.ravel()).reshape(3, 1)


def test_the_baseline_ekf_is_filterpys_ekf_with_the_unicycle_model() -> None:
    """The baseline's plain-float steps (estimator.ekf3) against filterpy's
    ExtendedKalmanFilter given the same model: the same estimates and
    covariances over 3,000 ticks of turning, with a measurement most ticks."""
    from filterpy.kalman import ExtendedKalmanFilter

    class Reference(ExtendedKalmanFilter):  # type: ignore[misc]
        def predict_x(self, u: object = 0) -> None:
            self.x = motion.step(self.x.reshape(3), self.u_now, DT).reshape(3, 1)

    rng = np.random.default_rng(11)
    x0 = np.array([0.2, -0.1, 3.0])
    ref = Reference(dim_x=3, dim_z=3)
    ref.x, ref.P, ref.Q, ref.R = x0.reshape(3, 1).copy(), P0.copy(), Q.copy(), R.copy()
    ekf = Ekf(x0, P0=P0, Q=Q, R=R)
    for k in range(3000):
        u = _u(k)
        ref.u_now = u
        ref.F = motion.jacobian(ref.x.reshape(3), u, DT)
        ref.predict()
        ekf.predict(u, DT)
        if rng.random() < 0.8:
            z = ekf.x + rng.normal(0, [2e-3, 2e-3, 1e-3])
            ref.update(z.reshape(3, 1), lambda _x: np.eye(3), lambda x: x, residual=_residual31)
            ekf.update(z, 0)
        np.testing.assert_allclose(ekf.x, ref.x.ravel(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(ekf.P, ref.P, rtol=1e-7, atol=1e-15)
