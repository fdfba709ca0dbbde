"""Soak tests: no sockets and no subprocesses, but long (tens of seconds): the
numerics over a million steps. Outside the unit layer's inner loop
(``pytest -m unit``); ``pytest`` runs them."""

from __future__ import annotations

import numpy as np
from test_estimator import DT, P0, Q, R

from estimator.asekf import AsEkf


def test_covariance_stays_symmetric_positive_definite_for_a_million_steps() -> None:
    """10^6 predicts, a precise measurement every 4th (250,000 updates)."""
    f = AsEkf(np.zeros(3), P0=P0, Q=Q, R=R, horizon_steps=3)
    rng = np.random.default_rng(1)
    noise = rng.normal(0, 2e-3, (250_000, 3))
    u = np.array([0.3, 0.2])
    for k in range(1_000_000):
        f.predict(u, DT)
        if k % 4 == 0:
            f.update(f.estimate_at(k % 3) + noise[k // 4], k % 3)
    _, P = f.augmented()
    np.testing.assert_array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > 0.0
    assert np.linalg.eigvalsh(f.P).min() > 1e-9
