"""The robot's control loop without a network: one step of the simulation per tick.

:class:`RemoteLoop` steps the simulated robot with the gate's motor command and
returns what the robot sends this step as typed wire messages (:class:`Outbox`).
It holds no Zenoh session and never sleeps: the caller passes the time in (the
monotonic time the gate's watchdog reads, and the stamp of the step) and
publishes what comes out, so a test drives it with commands offered to its gate
and synthetic times. The loop measures its own sections with a performance
counter and the process's CPU time, both injectable.

Rates: pose and truth go out every step, odometry (integrated every step) and
camera requests at their own rates, contacts are looked at
:data:`COLLISION_CHECK_HZ` times a second and the statistics go out once a
second of steps. A sensor at ``f`` Hz publishes at the steps where
``floor(step * f / rate_hz)`` increases, so its mean rate is exact even when
``f`` does not divide the step rate.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from estimator.motion import wrap_angle
from remote_site.collisions import COLLISION_QUIET_S, CollisionCounter
from remote_site.noise import NormalBlocks
from remote_site.odometry import Odometer
from remote_site.safety import CommandGate
from remote_site.sim import RobotSim
from tp_common.config import RemoteConfig, RobotConfig
from tp_common.model.render import FrameRequest
from tp_common.wire import BadMessages, Collision, Odometry, Pose, RemoteStats

log = logging.getLogger("tp-remote")

#: How often contacts are looked at (Hz). At the robot's speeds (<= 0.5 m/s) a
#: collision lasts far longer than 10 ms; looking every step would cost the loop
#: about 3 % of its time for nothing.
COLLISION_CHECK_HZ = 100.0
#: The sections of one loop iteration whose time is measured and published.
SECTIONS = ("physics", "pose", "odom", "world", "camera", "stats")


class Schedule:
    """When a sensor at ``sensor_hz`` publishes in a loop stepping at ``rate_hz``.

    Parameters
    ----------
    rate_hz : float
        Step rate (Hz).
    sensor_hz : float
        Sensor rate (Hz); 0 never publishes, and above ``rate_hz`` it publishes
        every step.
    """

    def __init__(self, rate_hz: float, sensor_hz: float) -> None:
        self._ratio = min(sensor_hz / rate_hz, 1.0)

    def due(self, step: int) -> bool:
        """Whether the sensor publishes at ``step`` (the first step is 1)."""
        r = self._ratio
        return r > 0.0 and math.floor(step * r) > math.floor((step - 1) * r)


class SectionTimer:
    """Accumulates the time of each section of the loop (ns) between reports.

    The loop adds what it computes; the node that publishes its output adds the
    time of sending each section's messages to the same section.
    """

    def __init__(self) -> None:
        self.total_ns = dict.fromkeys(SECTIONS, 0)
        self.steps = 0

    def report_us(self) -> dict[str, float]:
        """Mean time per step of each section since the last report (µs); starts afresh."""
        n = max(self.steps, 1)
        out = {k: v / n / 1e3 for k, v in self.total_ns.items()}
        for k in self.total_ns:  # in place: callers hold a reference
            self.total_ns[k] = 0
        self.steps = 0
        return out


class Pacing(Protocol):
    """How the loop is kept in time, as its statistics report it
    (:class:`tp_common.timing.RateLoop` is one)."""

    @property
    def deadline_misses(self) -> int:
        """Periods longer than two nominal ones, since the start."""
        ...

    def recent_percentiles_ms(
        self, n: int, q: tuple[float, ...] = (50.0, 99.0)
    ) -> tuple[float, ...]:
        """Percentiles of the absolute period error over the last ``n`` periods (ms)."""
        ...

    def summary(self) -> str:
        """One line for the console."""
        ...


class FrameCounters(Protocol):
    """The camera's counters (:class:`remote_site.camera.CameraWorker` has them)."""

    @property
    def frames(self) -> int:
        """Frames rendered."""
        ...

    @property
    def skipped(self) -> int:
        """Frames due while one was still being rendered, skipped."""
        ...


@dataclass(frozen=True, slots=True)
class Outbox:
    """What the robot sends after one step.

    Attributes
    ----------
    truth, pose:
        The true pose and the measured (noisy) one, every step.
    truth_batch:
        The true poses of the steps since the last batch, oldest first, at the
        steps a truth message is due (``[remote] truth_rate_hz``).
    odom:
        Wheel odometry, at the steps it is due.
    collisions:
        Collisions that began at this step (when contacts were looked at).
    stats:
        The loop's statistics, once a second of steps.
    frame:
        What the camera is to render, at the steps a frame is due (camera on only).
    """

    truth: Pose
    pose: Pose
    odom: Odometry | None = None
    collisions: tuple[Collision, ...] = ()
    stats: RemoteStats | None = None
    frame: FrameRequest | None = None
    truth_batch: tuple[Pose, ...] = ()


