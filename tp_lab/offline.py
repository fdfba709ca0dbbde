"""The paper's offline workflow made exact: a trajectory, late measurements from a
delay model, and the estimators run over them tick by tick.

Deterministic for a seed and much faster than real time. It uses the same delay
models (:mod:`tp_common.model.delays`), the same motion model and estimators
(:mod:`estimator`) and the same error metrics (:mod:`operator_site.metrics`) as a
live run: nothing here is a second copy of them. The link is the channel's own
(:class:`~channel.link.Impairer` for loss, duplication, delay, FIFO or
reordering and bandwidth, and the scheduler's release order), in simulated
time, and the robot takes its commands through its own
:class:`~remote_site.safety.CommandGate` (ordering, freshness, watchdog, the
driver's limits).

Time runs in ticks of ``dt_s``: a message sent in tick ``i`` is sent at ``i *
dt_s``, and a copy the link delivers at time ``T`` is handed over in the tick
nearest ``T`` (its first tick ``j`` with ``T <= (j + 1/2) * dt_s``), in the
order the channel releases them.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from channel.link import Impairer, SimulatedLink
from estimator import motion
from estimator.base import Estimator
from operator_site.roundtrip import CommandTimeline
from remote_site.safety import CommandGate
from tp_common.config import LinkConfig, RobotConfig, RunConfig, parse_config
from tp_common.model.delays import DelayModel
from tp_common.model.loss import LossModel
from tp_common.model.plant import Plant
from tp_common.trajectory import Trajectory
from tp_common.wire import BadMessages, CmdVel, Pose, encode_cmd_vel, encode_pose

log = logging.getLogger("tp-lab")

#: Wall-clock time (ns) of tick 0 offline: any time serves, only differences count.
START_NS = 1_000_000_000_000
#: The session names of the offline robot and operator.
ROBOT, OPERATOR = "robot-offline", "operator-offline"
#: Sizes on the wire (bytes) of a pose and of a command: what the link is told
#: (only bulk topics are held by a bandwidth cap, so these move nothing today).
POSE_BYTES = len(encode_pose(Pose(0, START_NS, 0, 0.0, 0.0, 0.0, -1, None, ROBOT)))
CMD_BYTES = len(encode_cmd_vel(CmdVel(0, START_NS, 0.0, 0.0, OPERATOR)))

T = TypeVar("T")


@functools.cache
def _plain_link() -> LinkConfig:
    # What a bare delay model means offline: independent delays, no duplicates,
    # no cap (the paper's setting); loss as the caller gives it.
    link = parse_config({}).channel.downlink
    return dataclasses.replace(link, reorder=True, duplicate_prob=0.0, bandwidth_bytes_per_s=0.0)


def simulated_link(
    link: LinkConfig | DelayModel, rng: np.random.Generator, loss: LossModel | None = None
) -> SimulatedLink[Any]:
    """The channel's link in simulated time, drawing from ``rng``.

    ``link`` is a direction's configuration (all of it is honoured: loss,
    duplication, delay, reordering or FIFO, bandwidth), or a bare delay model:
    a link with that delay, independent per message, no duplicates and no cap.
    ``loss``, when given, is the loss model in place of the configuration's.
    """
    if isinstance(link, LinkConfig):
        return SimulatedLink(Impairer(link, rng, loss=loss))
    return SimulatedLink(Impairer(_plain_link(), rng, delay=link, loss=loss))


def robot_gate(cfg: RunConfig, bad: BadMessages | None = None) -> CommandGate:
    """The robot's own command gate as the robot builds it from ``cfg``: the
    driver's limits, the watchdog and the age check of ``[remote]``; refused
    commands are counted in ``bad`` (a counter of its own if not given)."""
    return CommandGate(
        cfg.robot,
        cfg.remote.watchdog_timeout_s,
        BadMessages(log) if bad is None else bad,
        cfg.remote.max_command_age_s,
    )


def deliveries_by_tick(link: SimulatedLink[T], dt_s: float, start: int = 0) -> Iterator[list[T]]:
    """What ``link`` hands over in each tick from ``start`` on (forever), in release
    order: a copy delivered at ``T`` in its tick nearest ``T``."""
    t = start
    while True:
        yield [item for _, item in link.release((t + 0.5) * dt_s)]
        t += 1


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
    link: LinkConfig,
    rng: np.random.Generator,
    gate: CommandGate,
) -> tuple[np.ndarray, np.ndarray]:
    """The commands the robot applies, tick by tick, when ``sent`` (k, 2), one a
    tick (``seq`` = its index, stamped when sent), cross the uplink ``link`` and
    reach ``gate`` (:func:`robot_gate`); and the ``seq`` each comes from (-1
    before the first).

    Each tick offers the gate the commands arriving in it, then takes its
    output: the newest command by ``seq`` (an older, late or duplicated copy is
    refused), through the driver's limits, braking when none came for the
    watchdog's timeout; before the first arrival the robot stands still.
    """
    k = len(sent)
    dt_ns = dt_s * 1e9
    up: SimulatedLink[CmdVel] = simulated_link(link, rng)
    for i in range(k):
        stamp = START_NS + round(i * dt_ns)
        up.send(i * dt_s, "cmd_vel", CMD_BYTES,
                CmdVel(i, stamp, float(sent[i, 0]), float(sent[i, 1]), OPERATOR))  # fmt: skip
    out = np.zeros((k, 2))
    seqs = np.full(k, -1, dtype=int)
    for t, arrived in zip(range(k), deliveries_by_tick(up, dt_s), strict=False):
        now_s, wall_ns = t * dt_s, START_NS + round(t * dt_ns)
        for cmd in arrived:
            gate.offer(cmd, now_s, wall_ns)
        motor = gate.output(now_s, dt_s)
        out[t] = motor.linear_mps, motor.angular_radps
        seqs[t] = motor.cmd_seq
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
    link: LinkConfig | DelayModel,
    rng: np.random.Generator,
    noise_std: tuple[float, float, float] = (1.892e-3, 1.892e-3, 1e-3),
    loss: LossModel | None = None,
) -> list[list[Arrival]]:
    """One noisy measurement per tick, sent over the downlink ``link`` (a
    direction's configuration, or a bare delay model: :func:`simulated_link`;
    ``loss`` in place of its loss model).

    Returns, for every tick 0..k, the measurements arriving in it, in the order
    the channel releases them (by delivery time); a duplicated one arrives
    twice. Arrivals after the last tick are dropped. The default noise is the
    paper's motion capture (variance 3.58 mm^2).
    """
    k = len(traj.truth)
    dt = traj.dt_s
    noise = rng.normal(0.0, noise_std, size=(k, 3))
    down: SimulatedLink[int] = simulated_link(link, rng, loss)
    for i in range(k):
        down.send(i * dt, "pose", POSE_BYTES, i)
    out: list[list[Arrival]] = []
    for t, arrived in zip(range(k), deliveries_by_tick(down, dt), strict=False):
        tick = []
        for i in arrived:
            z = traj.truth[i] + noise[i]
            z[2] = motion.wrap_angle(float(z[2]))
            tick.append(Arrival(i, i, t, z))
        out.append(tick)
    return out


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
