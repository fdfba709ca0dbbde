"""Build the estimators of a run from its ``[estimator]`` configuration."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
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
from tp_common.config import HORIZON_QUANTILE, MAX_HORIZON_STEPS, ConfigError, EstimatorConfig

#: The horizon derived from a delay model covers its :data:`HORIZON_QUANTILE` ...
#: times this margin, plus :data:`HORIZON_EXTRA_STEPS` for the transport.
HORIZON_MARGIN = 1.2
HORIZON_EXTRA_STEPS = 5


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


@dataclass(frozen=True)
class Build:
    """What every estimator of a run is built from: the configuration, the start
    pose ``x0`` (3,), the tick ``dt_s`` (s), the noise matrices (3 x 3), the
    horizon ``N`` (ticks) and the feedback delay's distribution (s), if known."""

    cfg: EstimatorConfig
    x0: np.ndarray
    dt_s: float
    P0: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    N: int
    delay_cdf: Cdf | None


@dataclass(frozen=True)
class EstimatorEntry:
    """An estimator a run may compare (``[estimator] run``): how it is built,
    how the display, the console and the lab's tables name and draw it."""

    factory: Callable[[Build], Estimator]
    #: Its name on the display and the console.
    label: str
    #: Its name in the lab's printed tables and figures.
    short_label: str
    #: (r, g, b), 0 to 255: its colour on the display, the console and the figures.
    colour: tuple[int, int, int]
    #: It predicts with the nominal kinematics and so takes ``[estimator]
    #: command_gains`` (the dynamics filters have gains of their own).
    kinematic: bool = False
    #: Cheap enough for a live operator at 500 Hz beside the robot and the channel
    #: on a 2-core machine (the lab's live runs); the pmf mode and the replays
    #: (each a pass over its history per measurement) are compared offline.
    live: bool = False


def _measured(b: Build) -> Estimator:
    return DelayedMeasurement(x0=b.x0)


def _ekf(b: Build) -> Estimator:
    return Ekf(x0=b.x0, P0=b.P0, Q=b.Q, R=b.R, velocity_noise=b.cfg.velocity_noise)


def _asekf(b: Build) -> Estimator:
    return AsEkf(x0=b.x0, P0=b.P0, Q=b.Q, R=b.R, horizon_steps=b.N, gate_chi2=b.cfg.gate_chi2,
                 velocity_noise=b.cfg.velocity_noise)  # fmt: skip


def _asekf_pmf(b: Build) -> Estimator:
    learner = None
    if b.cfg.pmf_source == "online":
        learner = OnlinePmf(b.N, b.cfg.pmf_forgetting)
        pmf = learner.pmf
    elif b.delay_cdf is None:
        raise ValueError("asekf_pmf needs the delay model")
    else:
        pmf = pmf_from_cdf(b.delay_cdf, 1.0 / b.dt_s, b.N)
    return AsEkfPmf(x0=b.x0, P0=b.P0, Q=b.Q, R=b.R, pmf=pmf, gate_chi2=b.cfg.gate_chi2,
                    learner=learner, velocity_noise=b.cfg.velocity_noise)  # fmt: skip


def _replay(b: Build) -> Estimator:
    return ReplayEkf(x0=b.x0, P0=b.P0, Q=b.Q, R=b.R, horizon_steps=b.N, dt_s=b.dt_s,
                     gate_chi2=b.cfg.gate_chi2, velocity_noise=b.cfg.velocity_noise)  # fmt: skip


def _dead_reckoning(b: Build) -> Estimator:
    return DeadReckoning(x0=b.x0, horizon_steps=b.N, dt_s=b.dt_s)


def _asekf_dyn(b: Build) -> Estimator:
    return AsEkfDyn(x0=b.x0, P0=b.P0, Q=b.Q, R=b.R, horizon_steps=b.N,
                    **dynamics_settings(b.cfg, b.dt_s))  # fmt: skip


def _replay_dyn(b: Build) -> Estimator:
    return ReplayDynEkf(x0=b.x0, P0=b.P0, Q=b.Q, R=b.R, horizon_steps=b.N, dt_s=b.dt_s,
                        **dynamics_settings(b.cfg, b.dt_s))  # fmt: skip


#: The estimators a run may compare, by their name in ``[estimator] run``: the
#: one table the loader's callers, the display, the console and the lab read.
ESTIMATORS: dict[str, EstimatorEntry] = {
    "measured": EstimatorEntry(
        _measured, "delayed measurement", "delayed", (230, 70, 60), live=True
    ),
    "ekf": EstimatorEntry(_ekf, "EKF (baseline)", "EKF", (240, 170, 30), kinematic=True, live=True),
    "asekf": EstimatorEntry(
        _asekf, "AS-EKF (now)", "AS-EKF", (60, 130, 240), kinematic=True, live=True
    ),
    "asekf_pmf": EstimatorEntry(
        _asekf_pmf, "AS-EKF, lag pmf", "AS-EKF pmf", (150, 90, 230), kinematic=True
    ),
    "replay": EstimatorEntry(_replay, "replay EKF", "replay", (230, 230, 230), kinematic=True),
    "dead_reckoning": EstimatorEntry(
        _dead_reckoning, "dead reckoning", "dead reck.", (120, 120, 120), kinematic=True, live=True
    ),
    "asekf_dyn": EstimatorEntry(_asekf_dyn, "AS-EKF, dynamics", "AS-EKF dyn", (31, 119, 180)),
    "replay_dyn": EstimatorEntry(_replay_dyn, "replay, dynamics", "replay dyn", (170, 170, 120)),
}
#: The estimators that take ``[estimator] command_gains``.
KINEMATIC = frozenset(n for n, e in ESTIMATORS.items() if e.kinematic)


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
    N = resolve_horizon(cfg, delay_cdf, 1.0 / dt_s, jitter_s)
    build = Build(cfg, np.asarray(x0), dt_s, P0, Q, R, N, delay_cdf)
    out: dict[str, Estimator] = {}
    for name in names if names is not None else cfg.run:
        entry = ESTIMATORS.get(name)
        if entry is None:
            raise ValueError(f"unknown estimator {name!r}")
        est = entry.factory(build)
        if entry.kinematic:
            if not isinstance(est, EstimatorBase):
                raise TypeError(f"{name}: a kinematic estimator takes command gains")
            est.set_command_gains(*cfg.command_gains)
        out[name] = est
    return out


def check_estimator_names(names: Sequence[str], key: str = "estimator.run") -> None:
    """Check that each of ``names`` is a registered estimator.

    Raises
    ------
    ConfigError
        Naming ``key``, the first unknown name and the known ones.
    """
    for name in names:
        if name not in ESTIMATORS:
            raise ConfigError(key, name, f"not one of {', '.join(ESTIMATORS)}")