def make_sim(robot: RobotConfig, remote: RemoteConfig) -> RobotSim:
    """The robot's simulation as ``[remote]`` describes it: its step, errors, plant
    and room. The plant's disturbance draws from the third stream of the seed
    (the loop's pose noise and slip are the first two)."""
    plant_seed = np.random.SeedSequence(remote.seed).spawn(3)[2]
    return RobotSim(
        robot,
        remote.dt_s,
        wheel_diameter_ratio=remote.wheel_diameter_ratio,
        wheelbase_scale=remote.wheelbase_scale,
        room=remote.room,
        plant=remote.plant_config,
        rng=np.random.default_rng(plant_seed),
    )


class RemoteLoop:
    """The robot's loop: steps ``sim`` with ``gate``'s command and says what to send.

    Parameters
    ----------
    robot : RobotConfig
        Nominal geometry (for the odometry).
    remote : RemoteConfig
        Step rate, noise and seed, sensor rates.
    sim : RobotSim
        The simulation; the caller owns (and closes) it.
    gate : CommandGate
        Where received commands and e-stops are offered (from any thread).
    bad : BadMessages
        The counter of dropped messages the gate and the receivers share.
    pacing : Pacing
        The timing figures of the statistics.
    camera : FrameCounters, optional
        The camera's counters; ``None``: the camera is off and no frame is requested.
    perf_ns, cpu_s : callable
        The performance counter sections are timed with (ns) and the process's
        CPU time (s).
    sender : str
        This run of the robot (its poses carry it: a restarted robot counts
        ``seq`` from 0 again, under a new one).
    """

    def __init__(
        self,
        robot: RobotConfig,
        remote: RemoteConfig,
        sim: RobotSim,
        gate: CommandGate,
        bad: BadMessages,
        pacing: Pacing,
        *,
        camera: FrameCounters | None = None,
        perf_ns: Callable[[], int] = time.perf_counter_ns,
        cpu_s: Callable[[], float] = time.process_time,
        sender: str = "",
    ) -> None:
        self.sim = sim
        self.sender = sender
        self.gate = gate
        self.bad = bad
        self._pacing = pacing
        self._camera = camera
        self._perf_ns = perf_ns
        self._cpu_s = cpu_s
        self._dt_s = remote.dt_s
        # Independent streams: adding a sensor's noise does not change another's.
        pose_seed, slip_seed = np.random.SeedSequence(remote.seed).spawn(2)
        pos_std = math.sqrt(remote.pose_noise_var_m2)
        yaw_std = math.sqrt(remote.yaw_noise_var_rad2)
        self._pose_noise = NormalBlocks(
            np.random.default_rng(pose_seed), (pos_std, pos_std, yaw_std)
        )
        self._cov = (remote.pose_noise_var_m2, 0.0, 0.0,
                     0.0, remote.pose_noise_var_m2, 0.0,
                     0.0, 0.0, remote.yaw_noise_var_rad2)  # fmt: skip
        self.odometer = Odometer(
            robot, remote.wheel_slip_std, np.random.default_rng(slip_seed), sim.pose()
        )
        self.collisions = CollisionCounter(max(1, round(COLLISION_QUIET_S / self._dt_s)))
        self._odom_due = Schedule(remote.rate_hz, remote.odom_rate_hz).due
        self._truth_due = Schedule(remote.rate_hz, remote.truth_rate_hz).due
        self._truths: list[Pose] = []
        self._contacts_due = Schedule(remote.rate_hz, COLLISION_CHECK_HZ).due
        self._camera_due = Schedule(remote.rate_hz, remote.camera_rate_hz).due
        self._stats_every = max(1, round(remote.rate_hz))
        self.timer = SectionTimer()
        #: Steps taken.
        self.step = 0
        #: Odometry messages sent.
        self.odom_sent = 0
        self._stats_seq = 0
        # Where the CPU share's window began: CPU time (s) and monotonic time (s).
        self._cpu_mark = 0.0
        self._wall_mark = 0.0

    def tick(self, now_s: float, stamp_ns: int) -> Outbox:
        """Take one step and return what to send.

        Parameters
        ----------
        now_s : float
            Monotonic time at the start of the step (s, ``time.monotonic()``):
            the gate's watchdog judges the freshness of commands by it.
        stamp_ns : int
            Wall-clock time the step was due (ns, ``time.time_ns()``): every
            message of the step carries it.
        """
        if self.step == 0:
            self._cpu_mark, self._wall_mark = self._cpu_s(), now_s
        clock = self._perf_ns
        t0 = clock()
        motor = self.gate.output(now_s, self._dt_s)
        self.sim.step(motor.linear_mps, motor.angular_radps)
        self.step += 1
        step = self.step
        t1 = clock()
        truth, pose = self._poses(step, stamp_ns, motor.cmd_seq)
        t2 = clock()
        odom = self._odometry(step, stamp_ns)
        t3 = clock()
        collisions = self._collide(step, stamp_ns) if self._contacts_due(step) else ()
        t4 = clock()
        frame = None
        if self._camera is not None and self._camera_due(step):
            position, orientation = self.sim.camera_pose()
            frame = FrameRequest(step, stamp_ns, self.sim.time_s, position, orientation)
        t5 = clock()
        stats = self._stats(now_s, stamp_ns) if step % self._stats_every == 0 else None
        t6 = clock()
        totals = self.timer.total_ns
        totals["physics"] += t1 - t0
        totals["pose"] += t2 - t1
        totals["odom"] += t3 - t2
        totals["world"] += t4 - t3
        totals["camera"] += t5 - t4
        totals["stats"] += t6 - t5
        self.timer.steps += 1
        self._truths.append(truth)
        batch: tuple[Pose, ...] = ()
        if self._truth_due(step):
            batch, self._truths = tuple(self._truths), []
        return Outbox(truth, pose, odom, collisions, stats, frame, batch)

    def _poses(self, step: int, stamp_ns: int, cmd_seq: int) -> tuple[Pose, Pose]:
        """The true pose and the measured one, with the ``cmd_seq`` applied."""
        x, y, yaw = self.sim.pose()
        truth = Pose(step, stamp_ns, step, x, y, yaw, cmd_seq, sender=self.sender)
        nx, ny, nyaw = self._pose_noise.next()
        myaw = wrap_angle(yaw + nyaw)
        pose = Pose(step, stamp_ns, step, x + nx, y + ny, myaw, cmd_seq, self._cov, self.sender)
        return truth, pose

    def _odometry(self, step: int, stamp_ns: int) -> Odometry | None:
        """Integrate the encoders; the odometry message if it is due."""
        odom = self.odometer
        odom.update(*self.sim.wheel_speeds(), self._dt_s)
        if not self._odom_due(step):
            return None
        self.odom_sent += 1
        x, y, yaw = odom.pose
        return Odometry(step, stamp_ns, step, x, y, yaw, odom.wheel_left, odom.wheel_right)

    def _collide(self, step: int, stamp_ns: int) -> tuple[Collision, ...]:
        """The collisions that begin at ``step``, numbered by the count so far."""
        counter = self.collisions
        hits = counter.update(step, self.sim.touching())
        for name in hits:
            log.warning("collision %d: the robot hit %s", counter.count, name)
        n = counter.count
        return tuple(Collision(n, stamp_ns, step, n, name) for name in hits)

    def _stats(self, now_s: float, stamp_ns: int) -> RemoteStats:
        """The statistics of the steps since the last ones (timing) and since the start."""
        cpu = self._cpu_s()
        p50, p99 = self._pacing.recent_percentiles_ms(self._stats_every)
        camera = self._camera
        stats = RemoteStats(
            seq=self._stats_seq,
            stamp_ns=stamp_ns,
            step=self.step,
            period_p50_ms=p50,
            period_p99_ms=p99,
            deadline_misses=self._pacing.deadline_misses,
            cpu_share=(cpu - self._cpu_mark) / max(now_s - self._wall_mark, 1e-9),
            section_us=self.timer.report_us(),
            odom_sent=self.odom_sent,
            camera_frames=camera.frames if camera is not None else 0,
            camera_skipped=camera.skipped if camera is not None else 0,
            collisions=self.collisions.count,
            watchdog_trips=self.gate.watchdog_trips,
            estop_latched=self.gate.estopped,
            bad_messages=self.bad.total,
        )
        self._stats_seq += 1
        self._cpu_mark, self._wall_mark = cpu, now_s
        return stats

    def report(self) -> list[str]:
        """The lines ``tp-remote`` prints at exit."""
        collisions = self.collisions
        lines = [
            f"tp-remote: {self.step} steps; {self._pacing.summary()}; "
            f"watchdog trips {self.gate.watchdog_trips}; sessions ended "
            f"{self.gate.sessions_ended}; collisions {collisions.count}"
        ]
        camera = self._camera
        frames = "off" if camera is None else f"{camera.frames} frames ({camera.skipped} skipped)"
        lines.append(f"tp-remote: sensors: odom {self.odom_sent} messages, camera {frames}")
        if collisions.count:
            lines.append(f"tp-remote: collisions by obstacle: {collisions.by_obstacle}")
        if self.bad.total:
            lines.append(f"tp-remote: dropped commands: {self.bad.summary()}")
        return lines


__all__ = ["Outbox", "RemoteLoop", "Schedule", "SectionTimer", "make_sim"]
