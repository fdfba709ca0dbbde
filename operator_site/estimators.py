"""Build the estimators of a run from its ``[estimator]`` configuration."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from estimator import motion
from estimator.asekf import AsEkf, AsEkfPmf
from estimator.asekf_dyn import AsEkfDyn
from estimator.base import Estimator, EstimatorBase
from estimator.ekf import Ekf
from estimator.pmf import Cdf, OnlinePmf, horizon_from_cdf, pmf_from_cdf
from estimator.replay import DeadReckoning, DelayedMeasurement, ReplayEkf
from estimator.replay_dyn import ReplayDynEkf
from tp_common.config import (
    ESTIMATOR_NAMES,
    HORIZON_QUANTILE,
    MAX_HORIZON_STEPS,
    EstimatorConfig,
)

#: The estimators that predict with the nominal kinematics and so take
#: ``[estimator] command_gains`` (the dynamics filters have gains of their own).
KINEMATIC = frozenset({"ekf", "asekf", "asekf_pmf", "replay", "dead_reckoning"})
#: The horizon derived from a delay model covers its :data:`HORIZON_QUANTILE` ...
#: times this margin, plus :data:`HORIZON_EXTRA_STEPS` for the transport.
HORIZON_MARGIN = 1.2
HORIZON_EXTRA_STEPS = 5

assert set(ESTIMATOR_NAMES) == {
    "measured", "ekf", "asekf", "asekf_pmf", "replay", "dead_reckoning", "asekf_dyn", "replay_dyn"
}  # fmt: skip


def noise_matrices(cfg: EstimatorConfig, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(P0, Q, R)`` (each 3 x 3) of ``cfg`` for ticks of ``dt_s`` (s)."""
    P0 = np.diag([cfg.p0_xy_m2, cfg.p0_xy_m2, cfg.p0_yaw_rad2])
    Q = motion.process_noise(cfg.q_xy_m2_per_s, cfg.q_yaw_rad2_per_s, dt_s)
    R = np.diag([cfg.r_xy_m2, cfg.r_xy_m2, cfg.r_yaw_rad2])
    return P0, Q, R


def dynamics_settings(cfg: EstimatorConfig, dt_s: float) -> dict[str, Any]:
    """The keyword arguments of :class:`AsEkfDyn` and :class:`ReplayDynEkf` beyond
    the noise matrices and the horizon, from ``[estimator.dynamics]``, for ticks
    of ``dt_s`` (s)."""
    d = cfg.dynamics
    return {
        "params": (d.lag_s, d.linear_gain, d.angular_gain),
        "q_speed": (d.q_linear_m2_per_s3 * dt_s, d.q_angular_rad2_per_s3 * dt_s),
        "learn": d.source == "online",
        "params_var": (d.lag_std_s**2, d.gain_std**2, d.gain_std**2),
        "q_params": (d.q_lag_s2_per_s * dt_s, d.q_gain_per_s * dt_s, d.q_gain_per_s * dt_s),
        "gate_chi2": cfg.gate_chi2,
    }


def resolve_horizon(
    cfg: EstimatorConfig, delay_cdf: Cdf | None, rate_hz: float, jitter_s: float = 0.0
) -> int:
    """The AS-EKF horizon N (ticks): as configured, or (``horizon_steps = 0``)
    derived from the delay model's 99.9 % quantile with a margin, plus
    ``jitter_s`` (s) of the receiver's own scheduling (a live loop on a busy
    machine fuses some poses later than they arrive), the margins capped at
    :data:`~tp_common.config.MAX_HORIZON_STEPS`.

    Raises
    ------
    ValueError
        The quantile itself is beyond that bound (the loader refuses such a run).
    """
    if cfg.horizon_steps > 0:
        return cfg.horizon_steps
    if delay_cdf is None:
        raise ValueError("horizon_steps = 0 needs a delay model to derive the horizon from")
    q = horizon_from_cdf(delay_cdf, rate_hz, HORIZON_QUANTILE, MAX_HORIZON_STEPS)
    margins = math.ceil(q * HORIZON_MARGIN) + HORIZON_EXTRA_STEPS + math.ceil(jitter_s * rate_hz)
    return min(MAX_HORIZON_STEPS, margins)


def make_estimators(
    cfg: EstimatorConfig,
    x0: np.ndarray,
    dt_s: float,
    delay_cdf: Cdf | None = None,
    names: Sequence[str] | None = None,
    jitter_s: float = 0.0,
) -> dict[str, Estimator]:
    """The estimators ``names`` (default: ``cfg.run``), all started at ``x0``.

    ``delay_cdf`` is the distribution of the feedback delay (s): it sets the
    horizon when ``horizon_steps = 0`` (with ``jitter_s``, see
    :func:`resolve_horizon`) and gives the pmf of ``asekf_pmf``.
    """
    P0, Q, R = noise_matrices(cfg, dt_s)
    rate = 1.0 / dt_s
    N = resolve_horizon(cfg, delay_cdf, rate, jitter_s)
    gate = cfg.gate_chi2
    vn = cfg.velocity_noise
    out: dict[str, Estimator] = {}
    for name in names if names is not None else cfg.run:
        est: EstimatorBase
        if name == "measured":
            est = DelayedMeasurement(x0)
        elif name == "ekf":
            est = Ekf(x0, P0, Q, R, velocity_noise=vn)
        elif name == "asekf":
            est = AsEkf(x0, P0, Q, R, N, gate, vn)
        elif name == "asekf_pmf" and cfg.pmf_source == "online":
            learner = OnlinePmf(N, cfg.pmf_forgetting)
            est = AsEkfPmf(x0, P0, Q, R, learner.pmf, gate, learner=learner, velocity_noise=vn)
        elif name == "asekf_pmf":
            if delay_cdf is None:
                raise ValueError("asekf_pmf needs the delay model")
            pmf = pmf_from_cdf(delay_cdf, rate, N)
            est = AsEkfPmf(x0, P0, Q, R, pmf, gate, velocity_noise=vn)
        elif name == "replay":
            est = ReplayEkf(x0, P0, Q, R, N, dt_s, gate, vn)
        elif name == "asekf_dyn":
            est = AsEkfDyn(x0, P0, Q, R, N, **dynamics_settings(cfg, dt_s))
        elif name == "replay_dyn":
            est = ReplayDynEkf(x0, P0, Q, R, N, dt_s, **dynamics_settings(cfg, dt_s))
        elif name == "dead_reckoning":
            est = DeadReckoning(x0, N, dt_s)
        else:
            raise ValueError(f"unknown estimator {name!r}")
        if name in KINEMATIC:
            est.set_command_gains(*cfg.command_gains)
        out[name] = est
    return out
