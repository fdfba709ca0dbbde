"""The paper's offline workflow made exact: a trajectory, late measurements from a
delay model, and the estimators run over them tick by tick.

Deterministic for a seed and much faster than real time. It uses the same delay
models (:mod:`tp_common.model.delays`), the same motion model and estimators
(:mod:`estimator`) and the same error metrics (:mod:`operator_site.metrics`) as a
live run: nothing here is a second copy of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimator import motion
from estimator.base import Estimator
from operator_site.roundtrip import CommandTimeline
from tp_common.config import RobotConfig
from tp_common.model.delays import DelayModel
from tp_common.model.loss import LossModel
from tp_common.model.plant import Plant
from tp_common.trajectory import Trajectory


@dataclass(frozen=True)
class Arrival:
    """A measurement as it reaches the operator: taken at ``taken_tick``, arriving
    at ``arrival_tick`` (so its lag is their difference); ``seq`` is its id."""

    seq: int
    taken_tick: int
    arrival_tick: int
    z: np.ndarray


def simulate_trajectory(
    commands: np.ndarray,
    dt_s: float,
    rng: np.random.Generator,
    slip_std: tuple[float, float, float] = (2e-5, 2e-5, 5e-5),
    x0: np.ndarray | None = None,
    plant: Plant | None = None,
) -> Trajectory:
    """The truth when the robot is given ``commands`` (k, 2), one a tick: through
    ``plant`` (the robot as it really moves: its driver's limits, its wheels,
    its disturbance), or without one through the motion model itself, with
    random slip per tick on top (standard deviations of x, y (m) and yaw (rad)).
    A plant starts at its own pose; ``x0`` is for the motion model."""
    truth = np.zeros((len(commands) + 1, 3))
    truth[0] = (np.zeros(3) if x0 is None else x0) if plant is None else plant.x
    slip = rng.normal(0.0, slip_std, size=(len(commands), 3))
    for i, u in enumerate(commands):
        if plant is None:
            nxt = motion.step(truth[i], u, dt_s)
        else:
            # The slip moves the truth the plant goes on from.
            plant.x = truth[i]
            nxt = plant.step(float(u[0]), float(u[1]))
        truth[i + 1] = nxt + slip[i]
        truth[i + 1, 2] = motion.wrap_angle(float(truth[i + 1, 2]))
    return Trajectory(truth, np.asarray(commands, dtype=float), dt_s)


def applied_commands(
    sent: np.ndarray,
    dt_s: float,
    delay: DelayModel,
    rng: np.random.Generator,
    loss: LossModel | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The commands the robot applies, tick by tick, when ``sent`` (k, 2), one a
    tick, cross an uplink with ``delay`` and ``loss``, and the index in ``sent``
    (its ``seq``) of each (-1 before the first arrival).

    As the robot's command gate does, each tick applies the newest command (by
    sequence) that has arrived; an older one arriving late is ignored; before
    the first arrival the robot stands still.
    """
    k = len(sent)
    rate = 1.0 / dt_s
    arrivals: list[list[int]] = [[] for _ in range(k)]
    for i in range(k):
        if loss is not None and loss.lost(rng):
            continue
        a = i + round(delay.sample(rng) * rate)
        if a < k:
            arrivals[a].append(i)
    out = np.zeros_like(np.asarray(sent, dtype=float))
    seqs = np.full(k, -1, dtype=int)
    newest = -1
    for t in range(k):
        if arrivals[t]:
            newest = max(newest, *arrivals[t])
        if newest >= 0:
            out[t] = sent[newest]
            seqs[t] = newest
    return out, seqs


def compensated_commands(
    sent: np.ndarray,
    applied_seq: np.ndarray,
    arrivals: list[list[Arrival]],
    robot: RobotConfig,
    dt_s: float,
    uplink: DelayModel,
) -> np.ndarray:
    """The commands (k, 2) the estimators predict with: round-trip compensation
    exactly as the live operator does it (:class:`~operator_site.roundtrip.CommandTimeline`),
    from the commands ``sent`` and the ``cmd_seq`` echoes the measurements carry
    (``applied_seq`` at the tick each was taken), heard when they arrive."""
    timeline = CommandTimeline(robot, dt_s, uplink)
    dt_ns = dt_s * 1e9
    out = np.zeros((len(sent), 2))
    for t in range(len(sent)):
        for a in arrivals[t] if t < len(arrivals) else ():
            if a.taken_tick < len(applied_seq) and applied_seq[a.taken_tick] >= 0:
                timeline.echo(int(applied_seq[a.taken_tick]), round(a.taken_tick * dt_ns))
        timeline.sent(t, t, round(t * dt_ns), (float(sent[t, 0]), float(sent[t, 1])))
        out[t] = timeline.applied(t)
    return out


def late_measurements(
    traj: Trajectory,
    delay: DelayModel,
    rng: np.random.Generator,
    noise_std: tuple[float, float, float] = (1.892e-3, 1.892e-3, 1e-3),
    loss: LossModel | None = None,
) -> list[list[Arrival]]:
    """One noisy measurement per tick, each delayed by a draw of ``delay`` and
    lost as ``loss`` decides (the channel's own models).

    Returns, for every tick 0..k, the measurements arriving in it (in the order
    the channel would release them: by arrival time, then by seq). Arrivals
    after the last tick are dropped. The default noise is the paper's motion
    capture (variance 3.58 mm^2).
    """
    k = len(traj.truth)
    rate = 1.0 / traj.dt_s
    per_tick: list[list[tuple[float, Arrival]]] = [[] for _ in range(k)]
    noise = rng.normal(0.0, noise_std, size=(k, 3))
    for i in range(k):
        if loss is not None and loss.lost(rng):
            continue
        d = delay.sample(rng)
        arrival = i + round(d * rate)
        if arrival >= k:
            continue
        z = traj.truth[i] + noise[i]
        z[2] = motion.wrap_angle(float(z[2]))
        per_tick[arrival].append((d, Arrival(i, i, arrival, z)))
    return [[a for _, a in sorted(ev, key=lambda e: (e[0], e[1].seq))] for ev in per_tick]


def run_estimators(
    estimators: dict[str, Estimator],
    traj: Trajectory,
    arrivals: list[list[Arrival]],
) -> dict[str, np.ndarray]:
    """Run every estimator over the trajectory; their estimates (k+1, 3) per tick.

    Tick ``t`` is processed as the live operator does: predict with the command
    of the previous tick, then fuse the measurements arriving in the tick.

    The estimators are independent, so each runs over the whole trajectory in
    turn rather than all of them tick by tick: the same inputs in the same
    order, so the same estimates, but one filter's state (an AS-EKF's
    covariance is about a megabyte) stays in the CPU's cache, a quarter less
    time for Table 1's estimators. The measurements of each tick are batched
    once for all of them.
    """
    k = len(traj.truth)
    batches: list[tuple[np.ndarray, list[int], list[int]] | None] = [None] * k
    for t in range(1, k):
        ev = arrivals[t]
        if ev:
            zs = np.array([a.z for a in ev])
            batches[t] = (zs, [a.arrival_tick - a.taken_tick for a in ev], [a.seq for a in ev])
    commands = list(traj.commands[: k - 1])  # row views, one a tick
    out = {}
    for name, est in estimators.items():
        track = np.zeros((k, 3))
        track[0] = est.x
        for t in range(1, k):
            est.predict(commands[t - 1], traj.dt_s)
            batch = batches[t]
            if batch is not None:
                est.update_batch(*batch)
            track[t] = est.x
        out[name] = track
    return out
