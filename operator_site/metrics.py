"""Errors of each estimator against ground truth, and the table printed at exit.

Decisions made here, on what an estimate is compared with:

* The truth is interpolated between two samples only when both are of one
  stretch of it (:func:`truth_segments`): of the same session of the robot (a
  restarted robot is another one: it may start somewhere else, as the
  simulated robot starts again at its start pose), with no more than
  :data:`MAX_TRUTH_GAP_S` of missing samples between them. Across a gap
  nobody knows where the robot was; a line drawn across it would charge every
  estimator, ``measured`` too, for the difference between that line and what
  they believed. A pause between two consecutive steps is no gap: the robot
  stalled (its loop resynchronises after 0.25 s behind) and stood where it was.
* After a change of session the estimators follow the old robot until the
  first pose of the new one reaches them: those ticks are part of the gap
  (:func:`truth_gaps`), as the ticks before the first pose of a run are not
  part of the run. From then on every error counts, the estimators'
  convergence on the new robot too.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from estimator import motion

#: A pause longer than this (s) between two truth samples of one session,
#: with steps missing between them, is a gap, not interpolated across. The
#: robot publishes the truth of every step (2 ms apart, in batches at 50 Hz):
#: such a pause is truth that was lost, not batching.
MAX_TRUTH_GAP_S = 0.25


class TruthGap(NamedTuple):
    """Ticks ``first`` to ``end - 1`` have no truth of their session to compare with."""

    first: int
    end: int
    #: The robot's session changed across the gap (a restart).
    restart: bool


def truth_segments(
    truth_t_ns: np.ndarray,
    session: np.ndarray | None = None,
    step: np.ndarray | None = None,
    max_gap_s: float = MAX_TRUTH_GAP_S,
) -> np.ndarray:
    """The stretch of truth (k,) each sample belongs to, numbered from 0: a new
    one begins where ``session`` (k,) changes, or after a pause of more than
    ``max_gap_s`` (s) unless ``step`` (k,), the robot's step of each sample,
    counts on by one across it (the robot stalled). ``truth_t_ns`` (k,) must
    be increasing."""
    t = np.asarray(truth_t_ns, dtype=np.int64)
    if len(t) == 0:
        return np.zeros(0, dtype=np.int64)
    brk = np.diff(t) > round(max_gap_s * 1e9)
    if step is not None:
        brk &= np.diff(np.asarray(step)) != 1
    if session is not None:
        brk |= np.diff(np.asarray(session)) != 0
    return np.concatenate([[0], np.cumsum(brk)]).astype(np.int64)


def interpolate_truth(
    t_ns: np.ndarray,
    truth_t_ns: np.ndarray,
    truth: np.ndarray,
    segments: np.ndarray | None = None,
) -> np.ndarray:
    """Truth (k, 3) at times ``t_ns``, linear in x, y and in unwrapped yaw.

    ``truth_t_ns`` must be increasing; times outside its span give NaN rows, and
    so do times between two samples of different ``segments`` (the stretch of
    each sample, :func:`truth_segments`): a gap is not interpolated across.
    """
    t0 = truth_t_ns[0]
    tt = (truth_t_ns - t0).astype(float)
    tq = (t_ns - t0).astype(float)
    out = np.empty((len(t_ns), 3))
    out[:, 0] = np.interp(tq, tt, truth[:, 0])
    out[:, 1] = np.interp(tq, tt, truth[:, 1])
    out[:, 2] = np.interp(tq, tt, np.unwrap(truth[:, 2]))
    outside = (tq < tt[0]) | (tq > tt[-1])
    if segments is not None and len(tt) > 1:
        seg = np.asarray(segments)
        after = np.searchsorted(truth_t_ns, t_ns, side="right")  # first sample after
        left = np.clip(after - 1, 0, len(tt) - 1)
        right = np.clip(after, 0, len(tt) - 1)
        on_sample = truth_t_ns[left] == t_ns
        outside |= (seg[left] != seg[right]) & ~on_sample
    out[outside] = np.nan
    return out


def truth_gaps(
    tick_ns: np.ndarray,
    truth_t_ns: np.ndarray,
    session: np.ndarray,
    segments: np.ndarray,
    followed_from: Sequence[int] = (),
) -> list[TruthGap]:
    """The gaps in the truth, as the ticks (times ``tick_ns`` (n,), increasing)
    they hold: the ticks between the last sample of a stretch of truth and the
    first of the next (``segments``, :func:`truth_segments`); after a change of
    ``session``, until the first tick of ``followed_from`` (the ticks from which
    the estimators followed a new session of the robot) in the new stretch.
    Gaps that hold no tick are left out."""
    tick_ns = np.asarray(tick_ns, dtype=np.int64)
    starts = np.flatnonzero(np.diff(segments) != 0) + 1
    ends = sorted(followed_from)
    out = []
    for k, b in enumerate(starts):
        first = int(np.searchsorted(tick_ns, truth_t_ns[b - 1], side="right"))
        end = int(np.searchsorted(tick_ns, truth_t_ns[b], side="left"))
        restart = bool(session[b] != session[b - 1])
        if restart:
            last = starts[k + 1] - 1 if k + 1 < len(starts) else len(truth_t_ns) - 1
            within = int(np.searchsorted(tick_ns, truth_t_ns[last], side="right"))
            end = next((f for f in ends if end <= f < within), end)
        if end > first:
            out.append(TruthGap(first, end, restart))
    return out


def pose_errors(est: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """RMSE, mean and max position error (mm) and heading error (deg) of ``est``
    (k, 3) against ``truth`` (k, 3); rows with NaN are skipped."""
    ok = np.all(np.isfinite(est), axis=1) & np.all(np.isfinite(truth), axis=1)
    if not np.any(ok):
        nan = math.nan
        return {"rmse_mm": nan, "mean_mm": nan, "max_mm": nan, "heading_rmse_deg": nan,
                "heading_mean_deg": nan, "heading_max_deg": nan, "n": 0}  # fmt: skip
    d = np.hypot(est[ok, 0] - truth[ok, 0], est[ok, 1] - truth[ok, 1]) * 1e3
    dyaw = np.abs(motion.wrap_angles(est[ok, 2] - truth[ok, 2]))
    return {
        "rmse_mm": float(np.sqrt(np.mean(d**2))),
        "mean_mm": float(np.mean(d)),
        "max_mm": float(np.max(d)),
        "heading_rmse_deg": float(np.degrees(np.sqrt(np.mean(dyaw**2)))),
        "heading_mean_deg": float(np.degrees(np.mean(dyaw))),
        "heading_max_deg": float(np.degrees(np.max(dyaw))),
        "n": int(ok.sum()),
    }


def format_table(metrics: dict[str, dict[str, float]], baseline: str = "ekf") -> str:
    """A console table of :func:`pose_errors` results per estimator."""
    lines = [
        f"{'estimator':<12} {'RMSE mm':>9} {'mean mm':>9} {'max mm':>9} {'yaw RMSE °':>11}"
        f" {'vs ' + baseline:>9}",
    ]
    base = metrics.get(baseline, {}).get("rmse_mm", math.nan)
    for name, m in metrics.items():
        gain = (1.0 - m["rmse_mm"] / base) * 100.0 if base and math.isfinite(base) else math.nan
        gain_s = "" if name == baseline or not math.isfinite(gain) else f"{gain:+.1f}%"
        lines.append(
            f"{name:<12} {m['rmse_mm']:>9.2f} {m['mean_mm']:>9.2f} {m['max_mm']:>9.2f}"
            f" {m['heading_rmse_deg']:>11.3f} {gain_s:>9}"
        )
    return "\n".join(lines)
