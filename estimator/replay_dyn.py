"""Buffer-and-replay on the velocity-response model (``replay_dyn``): the optimal
reference for ``asekf_dyn``, as :class:`~estimator.replay.ReplayEkf` is for the
kinematic AS-EKF.

The state is the pose and the extra states of :mod:`estimator.dynamics` (the
speeds, and the response parameters when learning) with a full covariance; a
late measurement re-filters from the tick it was taken at, re-linearising on the
way. Costs O(lag) small filter steps per late measurement.
"""

from __future__ import annotations

import numpy as np

from estimator import dynamics, motion
from estimator.base import EstimatorBase
from estimator.replay import LazyCovariances


class ReplayDynEkf(LazyCovariances, EstimatorBase):
    """EKF on the response model that re-filters from history when a late
    measurement arrives.

    Parameters are as :class:`~estimator.asekf_dyn.AsEkfDyn`'s, plus ``dt_s``
    (s), the tick the history is replayed at.
    """

    name = "replay_dyn"

    def __init__(
        self,
        x0: np.ndarray,
        *,
        P0: np.ndarray,
        Q: np.ndarray,
        R: np.ndarray,
        horizon_steps: int,
        dt_s: float,
        params: tuple[float, float, float],
        q_speed: tuple[float, float],
        learn: bool = False,
        params_var: tuple[float, float, float] = (0.0, 0.0, 0.0),
        q_params: tuple[float, float, float] = (0.0, 0.0, 0.0),
        gate_chi2: float = 0.0,
    ) -> None:
        super().__init__(max_lag=int(horizon_steps), gate_chi2=gate_chi2)
        self.N = int(horizon_steps)
        self.R = np.array(R, dtype=float)
        self.learn = learn
        self.params = (float(params[0]), float(params[1]), float(params[2]))
        self._dt_s = dt_s
        s, qs, p0s = dynamics.extra_states(self.params, q_speed, learn, params_var, q_params)
        self._n = 3 + len(s)
        self.Q = np.zeros((self._n, self._n))
        self.Q[:3, :3] = Q
        self.Q[3:, 3:] = np.diag(qs)
        self._x0 = np.concatenate([np.asarray(x0, dtype=float), s])
        self._P0 = np.zeros((self._n, self._n))
        self._P0[:3, :3] = P0
        self._P0[3:, 3:] = np.diag(p0s)
        # Posteriors of the last N+2 ticks (see ReplayEkf: the tick before the
        # oldest usable one is kept too); before tick 0 the robot sat at x0.
        self._m = self.N + 2
        self._xs = [self._x0.copy() for _ in range(self._m)]
        self._Ps = [self._P0.copy() for _ in range(self._m)]
        self._us = [np.zeros(2) for _ in range(self._m)]
        self._meas: list[list[np.ndarray]] = [[] for _ in range(self._m)]
        self._tick = 0
        #: Newest tick whose covariance is exact.
        self._valid = 0

    @property
    def x(self) -> np.ndarray:
        return self._xs[self._tick % self._m][:3].copy()

    @property
    def P(self) -> np.ndarray:
        self._cov_upto(self._tick)
        return self._Ps[self._tick % self._m][:3, :3].copy()

    @property
    def response(self) -> tuple[float, float, float]:
        """The response parameters in use: lag (s), linear gain, angular gain."""
        if self.learn:
            s = self._xs[self._tick % self._m]
            return float(s[5]), float(s[6]), float(s[7])
        return self.params

    def estimate_at(self, lag_steps: int) -> np.ndarray:
        """The smoothed-by-replay estimate of ``lag_steps`` ticks ago (0..N)."""
        if not 0 <= lag_steps <= self.N:
            raise ValueError(f"lag {lag_steps} outside 0..{self.N}")
        return self._xs[(self._tick - lag_steps) % self._m][:3].copy()

    def _step(self, x: np.ndarray, P: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xn, sn, J = dynamics.response_step(x[:3], x[3:], u, self._dt_s, self.params)
        Pn = J @ P @ J.T + self.Q
        return np.concatenate([xn, sn]), 0.5 * (Pn + Pn.T)

    def _mean_step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The state of :meth:`_step` alone (the same arithmetic)."""
        return np.array(dynamics.response_mean(x.tolist(), u, self._dt_s, self.params))

    def _measure(
        self, x: np.ndarray, P: np.ndarray, z: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """EKF update with H selecting the pose: ``K = P H^T S^-1``, ``P -= K S K^T``."""
        S = P[:3, :3] + self.R
        PHt = P[:, :3]
        K = np.linalg.solve(S, PHt.T).T
        xn = x + K @ motion.residual(z, x[:3])
        xn[2] = motion.wrap_angle(float(xn[2]))
        if self.learn:
            dynamics.clamp_parameters(xn[3:])
        Pn = P - K @ PHt.T
        return xn, 0.5 * (Pn + Pn.T)

    def _predict(self, u: np.ndarray, dt_s: float) -> None:
        m = self._m
        cur = self._tick % m
        self._us[cur] = np.array(u, dtype=float)
        self._tick += 1
        self._xs[self._tick % m] = self._mean_step(self._xs[cur], self._us[cur])
        self._meas[self._tick % m] = []
        # The oldest kept covariance must stay usable: keep the exact ones
        # within the buffer when no measurement comes for a long time.
        self._cov_upto(self._tick - (m - 2))

    def _fuse(self, zs: np.ndarray, lags: list[int]) -> int:
        fused = 0
        earliest = self._tick + 1
        for z, lag in zip(zs, lags, strict=True):
            t = max(self._tick - lag, 0)
            s = t % self._m
            self._cov_upto(t)
            x, P = self._xs[s], self._Ps[s]
            if not self._gate(motion.residual(z, x[:3]), P[:3, :3] + self.R):
                continue
            self._meas[s].append(np.array(z, dtype=float))
            earliest = min(earliest, t)
            fused += 1
        if fused:
            self._replay_from(earliest)
        return fused

    def _roll(self, x: np.ndarray, t0: int) -> None:
        for t in range(t0, self._tick + 1):
            x = self._mean_step(x, self._us[(t - 1) % self._m])
            self._xs[t % self._m] = x
