"""The paper's baseline: an EKF that fuses every delayed measurement as if it were
current.

Its steps are :mod:`estimator.ekf3`'s, on plain floats, shared with the replay
filter. It was filterpy's :class:`~filterpy.kalman.ExtendedKalmanFilter` with the
unicycle model: the same filter (``tests/unit/test_estimator.py`` checks the two
agree to 1e-9), but at about 100 µs a measurement for 500 measurements a second
it was a fifth of the live operator's CPU.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from estimator import ekf3, motion
from estimator.base import EstimatorBase
from estimator.ekf3 import Sym, Vec3

#: Ticks of filtered history kept for :meth:`Ekf.estimate_at`.
HISTORY_TICKS = 1024


class Ekf(EstimatorBase):
    """Baseline EKF: a delayed measurement is fused as a measurement of *now*.

    Its lag is ignored by design: this is what a filter that does not know
    about the delay does (the paper's "EKF"). Gating is off unless asked for:
    with the lag unmodelled, its innovations are large and a gate would throw
    its measurements away.

    Parameters
    ----------
    x0 : (3,) initial state; P0, Q, R : (3, 3) initial, per-tick process and
        measurement covariances.
    velocity_noise : as :class:`~estimator.asekf.AsEkf`'s: the velocity noise
        added to ``Q`` through the motion Jacobian each tick.
    """

    name = "ekf"

    def __init__(
        self,
        x0: np.ndarray,
        *,
        P0: np.ndarray,
        Q: np.ndarray,
        R: np.ndarray,
        gate_chi2: float = 0.0,
        velocity_noise: tuple[float, ...] = motion.NO_VELOCITY_NOISE,
    ) -> None:
        super().__init__(max_lag=None, gate_chi2=gate_chi2)
        self.velocity_noise = motion.velocity_alphas(velocity_noise)
        self._x: Vec3 = (float(x0[0]), float(x0[1]), float(x0[2]))
        self._P: Sym = ekf3.sym(np.asarray(P0, dtype=float))
        self._q = ekf3.sym(np.asarray(Q, dtype=float))
        self._r = ekf3.sym(np.asarray(R, dtype=float))
        self._R = np.array(R, dtype=float)
        self._history: deque[Vec3] = deque(maxlen=HISTORY_TICKS)

    @property
    def x(self) -> np.ndarray:
        return np.array(self._x)

    @property
    def P(self) -> np.ndarray:
        return ekf3.full(self._P)

    def estimate_at(self, lag_steps: int) -> np.ndarray:
        """The filtered estimate of ``lag_steps`` ticks ago, as it was then."""
        if lag_steps == 0:
            return self.x
        if not 0 < lag_steps <= len(self._history):
            raise ValueError(f"lag {lag_steps} outside the kept history")
        return np.array(self._history[-lag_steps])

    def _predict(self, u: np.ndarray, dt_s: float) -> None:
        self._history.append(self._x)
        ut = (float(u[0]), float(u[1]))
        q = ekf3.process_noise(self._q, self._x, ut, dt_s, self.velocity_noise)
        self._x, self._P = ekf3.predict(self._x, self._P, ut, dt_s, q)

    def _fuse(self, zs: np.ndarray, lags: list[int]) -> int:
        fused = 0
        for z in zs.tolist():
            zt = (z[0], z[1], z[2])
            S = ekf3.full(self._P) + self._R
            if not self._gate(motion.residual(np.array(zt), np.array(self._x)), S):
                continue
            self._x, self._P = ekf3.update(self._x, self._P, zt, self._r)
            fused += 1
        return fused
