"""AS-EKF on the velocity-response model (``asekf_dyn``): it predicts the robot's
lag and scale errors, and learns them from the delayed poses.

The augmented state is the AS-EKF's ring of ``N + 1`` past-pose clones (3 each)
followed by a few states that are not cloned (:mod:`estimator.dynamics`): the
body's speeds ``v, w`` now and, when learning, the response parameters ``tau,
g_v, g_w``. Its covariance is the AS-EKF's with ``e`` (2 or 5) extra rows and
columns at the end, so :class:`~estimator.asekf.AsEkf`'s machinery (the ring
buffer, the in-place rank-3 ``dgemm`` correction, flushing, gating) is used as it
is; only the predict and the split of a correction differ.

Why the speeds need no clones: a measurement is of a past *pose*, and the
correlations of that pose with today's speeds and parameters are in P's extra
columns, carried forward by each predict. That is also how the parameters are
learned (``source = "online"``): they are states with a small random walk, so
the filter is the joint (state and parameter) EKF of the response model. A
delayed pose whose position lags the prediction increases the estimated lag;
one that falls short along the path lowers the linear gain, one that turns
less lowers the angular gain. This was chosen over a separate least-squares fit
of pose increments against commands because it uses the measurements with their
proper weights and lags (no differencing of noisy poses, no second model of the
delay), costs five extra rows of P, and its parameter uncertainty enters the
pose covariance. With ``source = "calibration"`` the parameters are fixed and
only the speeds are extra states.
"""

from __future__ import annotations

import numpy as np

from estimator import dynamics, motion
from estimator.asekf import AsEkf


class AsEkfDyn(AsEkf):
    """AS-EKF with velocity states that respond to the commands.

    Parameters
    ----------
    x0 : (3,) initial pose.
    P0, Q, R : (3, 3) initial, per-tick process and measurement covariances of the pose.
    horizon_steps : N, the largest usable lag (ticks).
    params : (lag s, linear gain, angular gain): the prior when learning, the
        values used otherwise.
    q_speed : (2,) per-tick process noise of v (m^2/s^2) and w (rad^2/s^2).
    learn : learn the parameters online.
    params_var : (3,) prior variances of the parameters (s^2, 1, 1) when learning.
    q_params : (3,) per-tick random-walk variances of the parameters when learning.
    gate_chi2 : Mahalanobis gate on the NIS (0: off).

    The speeds start at rest (0) and known (the robot is still when the filter
    starts), with the small variance of one tick's noise.
    """

    name = "asekf_dyn"

    def __init__(
        self,
        x0: np.ndarray,
        *,
        P0: np.ndarray,
        Q: np.ndarray,
        R: np.ndarray,
        horizon_steps: int,
        params: tuple[float, float, float],
        q_speed: tuple[float, float],
        learn: bool = False,
        params_var: tuple[float, float, float] = (0.0, 0.0, 0.0),
        q_params: tuple[float, float, float] = (0.0, 0.0, 0.0),
        gate_chi2: float = 0.0,
    ) -> None:
        super().__init__(x0, P0=P0, Q=Q, R=R, horizon_steps=horizon_steps, gate_chi2=gate_chi2)
        self.learn = learn
        self.params = (float(params[0]), float(params[1]), float(params[2]))
        s, qs, p0s = dynamics.extra_states(self.params, q_speed, learn, params_var, q_params)
        e = self._e = len(s)
        self._s0 = 3 * self._m  # first row of the extra states in P
        self._s = s
        self.Qs = np.diag(qs)  # per-tick noise of the extra states
        n = self._s0 + e
        P = np.zeros((n, n))
        P[: self._s0, : self._s0] = self._P
        P[self._s0 :, self._s0 :] = np.diag(p0s)
        self._P = P
        # Per ring position, the rows a predict reads (the newest clone) or
        # writes (the new one): the clone's three, then the extra states'; and
        # their block of P as fancy indices. Built once: np.r_ and np.ix_ cost
        # more than the rest of a predict's index work.
        self._active = [np.r_[3 * b : 3 * b + 3, self._s0 : n] for b in range(self._m)]
        self._active_block = [np.ix_(a, a) for a in self._active]

    @property
    def speeds(self) -> np.ndarray:
        """The body's speeds now (2,): v (m/s), w (rad/s)."""
        return self._s[:2].copy()

    @property
    def response(self) -> tuple[float, float, float]:
        """The response parameters in use: lag (s), linear gain, angular gain."""
        if self.learn:
            return float(self._s[2]), float(self._s[3]), float(self._s[4])
        return self.params

    def _predict(self, u: np.ndarray, dt_s: float) -> None:
        old = self._head
        new = (old + 1) % self._m
        k, s0 = 3 * new, self._s0
        xn, sn, J = dynamics.response_step(self._X[old], self._s, u, dt_s, self.params)
        P = self._P
        # The active rows (the newest clone and the extra states) move through J;
        # the new clone overwrites the oldest one's rows and columns, the extra
        # states overwrite their own (rows were gathered into a copy first).
        idx = self._active[old]
        act = P[idx, :]
        rows = J @ act
        # J act_idx J^T, with J act_idx taken from the rows just computed (the
        # same products).
        top = rows[:, idx] @ J.T
        top[:3, :3] += self.Q
        top[3:, 3:] += self.Qs
        P[k : k + 3, :] = rows[:3]
        P[s0:, :] = rows[3:]
        P[:, k : k + 3] = rows[:3].T
        P[:, s0:] = rows[3:].T
        P[self._active_block[new]] = 0.5 * (top + top.T)
        self._X[new] = xn
        self._s = sn
        self._head = new
        self._flush_tiny()

    def _apply(self, dx: np.ndarray) -> None:
        s0 = self._s0
        self._X += dx[:s0].reshape(self._m, 3)
        self._X[:, 2] = motion.wrap_angles(self._X[:, 2])
        self._s += dx[s0:]
        if self.learn:
            dynamics.clamp_parameters(self._s)
