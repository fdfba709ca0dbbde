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
from typing import Any

import numpy as np

from estimator import ekf3, motion
from estimator.base import EstimatorBase
from estimator.ekf3 import Sym, full, sym


class LazyCovariances:
    """The ring of the last ``_m`` ticks' posteriors both replays keep, with
    covariances made exact only when asked for (:meth:`_cov_upto`), and the
    one replay loop both run (:meth:`_replay_from`).

    The replay keeps ``_xs``, ``_Ps``, ``_us`` and ``_meas`` (state, covariance,
    command and measurements of tick ``t`` at ``t % _m``), ``_x0`` and ``_P0``
    (the prior of tick 0), ``_tick`` (now), ``_valid`` (the newest tick whose
    covariance is exact), and its model's steps: :meth:`_step` (one predict of a
    state and its covariance), :meth:`_measure` (one update) and :meth:`_roll`
    (the state alone through the ticks after the last measurement).
    """

    _m: int
    _tick: int
    _valid: int
    _xs: list[Any]
    _Ps: list[Any]
    _us: list[Any]
    _meas: list[list[Any]]
    _x0: Any
    _P0: Any

    def _step(self, x: Any, P: Any, u: Any) -> tuple[Any, Any]:
        raise NotImplementedError

    def _measure(self, x: Any, P: Any, z: Any) -> tuple[Any, Any]:
        raise NotImplementedError

    def _roll(self, x: Any, t0: int) -> None:
        """Roll the state alone from ``x`` (the posterior of tick ``t0 - 1``)
        through ticks t0..now, storing each."""
        raise NotImplementedError

    def _newest_measured(self, t0: int) -> int:
        """The newest tick in t0..now with a kept measurement (``t0 - 1``: none)."""
        m = self._m
        return max((t for t in range(t0, self._tick + 1) if self._meas[t % m]), default=t0 - 1)

    def _cov_upto(self, t: int) -> None:
        """Make the covariances of ticks up to ``t`` exact: each the predict of
        the one before (those ticks have no measurement, or a replay would have
        made them exact)."""
        m = self._m
        while self._valid < t:
            prev = self._valid % m
            _, P = self._step(self._xs[prev], self._Ps[prev], self._us[prev])
            self._valid += 1
            self._Ps[self._valid % m] = P

    def _replay_from(self, t0: int) -> None:
        """Re-filter ticks t0..now with every measurement kept for them.

        Only the ticks up to the newest one with a measurement need their
        covariance (for their measurements); after it the replay rolls the state
        alone, and those covariances are computed when asked for
        (:meth:`_cov_upto`: the same steps, so the same numbers, as an eager
        replay). A known-lag stream then costs one covariance step a tick
        instead of one per tick of lag.
        """
        m = self._m
        last = self._newest_measured(t0)
        if t0 > 0:
            self._cov_upto(t0 - 1)
            prev = (t0 - 1) % m
            x, P = self._step(self._xs[prev], self._Ps[prev], self._us[prev])
        else:
            x, P = self._x0, self._P0
        for t in range(t0, last + 1):
            s = t % m
            if t > t0:
                x, P = self._step(x, P, self._us[(t - 1) % m])
            for z in self._meas[s]:
                x, P = self._measure(x, P, z)
            self._xs[s], self._Ps[s] = x, P
        self._valid = last
        self._roll(x, last + 1)


