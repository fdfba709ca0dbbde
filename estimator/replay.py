"""Reference estimators for late measurements: buffer-and-replay, and dead reckoning.

:class:`ReplayEkf` is the optimal reference for known lags: it keeps the
commands and measurements of the last ``N`` ticks and, when a late measurement
arrives, re-filters from the tick it was taken at (what ROS robot_localization's
``smooth_lagged_data`` does). It re-linearises on the way, so it is slightly
better than an AS-EKF on a non-linear model, and costs O(lag) small filter steps
per late measurement.

:class:`DeadReckoning` is what a user tries first: the newest delayed
measurement rolled forward with the commands sent since.
"""

from __future__ import annotations

import math

import numpy as np

from estimator import motion
from estimator.base import EstimatorBase

Sym = tuple[float, float, float, float, float, float]  # (P00, P01, P02, P11, P12, P22)


def _sym(P: np.ndarray) -> Sym:
    return (float(P[0, 0]), float(P[0, 1]), float(P[0, 2]),
            float(P[1, 1]), float(P[1, 2]), float(P[2, 2]))  # fmt: skip


def _full(P: Sym) -> np.ndarray:
    a, b, c, d, e, f = P
    return np.array([[a, b, c], [b, d, e], [c, e, f]])


class ReplayEkf(EstimatorBase):
    """EKF that re-filters from history when a late measurement arrives.

    The replay runs O(lag) EKF steps per late measurement, so its inner loop is
    written on plain floats (3-vectors and symmetric 3 x 3 matrices as
    6-tuples): numpy's per-call overhead would make each 3 x 3 step ten times
    slower. The model is the one of :mod:`estimator.motion` (mid-point unicycle
    step and its Jacobian), spelled out.

    Parameters
    ----------
    x0 : (3,) initial state; P0, Q, R : (3, 3) covariances (Q per tick).
    horizon_steps : N, the largest usable lag (ticks).
    dt_s : tick (s), needed to replay the motion model.
    gate_chi2 : Mahalanobis gate on the NIS (0: off).
    """

    name = "replay"

    def __init__(
        self,
        x0: np.ndarray,
        P0: np.ndarray,
        Q: np.ndarray,
        R: np.ndarray,
        horizon_steps: int,
        dt_s: float,
        gate_chi2: float = 0.0,
    ) -> None:
        super().__init__(max_lag=int(horizon_steps), gate_chi2=gate_chi2)
        self.N = int(horizon_steps)
        self.Q = np.array(Q, dtype=float)
        self.R = np.array(R, dtype=float)
        self._q = _sym(self.Q)
        self._r = _sym(self.R)
        self._dt_s = dt_s
        # Posteriors (after each tick's measurements) of the last N+2 ticks: the
        # prior of tick t is rebuilt from the posterior of t-1 and u[t-1], so
        # the tick before the oldest usable one is kept too.
        self._m = self.N + 2
        x0t = (float(x0[0]), float(x0[1]), float(x0[2]))
        self._x0, self._P0 = x0t, _sym(np.asarray(P0, dtype=float))
        self._xs: list[tuple[float, float, float]] = [x0t] * self._m
        self._Ps: list[Sym] = [self._P0] * self._m
        self._us: list[tuple[float, float]] = [(0.0, 0.0)] * self._m
        self._meas: list[list[tuple[float, float, float]]] = [[] for _ in range(self._m)]
        # Before tick 0 the robot sat at x0 (as the AS-EKF's fully correlated
        # clones assume): a measurement of then is a measurement of tick 0.
        self._tick = 0

    @property
    def x(self) -> np.ndarray:
        return np.array(self._xs[self._tick % self._m])

    @property
    def P(self) -> np.ndarray:
        return _full(self._Ps[self._tick % self._m])

    def estimate_at(self, lag_steps: int) -> np.ndarray:
        """The smoothed-by-replay estimate of ``lag_steps`` ticks ago (0..N)."""
        if not 0 <= lag_steps <= self.N:
            raise ValueError(f"lag {lag_steps} outside 0..{self.N}")
        return np.array(self._xs[(self._tick - lag_steps) % self._m])

    def _step(
        self, x: tuple[float, float, float], P: Sym, u: tuple[float, float]
    ) -> tuple[tuple[float, float, float], Sym]:
        """One predict: :func:`motion.step` and ``F P F^T + Q`` with ``F`` of
        :func:`motion.jacobian` (identity but for F[0,2] = a, F[1,2] = b)."""
        v, w = u
        dt = self._dt_s
        mid = x[2] + 0.5 * w * dt
        c, s = math.cos(mid), math.sin(mid)
        a, b = -v * dt * s, v * dt * c
        xn = (x[0] + b, x[1] - a, motion.wrap_angle(x[2] + w * dt))
        P00, P01, P02, P11, P12, P22 = P
        q = self._q
        Pn = (
            P00 + 2.0 * a * P02 + a * a * P22 + q[0],
            P01 + a * P12 + b * P02 + a * b * P22 + q[1],
            P02 + a * P22 + q[2],
            P11 + 2.0 * b * P12 + b * b * P22 + q[3],
            P12 + b * P22 + q[4],
            P22 + q[5],
        )
        return xn, Pn

    def _measure(
        self, x: tuple[float, float, float], P: Sym, z: tuple[float, float, float]
    ) -> tuple[tuple[float, float, float], Sym]:
        """EKF update with H = I: ``K = P S^-1``, ``P -= K P`` (kept symmetric)."""
        r = self._r
        a, b, c, d, e, f = (P[i] + r[i] for i in range(6))  # S = P + R
        A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
        D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
        det = a * A + b * B + c * C
        si = ((A, B, C), (B, D, E), (C, E, F))
        p = ((P[0], P[1], P[2]), (P[1], P[3], P[4]), (P[2], P[4], P[5]))
        K = [[sum(p[i][k] * si[k][j] for k in range(3)) / det for j in range(3)] for i in range(3)]
        y = (z[0] - x[0], z[1] - x[1], motion.wrap_angle(z[2] - x[2]))
        xn = (
            x[0] + K[0][0] * y[0] + K[0][1] * y[1] + K[0][2] * y[2],
            x[1] + K[1][0] * y[0] + K[1][1] * y[1] + K[1][2] * y[2],
            motion.wrap_angle(x[2] + K[2][0] * y[0] + K[2][1] * y[1] + K[2][2] * y[2]),
        )

        def kp(i: int, j: int) -> float:
            return K[i][0] * p[0][j] + K[i][1] * p[1][j] + K[i][2] * p[2][j]

        Pn = (P[0] - kp(0, 0), P[1] - kp(0, 1), P[2] - kp(0, 2),
              P[3] - kp(1, 1), P[4] - kp(1, 2), P[5] - kp(2, 2))  # fmt: skip
        return xn, Pn

    def _predict(self, u: np.ndarray, dt_s: float) -> None:
        m = self._m
        cur = self._tick % m
        ut = (float(u[0]), float(u[1]))
        self._us[cur] = ut
        x, P = self._step(self._xs[cur], self._Ps[cur], ut)
        self._tick += 1
        nxt = self._tick % m
        self._xs[nxt], self._Ps[nxt] = x, P
        self._meas[nxt] = []

    def _fuse(self, zs: np.ndarray, lags: list[int]) -> int:
        fused = 0
        earliest = self._tick + 1
        for z, lag in zip(zs, lags, strict=True):
            t = max(self._tick - lag, 0)
            s = t % self._m
            # Gate against the estimate of that tick as it stands now.
            xt = np.array(self._xs[s])
            if not self._gate(motion.residual(z, xt), _full(self._Ps[s]) + self.R):
                continue
            self._meas[s].append((float(z[0]), float(z[1]), float(z[2])))
            earliest = min(earliest, t)
            fused += 1
        if fused:
            self._replay_from(earliest)
        return fused

    def _replay_from(self, t0: int) -> None:
        """Re-filter ticks t0..now with every measurement kept for them."""
        m = self._m
        if t0 > 0:
            prev = (t0 - 1) % m
            x, P = self._step(self._xs[prev], self._Ps[prev], self._us[prev])
        else:
            x, P = self._x0, self._P0
        for t in range(t0, self._tick + 1):
            s = t % m
            if t > t0:
                x, P = self._step(x, P, self._us[(t - 1) % m])
            for z in self._meas[s]:
                x, P = self._measure(x, P, z)
            self._xs[s], self._Ps[s] = x, P


