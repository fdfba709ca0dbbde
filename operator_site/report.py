"""What a run of the operator's loop measured: each estimator's error against
the ground truth, the landing pose's error, the gaps in the truth, and the run
as a trajectory to replay offline. Pure: arrays in, figures out; the node
writes the files.

A gap in the truth (the robot restarted, or its truth stopped for a while:
:mod:`operator_site.metrics`) is left out of every estimator's figures and
reported on its own (:meth:`Evaluation.gaps_summary`): how long it was, and
after a restart how soon each estimator was back to its steady error.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from operator_site.loop import OperatorLoop
from operator_site.metrics import (
    TruthGap,
    interpolate_truth,
    pose_errors,
    truth_gaps,
    truth_segments,
)
from operator_site.sources import EStopHold, MoveAndWaitDriver, PursuitDriver
from tp_common.model.drive import DriveLimiter
from tp_common.task import read_task, task_metrics
from tp_common.trajectory import Trajectory


@dataclass(frozen=True)
class Evaluation:
    """The errors of a run against its ground truth."""

    #: :func:`operator_site.metrics.pose_errors` by estimator.
    metrics: dict[str, dict[str, float]]
    #: RMSE (mm) of the landing poses drawn (NaN without truth).
    landing_rmse_mm: float
    #: Truth at each tick and the command the robot applied in it, over the
    #: ticks the truth covers; ``None`` when it covers fewer than two.
    trajectory: Trajectory | None
    #: Run time of the trajectory's first tick (s).
    trajectory_t0_s: float = 0.0
    #: The gaps in the truth, left out of :attr:`metrics`, for ``metrics.json``:
    #: how many, their ticks and seconds in all, and each one's run times (s),
    #: ticks, whether it was a restart and, after a restart, each estimator's
    #: :func:`recovery`.
    gaps: dict[str, object] = field(default_factory=lambda: gaps_summary([], [], 0.0))


#: After a restart, an estimator is back when its mean error over this window
#: (s) is within :data:`BACK_FACTOR` of its steady mean error (at least
#: :data:`BACK_FLOOR_MM`); the steady error leaves out :data:`AFTER_S` after
#: every restart.
BACK_WINDOW_S = 0.5
BACK_FACTOR = 2.0
BACK_FLOOR_MM = 1.0
AFTER_S = 5.0


def evaluate(loop: OperatorLoop, *, trajectory: bool = True) -> Evaluation:
    """Errors of ``loop``'s estimates against the truth it received; the ticks
    with no truth of the session the estimators followed left out. Without
    ``trajectory`` (``metrics.json``'s snapshots) the run is not rebuilt as a
    trajectory: that takes a Python step of the drive limiter per tick, and
    the rest is vectorised."""
    rec, dt = loop.recorder, loop.dt_s
    n = rec.n
    truth = loop.truth_record()
    truth_t, truth_cmd = truth.stamp_ns, truth.cmd_seq
    if len(truth_t) < 2 or n == 0:
        return Evaluation({}, math.nan, None)
    tick_ns = rec.tick_ns[:n]
    segments = truth_segments(truth_t, truth.session, truth.step)
    ref = interpolate_truth(tick_ns, truth_t, truth.pose, segments)
    gaps = truth_gaps(tick_ns, truth_t, truth.session, segments, loop.followed_from)
    for g in gaps:
        ref[g.first : g.end] = np.nan
    tracks = {name: rec.tracks[name][:n] for name in loop.track_names}
    metrics = {name: pose_errors(est, ref) for name, est in tracks.items()}
    errors = {name: np.hypot(*(est[:, :2] - ref[:, :2]).T) * 1e3 for name, est in tracks.items()}
    summary = gaps_summary(gaps, [_gap_row(g, errors, gaps, dt) for g in gaps], dt)
    landing_rmse = landing_rmse_mm(loop.landings, truth.pose, truth_cmd, segments)
    # The run as a trajectory (truth at each tick, the command the robot applied
    # in it), to replay offline through the same models and estimators: its
    # longest stretch with truth (a trajectory cannot jump a gap).
    ok = np.all(np.isfinite(ref), axis=1)
    first_ok, last_ok = longest_run(ok)
    if trajectory and last_ok - first_ok >= 2:
        seg = slice(first_ok, last_ok)
        applied = applied_from_truth(loop, truth_t, truth_cmd)
        traj = Trajectory(ref[seg], applied[seg][:-1], dt)
        return Evaluation(metrics, landing_rmse, traj, first_ok * dt, summary)
    return Evaluation(metrics, landing_rmse, None, gaps=summary)


def gaps_summary(
    gaps: Sequence[TruthGap], rows: list[dict[str, object]], dt_s: float
) -> dict[str, object]:
    """:attr:`Evaluation.gaps` of ``gaps`` and their ``rows`` (:func:`_gap_row`),
    for ticks of ``dt_s`` (s)."""
    ticks = sum(g.end - g.first for g in gaps)
    return {"count": len(gaps), "ticks": ticks, "seconds": ticks * dt_s, "gaps": rows}


def _gap_row(
    g: TruthGap, errors: dict[str, np.ndarray], gaps: list[TruthGap], dt_s: float
) -> dict[str, object]:
    """One gap for ``metrics.json``: its run times (s), ticks, whether it was a
    restart, and after one each estimator's :func:`recovery`."""
    row: dict[str, object] = {
        "start_s": g.first * dt_s,
        "end_s": g.end * dt_s,
        "ticks": g.end - g.first,
        "seconds": (g.end - g.first) * dt_s,
        "restart": g.restart,
    }
    if g.restart:
        after = round(AFTER_S / dt_s)
        steady = np.ones(len(next(iter(errors.values()), ())), dtype=bool)
        for other in gaps:
            if other.restart:
                steady[other.end : other.end + after] = False
        row["after"] = {name: recovery(e, g.end, steady, dt_s) for name, e in errors.items()}
    return row


def recovery(errors_mm: np.ndarray, end: int, steady: np.ndarray, dt_s: float) -> dict[str, float]:
    """How an estimator came back after a restart whose gap ends at tick ``end``.

    ``errors_mm`` (n,): its position error at each tick (NaN without truth);
    ``steady`` (n,): the ticks its steady error is taken over.

    Returns ``steady_mean_mm`` (its mean error over the ``steady`` ticks),
    ``mean_mm_after`` (over the :data:`AFTER_S` after ``end``) and
    ``recovered_s``: the time from ``end`` to the first window of
    :data:`BACK_WINDOW_S` whose mean error is within :data:`BACK_FACTOR` of its
    steady one (at least :data:`BACK_FLOOR_MM`); NaN if none before the run ends.
    """
    e = np.asarray(errors_mm, dtype=float)
    known = np.isfinite(e)
    base = e[steady & known]
    steady_mm = float(base.mean()) if base.size else math.nan
    after = e[end : end + round(AFTER_S / dt_s)]
    after = after[np.isfinite(after)]
    mean_after = float(after.mean()) if after.size else math.nan
    w = max(1, round(BACK_WINDOW_S / dt_s))
    tail = e[end:]
    recovered = math.nan
    if len(tail) >= w and math.isfinite(steady_mm):
        bound = BACK_FACTOR * max(steady_mm, BACK_FLOOR_MM)
        # Window means by cumulative sums; a window with a tick without truth
        # (NaN) is no window.
        c = np.concatenate([[0.0], np.cumsum(np.nan_to_num(tail, nan=0.0))])
        holes = np.concatenate([[0], np.cumsum(np.isnan(tail))])
        means = (c[w:] - c[:-w]) / w
        back = np.flatnonzero((means <= bound) & (holes[w:] == holes[:-w]))
        if back.size:
            recovered = float(back[0] * dt_s)
    return {"steady_mean_mm": steady_mm, "mean_mm_after": mean_after, "recovered_s": recovered}


def longest_run(ok: np.ndarray) -> tuple[int, int]:
    """The start and end (exclusive) of the longest run of True in ``ok`` (n,);
    (0, 0) if there is none (the first such run if several are as long)."""
    if not np.any(ok):
        return 0, 0
    d = np.diff(np.concatenate([[0], np.asarray(ok, dtype=np.int8), [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    k = int(np.argmax(ends - starts))
    return int(starts[k]), int(ends[k])


def task_summary(loop: OperatorLoop) -> dict[str, float] | None:
    """The task metrics (:func:`tp_common.task.task_metrics`) of a run an operator
    model drove, from the truth the operator received; None for other sources.

    Times are from the run's tick 0 (the task's start); the people are where
    the robot's simulation had them, its time at a truth stamp taken from the
    newest pose's step (the robot's loop keeps real time)."""
    src = loop.source
    src = src.inner if isinstance(src, EStopHold) else src
    if not isinstance(src, PursuitDriver):
        return None
    cfg = loop.cfg
    stamps, truth, _ = loop.truth_arrays()
    keep = stamps >= loop.start_ns
    stamps, truth = stamps[keep], truth[keep]
    link = loop.link
    t_s = (stamps - loop.start_ns) * 1e-9
    sim_t_s = link.newest_step * cfg.remote.dt_s + (stamps - link.newest_stamp) * 1e-9
    task = read_task(Path(cfg.operator.task.file))
    m = task_metrics(task, cfg.remote.room, cfg.robot, t_s, truth, completed=not src.gave_up,
                     sim_t_s=sim_t_s)  # fmt: skip
    m["driver_waits"] = float(src.stops if isinstance(src, MoveAndWaitDriver) else 0)
    return m


def landing_rmse_mm(
    landings: list[tuple[int, float, float]],
    truth: np.ndarray,
    truth_cmd: np.ndarray,
    segments: np.ndarray | None = None,
) -> float:
    """RMSE (mm) of each predicted landing pose against where the robot was when
    it first applied that command (or a newer one): the truth just before,
    unless that is of another stretch of truth (``segments``: a gap between)."""
    if not landings or len(truth_cmd) < 2:
        return math.nan
    applied = np.maximum.accumulate(truth_cmd)
    drawn = np.array(landings, dtype=float).reshape(-1, 3)
    i = np.searchsorted(applied, drawn[:, 0].astype(np.int64), side="left")
    ok = (i >= 1) & (i < len(applied))
    i = i[ok]
    if segments is not None:
        same = segments[i - 1] == segments[i]
        i, drawn = i[same], drawn[ok][same]
    else:
        drawn = drawn[ok]
    if len(i) == 0:
        return math.nan
    errs = np.hypot(truth[i - 1, 0] - drawn[:, 1], truth[i - 1, 1] - drawn[:, 2])
    return float(np.sqrt(np.mean(np.square(errs))) * 1e3)


def applied_from_truth(
    loop: OperatorLoop, truth_t: np.ndarray, truth_cmd: np.ndarray
) -> np.ndarray:
    """The commands (n, 2) the robot applied in each tick: the command the
    truth's ``cmd_seq`` names at that time, through the driver's limits."""
    rec, commands, dt = loop.recorder, loop.commands, loop.dt_s
    n = rec.n
    idx = np.clip(np.searchsorted(truth_t, rec.tick_ns[:n], side="right") - 1, 0, None)
    limiter = DriveLimiter(loop.cfg.robot)
    out = np.zeros((n, 2))
    for i in range(n):
        s = int(truth_cmd[idx[i]])
        target = commands[s] if 0 <= s < len(commands) else (0.0, 0.0)
        out[i] = limiter.step(*target, dt)
    return out


def percentiles(values: Iterable[float], scale: float = 1.0) -> dict[str, float]:
    """Count, mean, median, 99th percentile and maximum of ``values`` times ``scale``."""
    a = np.fromiter(values, dtype=float) * scale
    if a.size == 0:
        return {"n": 0, "mean": math.nan, "p50": math.nan, "p99": math.nan, "max": math.nan}
    return {
        "n": int(a.size),
        "mean": float(a.mean()),
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


__all__ = [
    "Evaluation",
    "applied_from_truth",
    "evaluate",
    "gaps_summary",
    "landing_rmse_mm",
    "longest_run",
    "percentiles",
    "recovery",
]
