"""What a display shows an operator who steers on it: a pose, how old the
feedback behind it is and how far the robot may be from it.

An operator model (:class:`~operator_site.sources.PursuitDriver`,
:class:`~operator_site.sources.MoveAndWaitDriver`) steers on one display mode
(``[operator.task] display``); :data:`DISPLAYS` says what each mode shows, and
:class:`~operator_site.loop.OperatorLoop` builds the :class:`Shown` of it at
each command tick, live and in the offline lab alike.

The uncertainty is how far a corner of the robot's footprint may be from where
the display draws it (m):

* for a display of *now* (an estimator's estimate, or the landing pose rolled
  forward from it), 3 sigma of its covariance: ``3 sqrt(max eig P_xy)`` plus the
  half length of the base times ``3 sqrt(P_yaw)``;
* for the delayed pose (a picture of the past), also the distance the robot was
  commanded to drive, and its corners to turn, since that pose was taken:
  the operator knows it has been moving and that the picture has not caught up.

An estimator that claims more certainty than it has (the EKF baseline, fusing
late poses as if they were current) shows its own, too small, uncertainty: an
operator steering on it trusts it as it does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from operator_site.estimators import ESTIMATORS
from tp_common.config import ConfigError


@dataclass(frozen=True)
class Shown:
    """What the display shows at one command tick."""

    #: The pose drawn (3,): x, y (m), yaw (rad).
    pose: np.ndarray
    #: Run time (s) of the tick.
    t_s: float
    #: Time since the newest pose arrived (s): a display this stale is frozen.
    age_s: float
    #: How far a corner of the footprint may be from where it is drawn (m).
    uncertainty_m: float


@dataclass(frozen=True)
class DisplayMode:
    """A display mode: the estimator whose state it draws, whether it rolls it
    forward to where the command sent now lands, and whether it is a picture
    of the past (the newest delayed pose) rather than an estimate of now; its
    label, and its colour (r, g, b, 0 to 255) where it is drawn apart from its
    estimator (None: the estimator's)."""

    estimator: str
    label: str
    landing: bool = False
    of_the_past: bool = False
    colour: tuple[int, int, int] | None = None


#: The display modes an operator model can steer on (``[operator.task] display``).
DISPLAYS: dict[str, DisplayMode] = {
    "delayed": DisplayMode("measured", "delayed pose", of_the_past=True),
    "ekf": DisplayMode("ekf", "EKF (baseline)"),
    "asekf": DisplayMode("asekf", "AS-EKF (now)"),
    "asekf_dyn": DisplayMode("asekf_dyn", "AS-EKF, dynamics"),
    "landing": DisplayMode("asekf", "command lands here", landing=True, colour=(0, 220, 230)),
}


def check_display(name: str, key: str = "operator.task.display") -> None:
    """Check that ``name`` is a registered display mode.

    Raises
    ------
    ConfigError
        Naming ``key``.
    """
    if name not in DISPLAYS:
        raise ConfigError(key, name, f"not one of {', '.join(DISPLAYS)}")


#: The colour of the true pose (r, g, b, 0 to 255), drawn beside the estimates.
TRUTH_COLOUR = (40, 200, 80)


def pose_styles() -> dict[str, tuple[str, tuple[int, int, int]]]:
    """How each pose a display may draw is labelled and coloured, by its name:
    the truth, every registered estimator and each display mode drawn apart from
    its estimator (the landing pose). The rerun display and the browser console
    (in its hello message) both read this."""
    out = {"truth": ("truth", TRUTH_COLOUR)}
    out.update({n: (e.label, e.colour) for n, e in ESTIMATORS.items()})
    out.update({n: (d.label, d.colour) for n, d in DISPLAYS.items() if d.colour is not None})
    return out


def covariance_uncertainty_m(P: np.ndarray, half_length_m: float) -> float:
    """3 sigma of a pose covariance ``P`` (3, 3) at a corner of the footprint (m)."""
    lam = float(np.linalg.eigvalsh(np.asarray(P)[:2, :2])[-1])
    return 3.0 * (math.sqrt(max(lam, 0.0)) + half_length_m * math.sqrt(max(float(P[2, 2]), 0.0)))


def unseen_motion_m(applied: np.ndarray, dt_s: float, half_length_m: float) -> float:
    """How far a corner of the footprint moves under the commands ``applied``
    (k, 2) (m/s, rad/s), one a tick of ``dt_s`` (s): the distance driven plus
    the half length times the angle turned (m)."""
    if len(applied) == 0:
        return 0.0
    a = np.abs(np.asarray(applied))
    return float((a[:, 0].sum() + half_length_m * a[:, 1].sum()) * dt_s)


__all__ = [
    "DISPLAYS",
    "TRUTH_COLOUR",
    "DisplayMode",
    "Shown",
    "check_display",
    "covariance_uncertainty_m",
    "pose_styles",
    "unseen_motion_m",
]
