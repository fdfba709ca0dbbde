"""The unicycle motion model of a differential-drive robot: the one copy used by
every estimator (and by anything that rolls a pose forward through commands).

State ``x = [x, y, yaw]`` (m, m, rad), input ``u = [linear, angular]``
(m/s, rad/s), REP 103 axes.
"""

from __future__ import annotations

import math

import numpy as np

#: State dimension (x, y, yaw).
DIM_X = 3
#: Speeds no robot of this kind is ever asked for in earnest (m/s, rad/s): a
#: command beyond them is a bug or an attack, refused rather than clamped.
ABSURD_LINEAR_MPS = 100.0
ABSURD_ANGULAR_RADPS = 100.0


def wrap_angle(a: float) -> float:
    """Wrap an angle (rad) to (-pi, pi], the one convention of the project."""
    w = math.remainder(a, 2.0 * math.pi)
    return math.pi if w == -math.pi else w


def wrap_angles(a: np.ndarray) -> np.ndarray:
    """:func:`wrap_angle` of every element of ``a`` (rad), to (-pi, pi]."""
    return np.pi - np.remainder(np.pi - a, 2.0 * np.pi)


def residual(z: np.ndarray, zhat: np.ndarray) -> np.ndarray:
    """Measurement residual ``z - zhat`` of (x, y, yaw) with the yaw wrapped to (-pi, pi]."""
    y = np.subtract(z, zhat)
    y[2] = wrap_angle(float(y[2]))
    return y


