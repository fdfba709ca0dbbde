"""The paper's baseline: an EKF that fuses every delayed measurement as if it were
current (filterpy's :class:`~filterpy.kalman.ExtendedKalmanFilter`)."""

from __future__ import annotations

from collections import deque

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from estimator import motion
from estimator.base import EstimatorBase

_H = np.eye(3)
#: Ticks of filtered history kept for :meth:`Ekf.estimate_at`.
HISTORY_TICKS = 1024


def _hjacobian(_x: np.ndarray) -> np.ndarray:
    return _H


def _hx(x: np.ndarray) -> np.ndarray:
    return x


def _residual(z: np.ndarray, zhat: np.ndarray) -> np.ndarray:
    return motion.residual(z.reshape(3), zhat.reshape(3)).reshape(z.shape)


class _UnicycleEkf(ExtendedKalmanFilter):
    """filterpy's EKF with the unicycle model in place of its linear ``F x + B u``."""

    def __init__(self) -> None:
        super().__init__(dim_x=3, dim_z=3)
        self._u = np.zeros(2)
        self._dt_s = 0.0

    def predict_x(self, u: object = 0) -> None:
        """Replace filterpy's ``x = F x + B u`` by the unicycle step (``u`` unused:
        the command is set before :meth:`predict` is called)."""
        state = np.asarray(self.__dict__["x"]).reshape(3)
        self.x = motion.step(state, self._u, self._dt_s).reshape(3, 1)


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
        P0: np.ndarray,
        Q: np.ndarray,
        R: np.ndarray,
        gate_chi2: float = 0.0,
        velocity_noise: tuple[float, ...] = motion.NO_VELOCITY_NOISE,
    ) -> None:
        super().__init__(max_lag=None, gate_chi2=gate_chi2)
        self._Q = np.array(Q, dtype=float)
        self.velocity_noise = motion.velocity_alphas(velocity_noise)
        self._f = _UnicycleEkf()
        self._f.x = np.asarray(x0, dtype=float).reshape(3, 1).copy()
        self._f.P = np.array(P0, dtype=float)
        self._f.Q = np.array(Q, dtype=float)
        self._f.R = np.array(R, dtype=float)
        self._history: deque[np.ndarray] = deque(maxlen=HISTORY_TICKS)

    @property
    def x(self) -> np.ndarray:
        return self._f.x.reshape(3).copy()

    @property
    def P(self) -> np.ndarray:
        return np.array(self._f.P)

    def estimate_at(self, lag_steps: int) -> np.ndarray:
        """The filtered estimate of ``lag_steps`` ticks ago, as it was then."""
        if lag_steps == 0:
            return self.x
        if not 0 < lag_steps <= len(self._history):
            raise ValueError(f"lag {lag_steps} outside the kept history")
        return self._history[-lag_steps].copy()

    def _predict(self, u: np.ndarray, dt_s: float) -> None:
        x = self.x
        self._history.append(x)
        self._f._u = np.asarray(u, dtype=float)
        self._f._dt_s = dt_s
        self._f.F = motion.jacobian(x, self._f._u, dt_s)
        if self.velocity_noise != motion.NO_VELOCITY_NOISE:
            self._f.Q = motion.velocity_noise(
                self._Q, float(x[2]), self._f._u, dt_s, self.velocity_noise
            )
        self._f.predict()

    def _fuse(self, zs: np.ndarray, lags: list[int]) -> int:
        fused = 0
        for z in zs:
            S = np.asarray(self._f.P) + np.asarray(self._f.R)
            if not self._gate(motion.residual(z, self.x), S):
                continue
            self._f.update(z.reshape(3, 1), _hjacobian, _hx, residual=_residual)
            fused += 1
        return fused
