"""The small interface every estimator offers, and the admission rules they share.

An estimator is stepped at a fixed tick ``dt_s``: :meth:`Estimator.predict` once a
tick with the command applied in that tick, :meth:`Estimator.update` with each
measurement and its lag in ticks (0 = taken now). It never reads a clock, never
sleeps, never logs: callers do that.

Admission, decided here once for every estimator (:meth:`EstimatorBase.predict`,
:meth:`EstimatorBase.update_batch`), so that nothing a network or a caller hands
over can leave the state non-finite:

* a command with a non-finite or absurd value (beyond
  :data:`~estimator.motion.ABSURD_LINEAR_MPS`, :data:`~estimator.motion.ABSURD_ANGULAR_RADPS`)
  is refused and counted; the tick is predicted with the last valid command,
  as the robot's gate keeps applying it (a tick cannot be skipped: the
  augmented state moves on with time);
* a measurement with a non-finite value, or a position beyond
  :data:`MAX_ABS_POSITION_M` (no room is that large; a finite 1e308 would
  overflow the update), is refused and counted;
* a lag that is not a finite number is refused; a fractional lag is rounded to
  the nearest tick (half up), not truncated;
* measurements, lags and ``seq`` values that do not pair up (a batch of more
  lags than measurements) are refused, counted as malformed, never guessed at;
* a duplicate (a ``seq`` already fused, as a duplicating link delivers) is
  applied once; later copies are counted and skipped;
* a lag beyond the estimator's horizon is refused and counted;
* a measurement whose normalised innovation squared exceeds ``gate_chi2`` (when
  set) is an outlier: refused and counted (Mahalanobis gating, done by each
  estimator where it computes its innovation). A gate must not lock the filter
  out for good: after :data:`GATE_LOCKOUT` refusals in a row the estimate, not
  the measurements, is what is wrong (the robot was pushed, the filter drifted
  while the link was down), so the next :data:`GATE_LOCKOUT` measurements are
  taken ungated and the recovery is counted.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from estimator import motion

#: How many recent measurement ``seq`` values are remembered to skip duplicates.
DEDUP_WINDOW = 4096
#: Refusals in a row after which the gate opens for as many measurements.
GATE_LOCKOUT = 100
#: Largest |x| or |y| of a measurement taken as a position (m).
MAX_ABS_POSITION_M = 1e6
#: Largest |yaw| of a measurement (rad): any angle is wrapped, an absurd one refused.
MAX_ABS_YAW_RAD = 1e3


@dataclass
class EstimatorStats:
    """What happened to the measurements offered to an estimator."""

    predicts: int = 0
    updates: int = 0
    rejected_nonfinite: int = 0
    rejected_malformed: int = 0
    rejected_commands: int = 0
    rejected_lag: int = 0
    rejected_gate: int = 0
    gate_recoveries: int = 0
    duplicates: int = 0
    #: Normalised innovation squared of the last measurement considered.
    last_nis: float = math.nan
    #: Sum and count of the NIS of every measurement considered (gated or not):
    #: their mean is the filter's consistency, 3 for 3-dof measurements.
    nis_sum: float = 0.0
    nis_count: int = 0

    @property
    def mean_nis(self) -> float | None:
        """Mean NIS over the run; None before any (or for an estimator that has none)."""
        return self.nis_sum / self.nis_count if self.nis_count else None

    def as_dict(self) -> dict[str, float | int | None]:
        """The counters and the last NIS, for JSON and the display."""
        return {
            "predicts": self.predicts,
            "updates": self.updates,
            "rejected_nonfinite": self.rejected_nonfinite,
            "rejected_malformed": self.rejected_malformed,
            "rejected_commands": self.rejected_commands,
            "rejected_lag": self.rejected_lag,
            "rejected_gate": self.rejected_gate,
            "gate_recoveries": self.gate_recoveries,
            "duplicates": self.duplicates,
            "last_nis": self.last_nis,
            "mean_nis": self.mean_nis,
        }


class Estimator(Protocol):
    """A pose estimator driven by commands and (possibly late) measurements."""

    #: Short name used in tables and recordings.
    name: str
    stats: EstimatorStats

    @property
    def x(self) -> np.ndarray:
        """Current state estimate (3,): x, y (m), yaw (rad)."""
        ...

    @property
    def P(self) -> np.ndarray:
        """Covariance of the current estimate (3, 3)."""
        ...

    def predict(self, u: np.ndarray, dt_s: float) -> None:
        """Advance one tick of ``dt_s`` (s) with command ``u`` = (linear m/s, angular rad/s)."""
        ...

    def predict_batch(self, us: np.ndarray, dt_s: float) -> np.ndarray:
        """Advance ``len(us)`` ticks, one a row of ``us`` (k, 2); the estimate
        after each (k, 3). The same steps as :meth:`predict` row by row."""
        ...

    def update(self, z: np.ndarray, lag_steps: int, seq: int | None = None) -> bool:
        """Fuse a measurement ``z`` = (x, y, yaw) taken ``lag_steps`` ticks ago.

        ``seq`` identifies the measurement for duplicate detection. Returns
        whether it was fused (False when refused and counted).
        """
        ...

    def update_batch(
        self, zs: np.ndarray, lags: Sequence[int], seqs: Sequence[int] | None = None
    ) -> int:
        """Fuse the measurements ``zs`` (k, 3) of lags ``lags`` that arrived in one
        tick; returns how many were fused."""
        ...

    def estimate_at(self, lag_steps: int) -> np.ndarray:
        """The best estimate (3,) of the pose ``lag_steps`` ticks ago."""
        ...


def nis3(y: np.ndarray, S: np.ndarray) -> float:
    """``y^T S^-1 y`` for a (3,) innovation and its symmetric (3, 3) covariance,
    in closed form (a sixth of ``np.linalg.solve``'s time at this size);
    ``inf`` when ``S`` is singular."""
    a, b, c = float(S[0, 0]), float(S[0, 1]), float(S[0, 2])
    d, e, f = float(S[1, 1]), float(S[1, 2]), float(S[2, 2])
    # Cofactors of the symmetric matrix [[a b c] [b d e] [c e f]].
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * A + b * B + c * C
    if not det > 0.0:
        return math.inf
    y0, y1, y2 = float(y[0]), float(y[1]), float(y[2])
    q = A * y0 * y0 + D * y1 * y1 + F * y2 * y2 + 2.0 * (B * y0 * y1 + C * y0 * y2 + E * y1 * y2)
    return q / det


def _tick(lag: object) -> int | None:
    """A lag as a whole number of ticks, rounded half up; None if it is not a
    finite number."""
    try:
        f = float(lag)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return math.floor(f + 0.5) if math.isfinite(f) else None


class EstimatorBase:
    """Shared parts of the estimators: counters, admission, gating, batching.

    Parameters
    ----------
    max_lag : the largest lag (ticks) the estimator can use; ``None`` for any.
    gate_chi2 : NIS above which a measurement is refused; 0 turns gating off.
    """

    name = "base"
    #: Of the measurements of one batch it fuses only the newest (the estimators
    #: that show the newest measurement in some form).
    fuses_newest_only = False

    def __init__(self, max_lag: int | None = None, gate_chi2: float = 0.0) -> None:
        self.stats = EstimatorStats()
        self.max_lag = max_lag
        self.gate_chi2 = gate_chi2
        self._seen: set[int] = set()
        self._seen_order: deque[int] = deque()
        self._refused_in_row = 0
        self._ungated_left = 0
        self._last_u = (0.0, 0.0)
        self._gains: tuple[float, float] | None = None

    def set_command_gains(self, linear: float, angular: float) -> None:
        """Predict with the commands times these gains from now on: the robot's
        settled speeds over its commands, as a calibration measures them (tyres
        smaller than the datasheet's drive slower). (1, 1) is the nominal model.

        Raises
        ------
        ValueError
            A gain that is not a finite number > 0.
        """
        if not (0.0 < linear < math.inf and 0.0 < angular < math.inf):
            raise ValueError(f"command gains must be finite and > 0, got {linear}, {angular}")
        self._gains = None if (linear, angular) == (1.0, 1.0) else (float(linear), float(angular))

    def predict(self, u: np.ndarray, dt_s: float) -> None:
        """Advance one tick of ``dt_s`` (s) with command ``u`` = (linear m/s,
        angular rad/s); a refused command is replaced by the last valid one."""
        try:
            ua: np.ndarray | None = np.asarray(u, dtype=float)
            v, w = float(ua[0]), float(ua[1])  # type: ignore[index]
        except (TypeError, ValueError, IndexError):
            ua, v, w = None, math.nan, math.nan
        # NaN fails both comparisons: a non-finite command is refused here too.
        if (
            ua is not None
            and abs(v) <= motion.ABSURD_LINEAR_MPS
            and abs(w) <= (motion.ABSURD_ANGULAR_RADPS)
        ):
            self._last_u = (v, w)
        else:
            self.stats.rejected_commands += 1
            ua = np.array(self._last_u)
        if self._gains is not None:
            ua = ua * self._gains
        self._predict(ua, dt_s)
        self.stats.predicts += 1

    @property
    def x(self) -> np.ndarray:  # pragma: no cover - abstract
        """Current state estimate (3,)."""
        raise NotImplementedError

    def predict_batch(self, us: np.ndarray, dt_s: float) -> np.ndarray:
        """Advance ``len(us)`` ticks, one a row of ``us`` (k, 2), in one call (a
        loop that wakes less often than it ticks runs the ticks due at once);
        the estimate after each tick (k, 3). Exactly the steps of :meth:`predict`
        row by row, the admission too, without its per-call overhead."""
        us = np.asarray(us, dtype=float).reshape(-1, 2)
        out = np.empty((len(us), 3))
        valid = (np.abs(us[:, 0]) <= motion.ABSURD_LINEAR_MPS) & (
            np.abs(us[:, 1]) <= motion.ABSURD_ANGULAR_RADPS
        )  # NaN fails both comparisons
        gains = self._gains
        for i, ok in enumerate(valid.tolist()):
            if ok:
                u = us[i]
                self._last_u = (float(u[0]), float(u[1]))
            else:
                self.stats.rejected_commands += 1
                u = np.array(self._last_u)
            if gains is not None:
                u = u * gains
            self._predict(u, dt_s)
            out[i] = self.x
        self.stats.predicts += len(us)
        return out

    def _predict(self, u: np.ndarray, dt_s: float) -> None:  # pragma: no cover - abstract
        """Advance one tick with an admitted command (2,)."""
        raise NotImplementedError

    def update(self, z: np.ndarray, lag_steps: int, seq: int | None = None) -> bool:
        zs = np.asarray(z, dtype=float).reshape(1, -1)
        return self.update_batch(zs, [lag_steps], None if seq is None else [seq]) == 1

    def update_batch(
        self, zs: np.ndarray, lags: Sequence[int], seqs: Sequence[int] | None = None
    ) -> int:
        try:
            zs = np.asarray(zs, dtype=float)
        except (TypeError, ValueError):
            self.stats.rejected_malformed += max(len(lags), 1)
            return 0
        # Plain floats: for the one or two rows of a tick, numpy's per-call
        # overhead would cost more than the check itself.
        rows = zs.tolist() if zs.ndim == 2 and zs.shape[1] == 3 else []
        n = len(lags) if seqs is None else min(len(lags), len(seqs))
        unpaired = max(len(lags), len(rows), len(seqs) if seqs is not None else 0) - min(
            n, len(rows)
        )
        self.stats.rejected_malformed += unpaired
        keep: list[int] = []
        kept_lags: list[int] = []
        for i in range(min(n, len(rows))):
            r = rows[i]
            if not (math.isfinite(r[0]) and math.isfinite(r[1]) and math.isfinite(r[2])) or (
                abs(r[0]) > MAX_ABS_POSITION_M
                or abs(r[1]) > MAX_ABS_POSITION_M
                or abs(r[2]) > MAX_ABS_YAW_RAD
            ):
                self.stats.rejected_nonfinite += 1
                continue
            lag = _tick(lags[i])
            if lag is None or lag < 0 or (self.max_lag is not None and lag > self.max_lag):
                self.stats.rejected_lag += 1
                continue
            if seqs is not None and self._duplicate(int(seqs[i])):
                self.stats.duplicates += 1
                continue
            keep.append(i)
            kept_lags.append(lag)
        if not keep:
            return 0
        fused = self._fuse(zs[keep], kept_lags)
        self.stats.updates += fused
        return fused

    def _duplicate(self, seq: int) -> bool:
        """Whether ``seq`` was seen recently; remembers it if not."""
        if seq in self._seen:
            return True
        self._seen.add(seq)
        self._seen_order.append(seq)
        if len(self._seen_order) > DEDUP_WINDOW:
            self._seen.discard(self._seen_order.popleft())
        return False

    def _gate(self, y: np.ndarray, S: np.ndarray) -> bool:
        """Record the innovation ``y`` (3,) with covariance ``S`` (3, 3); whether it
        passes the Mahalanobis gate (always, when gating is off)."""
        nis = nis3(y, S)
        self.stats.last_nis = nis
        if math.isfinite(nis):
            self.stats.nis_sum += nis
            self.stats.nis_count += 1
        if self.gate_chi2 <= 0.0 or nis <= self.gate_chi2:
            self._refused_in_row = 0
            return True
        if self._ungated_left > 0:
            self._ungated_left -= 1
            return True
        self.stats.rejected_gate += 1
        self._refused_in_row += 1
        if self._refused_in_row >= GATE_LOCKOUT:
            self._refused_in_row = 0
            self._ungated_left = GATE_LOCKOUT
            self.stats.gate_recoveries += 1
        return False

    def _fuse(self, zs: np.ndarray, lags: list[int]) -> int:  # pragma: no cover - abstract
        """Fuse admitted measurements; return how many passed the gate."""
        raise NotImplementedError
