"""The task study offline: an operator model drives a course through the plant,
over the channel's delay models, with no processes.

Nothing here is a second copy: the operator is the live operator's own loop
(:class:`~operator_site.loop.OperatorLoop`, with its estimators, round-trip
compensation and displays), the command source the live one
(:data:`~operator_site.sources.SOURCES`), the robot the plant the simulated
robot's wheels run (:class:`~tp_common.model.plant.Plant`) and held back by
what it hits (:class:`~tp_common.task.RoomContact`: a step that would sink its
footprint into a box, a wall or a walking person is not taken, so a collision
costs time as live), the robot's command gate the live robot's own
(:class:`~remote_site.safety.CommandGate`: newest by ``seq``, freshness,
watchdog, the driver's limits), the links the channel's own
(:class:`~channel.link.Impairer` and its release order: loss, duplication,
delay, reordering or FIFO), and the metrics the one pure function
(:func:`tp_common.task.task_metrics`). What is left out of the live run:
physics beyond that (no sliding along an obstacle, no bounce, people walk
through a robot at rest rather than push it), and the camera.

Time runs in ticks of ``1 / [remote] rate_hz`` (the operator's must be the
same). The robot, at tick ``j``: offers its gate the commands that reached it
and takes the gate's output, takes its pose (the truth plus the configured
noise, sent over the downlink), and steps. A copy the link delivers at time
``T`` is handed over in the tick nearest ``T``, in release order; a command
sent in tick ``s`` reaches the robot in tick ``s + 1`` at the earliest (at
least one tick on the way, as on a wire). The operator wakes in the tick
before each command tick with every pose arrived by then (so the command is
chosen on an estimate that includes them, as live, where poses are fused every
few milliseconds) and in the command tick. Fusing once a command period rather
than every 4 ms changes no command (each is chosen on the same poses) and
costs an AS-EKF with a 1 s horizon a fifth of the updates.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from channel.link import SimulatedLink
from operator_site.loop import Arrival, OperatorLoop, TickInput
from operator_site.sources import MoveAndWaitDriver, PursuitDriver, make_source
from tp_common.config import RunConfig
from tp_common.model.plant import Plant
from tp_common.task import RoomContact, Task, read_task, task_metrics
from tp_common.wire import CmdVel, Pose
from tp_lab.offline import (
    CMD_BYTES,
    OPERATOR,
    POSE_BYTES,
    ROBOT,
    START_NS,
    robot_gate,
    simulated_link,
)


@dataclass
class TaskOutcome:
    """One offline task run."""

    #: The task metrics (:data:`tp_common.task.TASK_METRICS`, and ``completed``)
    #: and the driver's own count of its waits (``driver_waits``).
    metrics: dict[str, float]
    #: The truth (k, 3), one a tick from tick 0.
    truth: np.ndarray
    dt_s: float


def task_config(cfg: RunConfig, display: str, driver: str) -> RunConfig:
    """``cfg`` with the operator model ``driver`` steering on ``display``."""
    op = cfg.operator
    op = dataclasses.replace(op, source=driver, task=dataclasses.replace(op.task, display=display))
    return dataclasses.replace(cfg, operator=op)


def _offline(cfg: RunConfig) -> RunConfig:
    """``cfg`` without what no one looks at offline: the rendered views, and the
    display frames but one a second (a frame rolls the landing pose forward
    through the commands in flight: a seventh of a run's time at 30 Hz)."""
    op = dataclasses.replace(cfg.operator, view_rate_hz=0.0, display_rate_hz=1.0)
    return dataclasses.replace(cfg, operator=op)


def run_task_offline(
    cfg: RunConfig, rng: np.random.Generator, task: Task | None = None
) -> TaskOutcome:
    """Drive ``cfg``'s task (``[operator.task]``) with its operator model, offline.

    Raises
    ------
    ValueError
        When the operator's and the robot's rates differ, or the source is not
        an operator model.
    """
    cfg = _offline(cfg)
    op, remote = cfg.operator, cfg.remote
    if op.rate_hz != remote.rate_hz:
        raise ValueError(f"offline, operator.rate_hz ({op.rate_hz:g}) must be remote.rate_hz")
    task = task if task is not None else read_task(Path(op.task.file))
    dt = remote.dt_s
    rate = remote.rate_hz
    dt_ns = round(dt * 1e9)
    # The channel's own links, drawing from the run's generator, and the robot's
    # own command gate.
    up: SimulatedLink[CmdVel] = simulated_link(cfg.channel.uplink, rng)
    down: SimulatedLink[Pose] = simulated_link(cfg.channel.downlink, rng)
    gate = robot_gate(cfg)
    noise = np.array(
        [math.sqrt(remote.pose_noise_var_m2)] * 2 + [math.sqrt(remote.yaw_noise_var_rad2)]
    )
    plant = Plant(
        cfg.robot, remote.plant_config, dt, np.random.default_rng(rng.integers(2**63)),
        wheel_diameter_ratio=remote.wheel_diameter_ratio, wheelbase_scale=remote.wheelbase_scale,
        contact=RoomContact(remote.room, cfg.robot),
    )  # fmt: skip
    source = make_source(op, cfg.robot, op.command_dt_s)
    if not isinstance(source, PursuitDriver):
        raise ValueError(f"operator.source = {op.source!r} is not an operator model")
    x0 = np.array(plant.x)
    first = Pose(0, START_NS - dt_ns, 0, float(x0[0]), float(x0[1]), float(x0[2]), -1, None, ROBOT)
    loop = OperatorLoop(cfg, source, Arrival(first, START_NS), OPERATOR, START_NS)
    every = op.command_every
    # The longest a run may take: the driver's timeout and the settling, with margin.
    max_ticks = round((op.task.timeout_s + op.settle_s + 5.0) * rate)
    truth = np.zeros((max_ticks + 2, 3))
    robot_tick = 0  # the next tick the robot runs
    seq = 1
    last_cmd_tick = 0  # the tick the last command in flight reaches the robot

    def send(cmds: tuple[CmdVel, ...], tick: int) -> None:
        # Sent in tick ``tick``: the robot, which has run it already, takes a
        # command in the next tick at the earliest (at least one tick on the way).
        nonlocal last_cmd_tick
        for c in cmds:
            for target in up.send(tick * dt, "cmd_vel", CMD_BYTES, c):
                last_cmd_tick = max(last_cmd_tick, tick + 1, round(target * rate))

    def robot_until(last: int) -> None:
        # The robot at tick j: offers the gate the commands that reached it,
        # takes the gate's output, measures its pose and sends it, and steps.
        nonlocal robot_tick, seq
        for j in range(robot_tick, last + 1):
            now_s, wall_ns = j * dt, START_NS + j * dt_ns
            for _, c in up.release((j + 0.5) * dt):
                gate.offer(c, now_s, wall_ns)
            motor = gate.output(now_s, dt)
            x = plant.x
            truth[j] = x
            z = x + rng.normal(0.0, noise)
            p = Pose(seq, wall_ns, j, float(z[0]), float(z[1]), float(z[2]),
                     motor.cmd_seq, None, ROBOT)  # fmt: skip
            down.send(now_s, "pose", POSE_BYTES, p)
            seq += 1
            plant.step(motor.linear_mps, motor.angular_radps)
        robot_tick = last + 1

    def wakes() -> Iterator[int]:
        # Tick 0, then the tick before each command tick (with the poses) and the
        # command tick.
        yield 0
        m = 1
        while True:
            yield m * every - 1
            yield m * every
            m += 1

    for wake in wakes():
        if wake >= max_ticks:
            break
        robot_until(wake)
        arrived: list[Arrival] = []
        if wake % every:  # the poses go in once a command period (one fusion)
            # In release order, each arriving in its tick nearest its delivery.
            for target, p in down.release((wake + 0.5) * dt):
                at = min(round(target * rate), wake)
                arrived.append(Arrival(p, START_NS + at * dt_ns))
        out = loop.advance(TickInput(poses=arrived), START_NS + wake * dt_ns)
        send(out.commands, wake)
        if out.finished:
            break
    # The halt, then the robot runs on until every command in flight has landed
    # and it has come to rest.
    send(tuple(loop.halt(START_NS + robot_tick * dt_ns)), robot_tick)
    end = max(robot_tick, last_cmd_tick) + round(1.0 * rate)
    end = min(end, len(truth) - 1)
    robot_until(end)
    poses = truth[: end + 1]
    t = np.arange(len(poses)) * dt
    m = task_metrics(task, remote.room, cfg.robot, t, poses, completed=not source.gave_up)
    m["driver_waits"] = float(source.stops if isinstance(source, MoveAndWaitDriver) else 0)
    return TaskOutcome(m, poses, dt)


__all__ = ["TaskOutcome", "run_task_offline", "task_config"]