class ReplayEkf(LazyCovariances, EstimatorBase):
    """EKF that re-filters from history when a late measurement arrives.

    The replay runs O(lag) EKF steps per late measurement, on the plain-float
    steps of :mod:`estimator.ekf3` (the baseline EKF's own).

    Covariances are kept lazily, as :class:`~estimator.replay_dyn.ReplayDynEkf`
    keeps them: a replay needs them only up to the newest tick that has a
    measurement, and rolls the state alone after it; the later ticks'
    covariances are computed when something asks for them (:meth:`_cov_upto`),
    by the same steps from the same states, so they are the numbers an eager
    replay would hold. A known-lag stream then costs one covariance step a tick
    instead of one per tick of lag.

    Parameters
    ----------
    x0 : (3,) initial state; P0, Q, R : (3, 3) covariances (Q per tick).
    horizon_steps : N, the largest usable lag (ticks).
    dt_s : tick (s), needed to replay the motion model.
    gate_chi2 : Mahalanobis gate on the NIS (0: off).
    velocity_noise : as :class:`~estimator.asekf.AsEkf`'s: the velocity noise
        added to ``Q`` through the motion Jacobian each tick.
    """

    name = "replay"

    def __init__(
        self,
        x0: np.ndarray,
        *,
        P0: np.ndarray,
        Q: np.ndarray,
        R: np.ndarray,
        horizon_steps: int,
        dt_s: float,
        gate_chi2: float = 0.0,
        velocity_noise: tuple[float, ...] = motion.NO_VELOCITY_NOISE,
    ) -> None:
        super().__init__(max_lag=int(horizon_steps), gate_chi2=gate_chi2)
        self.N = int(horizon_steps)
        self.velocity_noise = motion.velocity_alphas(velocity_noise)
        self.Q = np.array(Q, dtype=float)
        self.R = np.array(R, dtype=float)
        self._q = sym(self.Q)
        self._r = sym(self.R)
        self._dt_s = dt_s
        # Posteriors (after each tick's measurements) of the last N+2 ticks: the
        # prior of tick t is rebuilt from the posterior of t-1 and u[t-1], so
        # the tick before the oldest usable one is kept too.
        self._m = self.N + 2
        x0t = (float(x0[0]), float(x0[1]), float(x0[2]))
        self._x0, self._P0 = x0t, sym(np.asarray(P0, dtype=float))
        self._xs: list[tuple[float, float, float]] = [x0t] * self._m
        self._Ps: list[Sym] = [self._P0] * self._m
        self._us: list[tuple[float, float]] = [(0.0, 0.0)] * self._m
        self._meas: list[list[tuple[float, float, float]]] = [[] for _ in range(self._m)]
        # Before tick 0 the robot sat at x0 (as the AS-EKF's fully correlated
        # clones assume): a measurement of then is a measurement of tick 0.
        self._tick = 0
        #: Newest tick whose covariance is exact (see :meth:`_cov_upto`).
        self._valid = 0
        #: Newest tick a kept measurement was taken at (-1: none yet).
        self._newest_meas = -1

    @property
    def x(self) -> np.ndarray:
        return np.array(self._xs[self._tick % self._m])

    @property
    def P(self) -> np.ndarray:
        self._cov_upto(self._tick)
        return full(self._Ps[self._tick % self._m])

    def estimate_at(self, lag_steps: int) -> np.ndarray:
        """The smoothed-by-replay estimate of ``lag_steps`` ticks ago (0..N)."""
        if not 0 <= lag_steps <= self.N:
            raise ValueError(f"lag {lag_steps} outside 0..{self.N}")
        return np.array(self._xs[(self._tick - lag_steps) % self._m])

    def _step(
        self, x: tuple[float, float, float], P: Sym, u: tuple[float, float]
    ) -> tuple[tuple[float, float, float], Sym]:
        """One predict (:func:`estimator.ekf3.predict`) with this tick's process noise."""
        q = ekf3.process_noise(self._q, x, u, self._dt_s, self.velocity_noise)
        return ekf3.predict(x, P, u, self._dt_s, q)

    def _predict(self, u: np.ndarray, dt_s: float) -> None:
        m = self._m
        cur = self._tick % m
        ut = (float(u[0]), float(u[1]))
        self._us[cur] = ut
        self._tick += 1
        nxt = self._tick % m
        self._xs[nxt] = ekf3.move(self._xs[cur], ut, self._dt_s)[0]
        self._meas[nxt] = []
        # The oldest kept covariance must stay usable (the ring is about to
        # overwrite the tick before it): keep the exact ones within the buffer
        # when no measurement comes for a long time.
        self._cov_upto(self._tick - (m - 2))

    def _fuse(self, zs: np.ndarray, lags: list[int]) -> int:
        fused = 0
        earliest = self._tick + 1
        for z, lag in zip(zs, lags, strict=True):
            t = max(self._tick - lag, 0)
            s = t % self._m
            # Gate against the estimate of that tick as it stands now.
            self._cov_upto(t)
            xt = np.array(self._xs[s])
            if not self._gate(motion.residual(z, xt), full(self._Ps[s]) + self.R):
                continue
            self._meas[s].append((float(z[0]), float(z[1]), float(z[2])))
            earliest = min(earliest, t)
            self._newest_meas = max(self._newest_meas, t)
            fused += 1
        if fused:
            self._replay_from(earliest)
        return fused

    def _measure(
        self, x: tuple[float, float, float], P: Sym, z: tuple[float, float, float]
    ) -> tuple[tuple[float, float, float], Sym]:
        """One update (:func:`estimator.ekf3.update`) with this filter's ``R``."""
        return ekf3.update(x, P, z, self._r)

    def _newest_measured(self, t0: int) -> int:
        # Every kept measurement is of a tick still in the buffer (a slot's list
        # is emptied when the ring reuses it), and the one just kept is of t0 or
        # later, so this is the newest tick in t0..now with a measurement.
        return self._newest_meas

    def _roll(self, x: tuple[float, float, float], t0: int) -> None:
        """Roll the state alone from ``x`` (the posterior of tick ``t0 - 1``)
        through ticks t0..now, storing each. :func:`estimator.ekf3.move`'s arithmetic (the same
        operations, so the same numbers) written inline: this is the replay's
        hottest loop, and a call per tick would cost a third more."""
        m, dt, us, xs = self._m, self._dt_s, self._us, self._xs
        cos, sin, wrap = math.cos, math.sin, motion.wrap_angle
        x0, x1, x2 = x
        for t in range(t0, self._tick + 1):
            v, w = us[(t - 1) % m]
            mid = x2 + 0.5 * w * dt
            x0 += v * dt * cos(mid)
            x1 += v * dt * sin(mid)
            x2 = wrap(x2 + w * dt)
            xs[t % m] = (x0, x1, x2)


class _NewestMeasurement(EstimatorBase):
    """Shared by the estimators that show the newest measurement (by the tick it
    was taken at) in some form: one overtaken on a reordering link, older than
    one already used, is ignored, since it would move the estimate back in time.
    No covariance is modelled: :attr:`P` is zero."""

    fuses_newest_only = True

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

    def __init__(self, x0: np.ndarray, *, horizon_steps: int, dt_s: float) -> None:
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