def step(x: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
    """One step of the unicycle model, integrated at the mid-point heading.

    The mid-point rule is second-order accurate for constant commands over
    ``dt_s``, so an arc is followed without the outward drift of Euler steps.

    Parameters
    ----------
    x : (3,) state; u : (2,) command; dt_s : step (s).

    Returns
    -------
    (3,) next state, yaw wrapped to (-pi, pi].
    """
    v, w = float(u[0]), float(u[1])
    yaw = float(x[2])
    mid = yaw + 0.5 * w * dt_s
    return np.array(
        [
            float(x[0]) + v * dt_s * math.cos(mid),
            float(x[1]) + v * dt_s * math.sin(mid),
            wrap_angle(yaw + w * dt_s),
        ]
    )


def jacobian(x: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
    """Jacobian of :func:`step` with respect to the state, (3, 3)."""
    v, w = float(u[0]), float(u[1])
    mid = float(x[2]) + 0.5 * w * dt_s
    F = np.eye(DIM_X)
    F[0, 2] = -v * dt_s * math.sin(mid)
    F[1, 2] = v * dt_s * math.cos(mid)
    return F


def process_noise(q_xy_m2_per_s: float, q_yaw_rad2_per_s: float, dt_s: float) -> np.ndarray:
    """Process noise covariance of one step (3, 3) from variance growth rates."""
    return np.diag([q_xy_m2_per_s * dt_s, q_xy_m2_per_s * dt_s, q_yaw_rad2_per_s * dt_s])


#: No velocity noise: the four densities of :func:`velocity_noise` all zero.
NO_VELOCITY_NOISE = (0.0, 0.0, 0.0, 0.0)


def velocity_alphas(alphas: tuple[float, ...] | list[float]) -> tuple[float, float, float, float]:
    """``alphas`` checked as :func:`velocity_noise`'s four densities, as floats.

    Raises
    ------
    ValueError
        Not four finite numbers >= 0.
    """
    a = tuple(float(x) for x in alphas)
    if len(a) != 4 or not all(math.isfinite(x) and x >= 0.0 for x in a):
        raise ValueError(f"velocity noise must be 4 finite numbers >= 0, got {alphas!r}")
    return a[0], a[1], a[2], a[3]


def velocity_noise(
    q: np.ndarray, yaw: float, u: np.ndarray, dt_s: float, alphas: tuple[float, ...]
) -> np.ndarray:
    """Process noise of one step (3, 3): the floor ``q`` plus ``G M Gᵀ``, velocity
    noise pushed through the step's Jacobian ``G`` with respect to ``u``.

    This is the velocity motion model of Thrun, Burgard and Fox (*Probabilistic
    Robotics*, 2005, §5.3 and Table 7.2), with its four ``alpha`` parameters as
    spectral densities so that the tick drops out: white noise on the linear
    speed and on the yaw rate, of densities

    * ``S_v = a1 v² + a2 w²`` (m²/s),
    * ``S_w = a3 v² + a4 w²`` (rad²/s),

    growing with the commanded speeds, as a wheel's slip, a floor's pull and a
    model's error over the wheels' lag do, and zero at rest. Over a tick the
    speeds' errors have variances ``S / dt``, so ``M = diag(S_v, S_w) / dt``.
    Along the heading this adds ``S_v dt``, in yaw ``S_w dt``.

    Parameters
    ----------
    q : (3, 3) the floor, e.g. :func:`process_noise`.
    yaw : heading before the step (rad); u : (2,) command; dt_s : step (s).
    alphas : ``(a1, a2, a3, a4)``: a1 (s), a2 (m² s / rad²), a3 (rad² s / m²),
        a4 (s).
    """
    xx, xy, xw, yy, yw, ww = velocity_noise_terms(yaw, float(u[0]), float(u[1]), dt_s, alphas)
    out = np.array(q, dtype=float)
    out += np.array([[xx, xy, xw], [xy, yy, yw], [xw, yw, ww]])
    return out


def velocity_noise_terms(
    yaw: float, v: float, w: float, dt_s: float, alphas: tuple[float, ...]
) -> tuple[float, float, float, float, float, float]:
    """``G M Gᵀ`` of :func:`velocity_noise` as the six entries of its upper
    triangle, ``(xx, xy, xw, yy, yw, ww)``, in plain floats (for filters whose
    inner loops are written on floats)."""
    a1, a2, a3, a4 = alphas
    mv = (a1 * v * v + a2 * w * w) / dt_s
    mw = (a3 * v * v + a4 * w * w) / dt_s
    mid = yaw + 0.5 * w * dt_s
    c, s = math.cos(mid), math.sin(mid)
    # G = [[dt c, -h s], [dt s, h c], [0, dt]] with h = v dt² / 2.
    h = 0.5 * v * dt_s * dt_s
    a, b = dt_s * c, dt_s * s
    hh = mw * h * h
    return (
        mv * a * a + hh * s * s,
        mv * a * b - hh * s * c,
        -mw * h * s * dt_s,
        mv * b * b + hh * c * c,
        mw * h * c * dt_s,
        mw * dt_s * dt_s,
    )


def roll_forward(x: np.ndarray, commands: np.ndarray, dt_s: float) -> np.ndarray:
    """Roll a state forward through a sequence of commands, :func:`step` by step.

    Vectorised: the headings are a cumulative sum of the yaw rates, so the k
    mid-point steps are computed at once (the same sums as k calls of
    :func:`step`, up to rounding).

    Parameters
    ----------
    x : (3,) start state.
    commands : (k, 2) commands, one per step of ``dt_s``.

    Returns
    -------
    (3,) state after the ``k`` steps.
    """
    c = np.asarray(commands, dtype=float).reshape(-1, 2)
    x = np.asarray(x, dtype=float)
    if len(c) == 0:
        return x.copy()
    turn = c[:, 1] * dt_s
    heading = float(x[2]) + np.concatenate(([0.0], np.cumsum(turn)[:-1]))
    mid = heading + 0.5 * turn
    dist = c[:, 0] * dt_s
    return np.array(
        [
            float(x[0]) + float(np.sum(dist * np.cos(mid))),
            float(x[1]) + float(np.sum(dist * np.sin(mid))),
            wrap_angle(float(x[2]) + float(np.sum(turn))),
        ]
    )
