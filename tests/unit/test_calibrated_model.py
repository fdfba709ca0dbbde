"""The estimators' calibrated model: process noise from velocity noise through the
motion Jacobian (Q = floor + G M Gᵀ), and gains on the commands."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimator import AsEkf, Ekf, motion
from operator_site.estimators import KINEMATIC, make_estimators
from tp_common.config import parse_config

DT = 1.0 / 500.0
R = np.diag([3.58e-6, 3.58e-6, 1e-6])
P0 = np.diag([1e-6, 1e-6, 1e-6])


def test_velocity_noise_is_the_command_jacobian_times_m_times_its_transpose() -> None:
    """The closed form equals ``G M Gᵀ`` with ``G`` the numerical Jacobian of the
    step with respect to the command, at headings all round and turning."""
    q = motion.process_noise(1e-4, 2e-4, DT)
    alphas = (9e-4, 2e-4, 2.5e-3, 4e-3)
    for yaw, u in [(0.0, (0.3, 0.0)), (0.7, (0.3, 0.4)), (-2.9, (-0.5, 1.2)), (3.1, (0.0, 0.5))]:
        ua = np.array(u)
        x = np.array([0.0, 0.0, yaw])
        eps = 1e-5  # central differences: exact up to eps² terms and rounding
        G = np.column_stack(
            [(motion.step(x, ua + e, DT) - motion.step(x, ua - e, DT)) / (2 * eps)
             for e in np.eye(2) * eps]
        )  # fmt: skip
        v2, w2 = ua[0] ** 2, ua[1] ** 2
        M = np.diag([alphas[0] * v2 + alphas[1] * w2, alphas[2] * v2 + alphas[3] * w2]) / DT
        got = motion.velocity_noise(q, yaw, ua, DT, alphas)
        np.testing.assert_allclose(got, q + G @ M @ G.T, rtol=1e-6, atol=1e-18)
        assert np.allclose(got, got.T)
        assert np.all(np.linalg.eigvalsh(got) > 0)
    # At rest there is none: the floor alone.
    rest = motion.velocity_noise(q, 0.3, np.array([0.0, 0.0]), DT, alphas)
    np.testing.assert_array_equal(rest, q)


def test_along_the_heading_it_grows_by_the_density_times_the_tick() -> None:
    q = np.zeros((3, 3))
    got = motion.velocity_noise(q, math.pi / 2, np.array([0.5, 0.0]), DT, (1e-2, 0.0, 0.0, 0.0))
    assert got[1, 1] == pytest.approx(1e-2 * 0.25 * DT)  # heading +y: all along y
    assert abs(got[0, 0]) < 1e-20 and abs(got[0, 1]) < 1e-12


def _noisy_drive(rel_density_s: float, ticks: int, seed: int) -> tuple[np.ndarray, ...]:
    """A robot whose linear speed has white relative noise of density
    ``rel_density_s`` (a per-tick variance of density / dt), on an S-curve; its
    true poses and their measurements."""
    rng = np.random.default_rng(seed)
    k = np.arange(ticks)
    u = np.column_stack([0.5 + 0.2 * np.sin(k / 400), 0.6 * np.sin(k / 700)])
    truth = np.zeros((ticks + 1, 3))
    for i in range(ticks):
        actual = u[i] * [1.0 + rng.normal(0.0, math.sqrt(rel_density_s / DT)), 1.0]
        truth[i + 1] = motion.step(truth[i], actual, DT)
    z = truth + rng.normal(0.0, 1.0, truth.shape) * np.sqrt(np.diag(R))
    return u, truth, z


@pytest.mark.parametrize("make", ["asekf", "ekf"])
def test_matched_velocity_noise_keeps_the_filter_consistent_along_the_track(make: str) -> None:
    """On a robot with speed noise, measured every 0.2 s, the filter told that
    noise through the Jacobian is consistent along the track (the innovation's
    along-track part over its predicted variance averages 1) and overall (mean
    NIS 3). Given the same noise as an isotropic Q of the same trace it is not:
    the along-track noise is half what it predicts, the cross-track noise (none)
    is over-predicted. Its mean NIS cannot show this (the misplaced variance
    keeps the trace), so the along-track ratio is what is checked."""
    density, every = 4e-3, 100
    u, truth, z = _noisy_drive(density, 30000, seed=5)
    v2 = float(np.mean(u[:, 0] ** 2))
    floor = motion.process_noise(1e-8, 1e-8, DT)
    iso = motion.process_noise(0.5 * density * v2, 1e-8, DT)

    def run(Q: np.ndarray, vn: tuple[float, ...]) -> tuple[float, float]:
        f: AsEkf | Ekf
        f = (
            Ekf(truth[0], P0=P0, Q=Q, R=R, velocity_noise=vn)
            if make == "ekf"
            else AsEkf(truth[0], P0=P0, Q=Q, R=R, horizon_steps=30, velocity_noise=vn)
        )
        along = []
        for i in range(len(u)):
            f.predict(u[i], DT)
            if (i + 1) % every == 0:
                x, S = f.x, f.P + R
                h = np.array([math.cos(x[2]), math.sin(x[2])])
                along.append(float(h @ (z[i + 1, :2] - x[:2])) ** 2 / float(h @ S[:2, :2] @ h))
                f.update(z[i + 1], 0, seq=i + 1)
        nis = f.stats.mean_nis
        assert nis is not None
        return float(np.mean(along)), nis

    along, nis = run(floor, (density, 0.0, 0.0, 0.0))
    assert 0.8 < along < 1.2, along
    assert 2.5 < nis < 3.5, nis
    along_iso, _ = run(iso, motion.NO_VELOCITY_NOISE)
    assert along_iso > 1.6, along_iso


def test_the_asekf_is_consistent_with_late_measurements_under_velocity_noise() -> None:
    """The same robot measured every 0.2 s, each measurement 25 ticks late."""
    density, every, lag = 4e-3, 100, 25
    u, truth, z = _noisy_drive(density, 30000, seed=6)
    f = AsEkf(truth[0], P0=P0, Q=motion.process_noise(1e-8, 1e-8, DT), R=R, horizon_steps=30,
              velocity_noise=(density, 0.0, 0.0, 0.0))  # fmt: skip
    for i in range(len(u)):
        f.predict(u[i], DT)
        taken = i + 1 - lag
        if taken > 0 and taken % every == 0:
            f.update(z[taken], lag, seq=taken)
    assert f.stats.updates == len(range(every, len(u) + 1 - lag, every))
    assert 2.5 < (f.stats.mean_nis or 0.0) < 3.5, f.stats.mean_nis


def test_no_velocity_noise_is_exactly_the_old_filter() -> None:
    u, truth, z = _noisy_drive(1e-3, 500, seed=1)
    Q = motion.process_noise(1e-4, 1e-4, DT)
    a = AsEkf(truth[0], P0=P0, Q=Q, R=R, horizon_steps=10)
    b = AsEkf(truth[0], P0=P0, Q=Q, R=R, horizon_steps=10, velocity_noise=motion.NO_VELOCITY_NOISE)
    for i in range(len(u)):
        a.predict(u[i], DT)
        b.predict(u[i], DT)
        if i >= 10:
            a.update(z[i - 10], 10)
            b.update(z[i - 10], 10)
    np.testing.assert_array_equal(a.augmented()[1], b.augmented()[1])
    np.testing.assert_array_equal(a.x, b.x)


def test_command_gains_scale_what_the_kinematic_filters_predict_with() -> None:
    """A filter with gains (g_v, g_w) predicts exactly as one without them given
    the commands times the gains, tick by tick and in batches; the nominal
    (1, 1) changes nothing."""
    u, truth, _ = _noisy_drive(1e-3, 400, seed=2)
    Q = motion.process_noise(1e-4, 1e-4, DT)
    g = np.array([0.97, 0.955])
    a, b = (
        AsEkf(truth[0], P0=P0, Q=Q, R=R, horizon_steps=10),
        AsEkf(truth[0], P0=P0, Q=Q, R=R, horizon_steps=10),
    )
    a.set_command_gains(*g)
    a.predict_batch(u[:200], DT)
    b.predict_batch(u[:200] * g, DT)
    for i in range(200, 400):
        a.predict(u[i], DT)
        b.predict(u[i] * g, DT)
    np.testing.assert_array_equal(a.x, b.x)
    with pytest.raises(ValueError):
        a.set_command_gains(0.0, 1.0)
    with pytest.raises(ValueError):
        a.set_command_gains(1.0, math.nan)


def test_the_configured_gains_reach_the_kinematic_filters_only() -> None:
    cfg = parse_config({"estimator": {"command_gains": [0.97, 0.96], "horizon_steps": 60}})
    names = ["measured", "ekf", "asekf", "replay", "dead_reckoning", "asekf_dyn"]
    ests = make_estimators(cfg.estimator, np.zeros(3), DT, None, names)
    for est in ests.values():
        for _ in range(500):
            est.predict(np.array([0.4, 0.3]), DT)
    # One second at 0.4 m/s, turning at 0.3 rad/s: the kinematic filters go 3 %
    # less far (along an arc, the chord scales with the gains as well).
    nominal = motion.roll_forward(np.zeros(3), np.tile([0.4, 0.3], (500, 1)), DT)
    scaled = motion.roll_forward(np.zeros(3), np.tile([0.4 * 0.97, 0.3 * 0.96], (500, 1)), DT)
    for name in KINEMATIC & set(names):
        np.testing.assert_allclose(ests[name].x, scaled, atol=1e-9, err_msg=name)
    assert not np.allclose(ests["asekf_dyn"].x, scaled, atol=1e-4)
    assert np.linalg.norm(nominal[:2] - scaled[:2]) > 0.01


def test_the_asekf_matches_replay_on_the_calibrated_model() -> None:
    """With velocity noise and command gains, the AS-EKF and buffer-and-replay
    remain the same filter for a known lag up to linearisation (replay stays
    the reference): the replay evaluates F and Q at the re-filtered heading,
    the AS-EKF at the heading it had then. Their tracks differ by a small
    fraction of their error, and their errors by under 2 %."""
    from estimator import ReplayEkf

    u, truth, z = _noisy_drive(4e-3, 3000, seed=3)
    Q = motion.process_noise(1e-6, 1e-6, DT)
    alphas = (4e-3, 1e-4, 2e-3, 4e-4)
    a = AsEkf(truth[0], P0=P0, Q=Q, R=R, horizon_steps=40, velocity_noise=alphas)
    b = ReplayEkf(truth[0], P0=P0, Q=Q, R=R, horizon_steps=40, dt_s=DT, velocity_noise=alphas)
    for f in (a, b):
        f.set_command_gains(0.97, 0.96)
    lag = 25
    ta, tb = np.zeros((len(u), 3)), np.zeros((len(u), 3))
    for i in range(len(u)):
        a.predict(u[i], DT)
        b.predict(u[i], DT)
        taken = i + 1 - lag
        if taken >= 0 and taken % 7 == 0:
            a.update(z[taken], lag, seq=taken)
            b.update(z[taken], lag, seq=taken)
        ta[i], tb[i] = a.x, b.x
    assert a.stats.updates == b.stats.updates > 400
    err_a = float(np.sqrt(np.mean(np.sum((ta[:, :2] - truth[1:, :2]) ** 2, axis=1))))
    err_b = float(np.sqrt(np.mean(np.sum((tb[:, :2] - truth[1:, :2]) ** 2, axis=1))))
    assert abs(err_a - err_b) <= 0.02 * err_b, (err_a, err_b)
    assert float(np.max(np.hypot(*(ta[:, :2] - tb[:, :2]).T))) < 0.1 * err_b
