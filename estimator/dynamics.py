"""The motion model with a velocity response: the body's speeds follow the commands
with a first-order lag and gains. The one copy used by ``asekf_dyn`` and
``replay_dyn``.

The pose ``x = [x, y, yaw]`` (m, m, rad) is driven by the body's speeds
``s = [v, w]`` (m/s, rad/s), which respond to the command ``u = [u_v, u_w]``::

    v' = v + alpha (g_v u_v - v),   w' = w + alpha (g_w u_w - w),
    alpha = 1 - exp(-dt / tau)      (exact discretisation of the first-order lag)
    x' = motion.step(x, (v', w'), dt)

so the step's pose moves with the speeds the wheels have reached at its end, as
the plant's pose does. ``tau`` (s) is the response lag, ``g_v`` and ``g_w`` the
linear and angular gains (actual over commanded speed: the tyres' scale error).
With ``tau = 0`` and unit gains this is :func:`motion.step` itself.

When the parameters are learned, they are states too, ``s = [v, w, tau, g_v,
g_w]``, each a random walk: the filter's Jacobian then says how a past pose
depends on them, and the delayed poses correct them.
"""

from __future__ import annotations

import math

import numpy as np

from estimator import motion

#: Speeds (v, w) only; speeds and the three response parameters.
DIM_SPEEDS = 2
DIM_LEARNING = 5
#: Smallest response lag a learning filter may hold (s): below it the lag is
#: not observable at 500 Hz and its derivative vanishes, so the filter could not
#: come back from it.
MIN_LAG_S = 1e-3
#: Largest: no wheel loop of a robot this size is slower.
MAX_LAG_S = 2.0
#: Gains a learning filter may hold.
MIN_GAIN, MAX_GAIN = 0.5, 1.5


def extra_states(
    params: tuple[float, float, float],
    q_speed: tuple[float, float],
    learn: bool,
    params_var: tuple[float, float, float],
    q_params: tuple[float, float, float],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The extra states' start, per-tick noise and prior variances: the speeds
    at rest, known to one tick's noise; when learning, the parameters too, at
    ``params`` with variances ``params_var``, drifting by ``q_params`` a tick.
    Each of the three is (DIM_SPEEDS,) or (DIM_LEARNING,)."""
    s = np.zeros(DIM_LEARNING if learn else DIM_SPEEDS)
    q, p0 = list(q_speed), list(q_speed)
    if learn:
        s[2:] = params
        q += list(q_params)
        p0 += list(params_var)
    return s, np.array(q, dtype=float), np.array(p0, dtype=float)


def response_mean(
    s_full: list[float], u: np.ndarray, dt_s: float, params: tuple[float, float, float]
) -> list[float]:
    """The state after one step, without the Jacobian: ``s_full`` is the pose
    followed by the extra states ((5,) or (8,), as plain floats); the same
    arithmetic as :func:`response_step`'s state."""
    return _mean(s_full, float(u[0]), float(u[1]), dt_s, params)[0]


def _mean(
    z: list[float], uv: float, uw: float, dt_s: float, params: tuple[float, float, float]
) -> tuple[list[float], tuple[float, float, float, float, float, float, float]]:
    """The step on plain floats, and the intermediates the Jacobian needs."""
    learning = len(z) == 3 + DIM_LEARNING
    tau, gv, gw = (z[5], z[6], z[7]) if learning else params
    v, w = z[3], z[4]
    a = math.exp(-dt_s / tau) if tau > 0.0 else 0.0
    alpha = 1.0 - a
    tv, tw = gv * uv - v, gw * uw - w
    vn, wn = v + alpha * tv, w + alpha * tw
    mid = z[2] + 0.5 * wn * dt_s
    c, sn = math.cos(mid), math.sin(mid)
    out = [z[0] + vn * dt_s * c, z[1] + vn * dt_s * sn, motion.wrap_angle(z[2] + wn * dt_s), vn, wn]
    out += z[5:]
    return out, (a, alpha, tv, tw, c, sn, tau)


def response_step(
    x: np.ndarray, s: np.ndarray, u: np.ndarray, dt_s: float, params: tuple[float, float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step of the model and its Jacobian.

    Parameters
    ----------
    x : (3,) pose; s : (2,) speeds, or (5,) speeds and parameters when learning
        (then ``params`` is ignored and the parameters in ``s`` are used).
    u : (2,) command; dt_s : step (s).
    params : (tau s, g_v, g_w) when they are not states.

    Returns
    -------
    x' (3,), s' (same size as ``s``), and the Jacobian (3 + e, 3 + e) of
    ``(x', s')`` with respect to ``(x, s)``.
    """
    e = len(s)
    learning = e == DIM_LEARNING
    uv, uw = float(u[0]), float(u[1])
    z, (a, alpha, tv, tw, c, sn, tau) = _mean(x.tolist() + s.tolist(), uv, uw, dt_s, params)
    vn = z[3]
    n = 3 + e
    J = np.eye(n)
    # d(v', w') / d(v, w[, tau, g_v, g_w]): rows of the speeds.
    dspeed = np.zeros((2, e))
    dspeed[0, 0] = dspeed[1, 1] = a
    if learning:
        dalpha = -a * dt_s / (tau * tau) if tau > 0.0 else 0.0
        dspeed[0, 2], dspeed[1, 2] = tv * dalpha, tw * dalpha
        dspeed[0, 3], dspeed[1, 4] = alpha * uv, alpha * uw
    # d(pose') / d(v', w'), then by the chain rule through the speeds.
    A, B = -vn * dt_s * sn, vn * dt_s * c
    dpose = np.array([[dt_s * c, 0.5 * dt_s * A], [dt_s * sn, 0.5 * dt_s * B], [0.0, dt_s]])
    J[0, 2], J[1, 2] = A, B
    J[:3, 3:] = dpose @ dspeed
    J[3:5, 3:] = dspeed
    zn = np.array(z)
    return zn[:3], zn[3:], J


def clamp_parameters(s: np.ndarray) -> None:
    """Keep learned parameters (in ``s``, (5,)) in their physical ranges, in place."""
    s[2] = min(max(s[2], MIN_LAG_S), MAX_LAG_S)
    s[3] = min(max(s[3], MIN_GAIN), MAX_GAIN)
    s[4] = min(max(s[4], MIN_GAIN), MAX_GAIN)
