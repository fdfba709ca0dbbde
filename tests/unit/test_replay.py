"""The replay filter against its definition: at every tick, an EKF re-run from the
start over the commands so far, with every measurement heard so far fused at the
tick it was taken. The replay computes its covariances lazily (only up to the
newest measured tick, the rest when asked); the reference computes all of them,
so any covariance the laziness got wrong shows in the estimates or in ``P``."""

from __future__ import annotations

import numpy as np

from estimator import ReplayEkf, motion

DT = 1.0 / 500.0
Q = motion.process_noise(1e-4, 1e-4, DT)
R = np.diag([3.58e-6, 3.58e-6, 1e-6])
P0 = np.diag([1e-4, 1e-4, 1e-4])


def _refilter(
    x0: np.ndarray, us: list[np.ndarray], heard: list[tuple[int, np.ndarray]]
) -> tuple[np.ndarray, np.ndarray]:
    """The EKF from tick 0 through ``len(us)`` ticks, fusing each (taken tick,
    z) of ``heard`` at its tick, in the order heard: (x, P) at the last tick."""
    x, P = x0.copy(), P0.copy()
    for t in range(len(us) + 1):
        if t > 0:
            F = motion.jacobian(x, us[t - 1], DT)
            x = motion.step(x, us[t - 1], DT)
            P = F @ P @ F.T + Q
        for taken, z in heard:
            if taken == t:
                K = P @ np.linalg.inv(P + R)
                x = x + K @ motion.residual(z, x)
                x[2] = motion.wrap_angle(float(x[2]))
                P = P - K @ P
    return x, P


def test_replay_is_the_filter_rerun_over_everything_heard() -> None:
    """400 ticks; 0-2 measurements a tick of random lag, some ticks without any
    (then the state rolls on alone), a stretch of silence longer than the
    horizon (the kept covariances must stay usable)."""
    rng = np.random.default_rng(7)
    N = 15
    x0 = np.array([0.1, -0.2, 0.3])
    est = ReplayEkf(x0, P0=P0, Q=Q, R=R, horizon_steps=N, dt_s=DT)
    truth = x0.copy()
    poses = [truth.copy()]
    us: list[np.ndarray] = []
    heard: list[tuple[int, np.ndarray]] = []
    for k in range(400):
        u = np.array([0.3 + 0.2 * np.sin(k / 20), 0.8 * np.cos(k / 30)])
        us.append(u)
        truth = motion.step(truth, u, DT)
        poses.append(truth.copy())
        est.predict(u, DT)
        t = k + 1
        if 200 <= t < 200 + 2 * N:
            continue  # silence
        for _ in range(rng.integers(0, 3)):
            lag = int(rng.integers(0, min(N, t) + 1))
            z = poses[t - lag] + rng.normal(0.0, 2e-3, 3)
            assert est.update(z, lag)
            heard.append((t - lag, z))
        if t % 25 == 0 or 200 <= t <= 200 + 2 * N + 2:
            x_ref, P_ref = _refilter(x0, us, heard)
            np.testing.assert_allclose(est.x, x_ref, rtol=0, atol=1e-12)
            np.testing.assert_allclose(est.P, P_ref, rtol=1e-9, atol=1e-18)
    x_ref, P_ref = _refilter(x0, us, heard)
    np.testing.assert_allclose(est.x, x_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(est.P, P_ref, rtol=1e-9, atol=1e-18)
