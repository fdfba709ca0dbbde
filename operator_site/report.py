"""What a run of the operator's loop measured: each estimator's error against
the ground truth, the landing pose's error, and the run as a trajectory to
replay offline. Pure: arrays in, figures out; the node writes the files."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from operator_site.loop import OperatorLoop
from operator_site.metrics import interpolate_truth, pose_errors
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


def evaluate(loop: OperatorLoop) -> Evaluation:
    """Errors of ``loop``'s estimates against the truth it received."""
    rec, dt = loop.recorder, loop.dt_s
    n = rec.n
    truth_t, truth, truth_cmd = loop.truth_arrays()
    if len(truth_t) < 2 or n == 0:
        return Evaluation({}, math.nan, None)
    ref = interpolate_truth(rec.tick_ns[:n], truth_t, truth)
    metrics = {name: pose_errors(rec.tracks[name][:n], ref) for name in loop.track_names}
    landing_rmse = landing_rmse_mm(loop.landings, truth, truth_cmd)
    # The run as a trajectory (truth at each tick, the command the robot applied
    # in it), to replay offline through the same models and estimators.
    ok = np.all(np.isfinite(ref), axis=1)
    if ok.sum() >= 2:
        first_ok, last_ok = int(np.argmax(ok)), len(ok) - int(np.argmax(ok[::-1]))
        seg = slice(first_ok, last_ok)
        if np.all(ok[seg]):
            applied = applied_from_truth(loop, truth_t, truth_cmd)
            traj = Trajectory(ref[seg], applied[seg][:-1], dt)
            return Evaluation(metrics, landing_rmse, traj, first_ok * dt)
    return Evaluation(metrics, landing_rmse, None)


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
    landings: list[tuple[int, float, float]], truth: np.ndarray, truth_cmd: np.ndarray
) -> float:
    """RMSE (mm) of each predicted landing pose against where the robot was when
    it first applied that command (or a newer one): the truth just before."""
    if not landings or len(truth_cmd) < 2:
        return math.nan
    applied = np.maximum.accumulate(truth_cmd)
    errs = []
    for s, x, y in landings:
        i = int(np.searchsorted(applied, s, side="left"))
        if 1 <= i < len(applied):
            errs.append(math.hypot(truth[i - 1, 0] - x, truth[i - 1, 1] - y))
    return float(np.sqrt(np.mean(np.square(errs))) * 1e3) if errs else math.nan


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


__all__ = ["Evaluation", "applied_from_truth", "evaluate", "landing_rmse_mm", "percentiles"]
