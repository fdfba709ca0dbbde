"""The three-state EKF of the unicycle, measured directly (``H = I``), on plain
floats: the one copy of its predict and update, run by the baseline EKF
(:class:`~estimator.ekf.Ekf`) and by buffer-and-replay
(:class:`~estimator.replay.ReplayEkf`).

3-vectors are tuples and the symmetric 3 x 3 covariances 6-tuples of their
upper triangle, ``(P00, P01, P02, P11, P12, P22)``: at this size numpy's
per-call overhead would make each step several times slower (filterpy's
generic EKF, the baseline's first implementation, took about 100 µs a
measurement; ``tests/unit/test_estimator.py`` checks these steps against it).
The model is :mod:`estimator.motion`'s (mid-point unicycle step and its
Jacobian), spelled out.
"""

from __future__ import annotations

import math

import numpy as np

from estimator import motion

Vec3 = tuple[float, float, float]
#: A symmetric 3 x 3 matrix as its upper triangle (P00, P01, P02, P11, P12, P22).
Sym = tuple[float, float, float, float, float, float]


def sym(P: np.ndarray) -> Sym:
    """The upper triangle of a (3, 3) matrix."""
    return (float(P[0, 0]), float(P[0, 1]), float(P[0, 2]),
            float(P[1, 1]), float(P[1, 2]), float(P[2, 2]))  # fmt: skip


def full(P: Sym) -> np.ndarray:
    """The (3, 3) matrix of an upper triangle."""
    a, b, c, d, e, f = P
    return np.array([[a, b, c], [b, d, e], [c, e, f]])


def move(x: Vec3, u: tuple[float, float], dt_s: float) -> tuple[Vec3, float, float]:
    """The state after one :func:`motion.step`, and the two entries of its
    Jacobian that are not those of the identity, ``a = F[0,2]`` and ``b = F[1,2]``
    (:func:`motion.jacobian`)."""
    v, w = u
    mid = x[2] + 0.5 * w * dt_s
    c, s = math.cos(mid), math.sin(mid)
    a, b = -v * dt_s * s, v * dt_s * c
    return (x[0] + b, x[1] - a, motion.wrap_angle(x[2] + w * dt_s)), a, b


def process_noise(
    q: Sym, x: Vec3, u: tuple[float, float], dt_s: float, alphas: tuple[float, ...]
) -> Sym:
    """``q`` plus the velocity noise of a step from ``x`` with ``u``
    (:func:`motion.velocity_noise_terms`); ``q`` itself when there is none."""
    if alphas == motion.NO_VELOCITY_NOISE:
        return q
    t = motion.velocity_noise_terms(x[2], u[0], u[1], dt_s, alphas)
    return (q[0] + t[0], q[1] + t[1], q[2] + t[2], q[3] + t[3], q[4] + t[4], q[5] + t[5])


def predict(x: Vec3, P: Sym, u: tuple[float, float], dt_s: float, q: Sym) -> tuple[Vec3, Sym]:
    """One predict: :func:`move` and ``F P Fᵀ + q``."""
    xn, a, b = move(x, u, dt_s)
    P00, P01, P02, P11, P12, P22 = P
    Pn = (
        P00 + 2.0 * a * P02 + a * a * P22 + q[0],
        P01 + a * P12 + b * P02 + a * b * P22 + q[1],
        P02 + a * P22 + q[2],
        P11 + 2.0 * b * P12 + b * b * P22 + q[3],
        P12 + b * P22 + q[4],
        P22 + q[5],
    )
    return xn, Pn


def update(x: Vec3, P: Sym, z: Vec3, r: Sym) -> tuple[Vec3, Sym]:
    """Update with a measurement ``z`` of the state: ``K = P S⁻¹``, ``P -= K P``
    (kept symmetric), ``S = P + r``.

    Written out entry by entry (``S⁻¹`` by its cofactors over the determinant):
    this is the innermost loop of the replay."""
    P0, P1, P2, P3, P4, P5 = P
    a, b, c = P0 + r[0], P1 + r[1], P2 + r[2]  # S = P + R
    d, e, f = P3 + r[3], P4 + r[4], P5 + r[5]
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * A + b * B + c * C
    # K = P S^-1, row by row (P and S^-1 are symmetric).
    K00 = (P0 * A + P1 * B + P2 * C) / det
    K01 = (P0 * B + P1 * D + P2 * E) / det
    K02 = (P0 * C + P1 * E + P2 * F) / det
    K10 = (P1 * A + P3 * B + P4 * C) / det
    K11 = (P1 * B + P3 * D + P4 * E) / det
    K12 = (P1 * C + P3 * E + P4 * F) / det
    K20 = (P2 * A + P4 * B + P5 * C) / det
    K21 = (P2 * B + P4 * D + P5 * E) / det
    K22 = (P2 * C + P4 * E + P5 * F) / det
    y0, y1, y2 = z[0] - x[0], z[1] - x[1], motion.wrap_angle(z[2] - x[2])
    xn = (
        x[0] + K00 * y0 + K01 * y1 + K02 * y2,
        x[1] + K10 * y0 + K11 * y1 + K12 * y2,
        motion.wrap_angle(x[2] + K20 * y0 + K21 * y1 + K22 * y2),
    )
    # The upper triangle of P - K P.
    Pn = (
        P0 - (K00 * P0 + K01 * P1 + K02 * P2),
        P1 - (K00 * P1 + K01 * P3 + K02 * P4),
        P2 - (K00 * P2 + K01 * P4 + K02 * P5),
        P3 - (K10 * P1 + K11 * P3 + K12 * P4),
        P4 - (K10 * P2 + K11 * P4 + K12 * P5),
        P5 - (K20 * P2 + K21 * P4 + K22 * P5),
    )
    return xn, Pn