class _NewestMeasurement(EstimatorBase):
    """Shared by the estimators that show the newest measurement (by the tick it
    was taken at) in some form: one overtaken on a reordering link, older than
    one already used, is ignored, since it would move the estimate back in time.
    No covariance is modelled: :attr:`P` is zero."""

    def __init__(self, x0: np.ndarray, max_lag: int | None) -> None:
        super().__init__(max_lag=max_lag)
        self._x = np.asarray(x0, dtype=float).copy()
        self._tick = 0
        self._newest = -(2**62)  # tick of the newest measurement used

    @property
    def x(self) -> np.ndarray:
        return self._x.copy()

    @property
    def P(self) -> np.ndarray:
        return np.zeros((3, 3))

    def _take_newest(self, lags: list[int]) -> int | None:
        """Index of the newest of ``lags`` if it is newer than any used; records it."""
        i = min(range(len(lags)), key=lags.__getitem__)
        t = self._tick - lags[i]
        if t <= self._newest:
            return None
        self._newest = t
        return i


class DeadReckoning(_NewestMeasurement):
    """The newest delayed measurement rolled forward with the commands since.

    Parameters
    ----------
    x0 : (3,) initial state; horizon_steps : N, commands kept (ticks); dt_s : tick (s).
    """

    name = "dead_reckoning"

    def __init__(self, x0: np.ndarray, horizon_steps: int, dt_s: float) -> None:
        super().__init__(x0, max_lag=int(horizon_steps))
        self.N = int(horizon_steps)
        self._dt_s = dt_s
        self._u = np.zeros((self.N + 1, 2))
        self._hist = np.tile(self._x, (self.N + 1, 1))

    def estimate_at(self, lag_steps: int) -> np.ndarray:
        """The estimate of ``lag_steps`` ticks ago, as it was then (0..N)."""
        if not 0 <= lag_steps <= self.N:
            raise ValueError(f"lag {lag_steps} outside 0..{self.N}")
        return self._hist[(self._tick - lag_steps) % (self.N + 1)].copy()

    def _predict(self, u: np.ndarray, dt_s: float) -> None:
        self._u[self._tick % (self.N + 1)] = u
        self._x = motion.step(self._x, np.asarray(u, dtype=float), dt_s)
        self._tick += 1
        self._hist[self._tick % (self.N + 1)] = self._x

    def _fuse(self, zs: np.ndarray, lags: list[int]) -> int:
        i = self._take_newest(lags)
        if i is None:
            return 0
        m = self.N + 1
        t = self._tick - lags[i]
        commands = self._u[[(t + j) % m for j in range(lags[i])]]
        self._x = motion.roll_forward(zs[i], commands, self._dt_s)
        self._hist[self._tick % m] = self._x
        return 1


class DelayedMeasurement(_NewestMeasurement):
    """The delayed measurement shown as it is: what a naive display shows.
    Commands are ignored.

    Parameters
    ----------
    x0 : (3,) initial state.
    """

    name = "measured"

    def __init__(self, x0: np.ndarray) -> None:
        super().__init__(x0, max_lag=None)

    def estimate_at(self, lag_steps: int) -> np.ndarray:
        """The newest measurement (it has no history of its own)."""
        return self.x

    def _predict(self, u: np.ndarray, dt_s: float) -> None:
        self._tick += 1

    def _fuse(self, zs: np.ndarray, lags: list[int]) -> int:
        i = self._take_newest(lags)
        if i is None:
            return 0
        self._x = np.array(zs[i])
        return 1
