"""A straightforward dense AS-EKF: the oracle the fast one is checked against.

Explicit augmented matrices and O(n^3) products per step; for tests and the
benchmark's baseline, never for running a robot.
"""

from __future__ import annotations

import numpy as np

from estimator import motion


class DenseAsEkf:
    """Textbook AS-EKF over ``X = [x_k, ..., x_{k-N}]`` with dense ``F_a P F_a^T``.

    Parameters
    ----------
    x0 : (3,) initial state; P0, Q, R : (3, 3) covariances (Q per tick);
    horizon_steps : N.
    """

    def __init__(
        self, x0: np.ndarray, *, P0: np.ndarray, Q: np.ndarray, R: np.ndarray, horizon_steps: int
    ) -> None:
        self.m = horizon_steps + 1
        self.X = np.tile(np.asarray(x0, dtype=float), self.m)
        self.P = np.tile(np.asarray(P0, dtype=float), (self.m, self.m))
        self.Q = np.asarray(Q, dtype=float)
        self.R = np.asarray(R, dtype=float)

    def predict(self, u: np.ndarray, dt_s: float) -> None:
        """Augmented predict: top block through the model, the rest shift down."""
        n = 3 * self.m
        F = motion.jacobian(self.X[:3], u, dt_s)
        Fa = np.zeros((n, n))
        Fa[:3, :3] = F
        Fa[3:, :-3] = np.eye(n - 3)
        Qa = np.zeros((n, n))
        Qa[:3, :3] = self.Q
        top = motion.step(self.X[:3], u, dt_s)
        self.X = np.concatenate([top, self.X[:-3]])
        self.P = Fa @ self.P @ Fa.T + Qa

    def update(self, z: np.ndarray, lag_steps: int) -> None:
        """EKF update with ``H`` selecting block ``lag_steps``."""
        n = 3 * self.m
        H = np.zeros((3, n))
        H[:, 3 * lag_steps : 3 * lag_steps + 3] = np.eye(3)
        y = motion.residual(z, H @ self.X)
        S = H @ self.P @ H.T + self.R
        K = self.P @ H.T @ np.linalg.inv(S)
        self.X = self.X + K @ y
        self.X[2::3] = motion.wrap_angles(self.X[2::3])
        self.P = self.P - K @ S @ K.T
