"""The remote site process: steps the simulated robot in its room in real time,
publishes its measured pose, ground truth, odometry, camera frames, collisions and
loop statistics; obeys velocity commands through the gate.

Freshness: the command subscriber keeps only the newest valid command (see
:mod:`remote_site.safety`); nothing is queued. The camera keeps at most one frame
in flight and skips a frame rather than queue one (:mod:`remote_site.camera`).

Rates: the simulation steps at ``[remote] rate_hz``; pose and truth go out every
step, odometry (integrated every step) and camera frames at their own rates.
A sensor at ``f`` Hz publishes at the steps where ``floor(step * f / rate_hz)``
increases, so its mean rate is exact even when ``f`` does not divide the step rate.
"""

from __future__ import annotations

import gc
import logging
import math
import time
from contextlib import ExitStack

import msgpack
import numpy as np
import zenoh

from remote_site.camera import CameraWorker, FrameRequest
from remote_site.collisions import CollisionCounter
from remote_site.noise import NormalBlocks
from remote_site.odometry import Odometer
from remote_site.safety import CommandGate
from remote_site.sim import RobotSim
from tp_common.cli import StopFlag
from tp_common.config import RunConfig
from tp_common.session import open_session
from tp_common.timing import RateLoop
from tp_common.wire import (
    REMOTE,
    WIRE_VERSION,
    BadMessages,
    Collision,
    Keys,
    Odometry,
    Pose,
    WireError,
    decode_cmd_vel,
    decode_estop,
    encode_collision,
    encode_odom,
    encode_pose,
)

log = logging.getLogger("tp-remote")

#: How far behind the wall clock the simulation catches up rather than skip (s).
CATCH_UP_S = 0.25
#: A contact with an obstacle that has not been touched for this long is a new collision (s).
COLLISION_QUIET_S = 0.5
#: How often contacts are looked at (Hz). At the robot's speeds (<= 0.5 m/s) a
#: collision lasts far longer than 10 ms; looking every step would cost the loop
#: about 3 % of its time for nothing.
COLLISION_CHECK_HZ = 100.0
#: How long to wait for the camera's renderer process to start (s).
CAMERA_START_TIMEOUT_S = 30.0
#: In simulated time the loop waits up to this long for a frame still being rendered
#: when the next one is due, so that the camera keeps up with the simulation (s).
CAMERA_SYNC_WAIT_S = 2.0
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
    """Accumulates the time of each section of the loop (ns) between reports."""

    def __init__(self) -> None:
        self.total_ns = dict.fromkeys(SECTIONS, 0)
        self.steps = 0

    def report_us(self) -> dict[str, float]:
        """Mean time per step of each section since the last report (µs); starts afresh."""
        n = max(self.steps, 1)
        out = {k: v / n / 1e3 for k, v in self.total_ns.items()}
        for k in self.total_ns:  # in place: the loop holds a reference
            self.total_ns[k] = 0
        self.steps = 0
        return out


def run_remote(cfg: RunConfig, stop: StopFlag, *, sim_time: bool = False) -> int:
    """Run the robot until ``stop`` is set.

    Parameters
    ----------
    sim_time : step as fast as possible instead of in real time.
    """
    keys = Keys(cfg.zenoh.namespace, cfg.zenoh.robot_id)
    rc = cfg.remote
    dt = rc.dt_s
    # Independent streams: adding a sensor's noise does not change another's.
    pose_seed, slip_seed = np.random.SeedSequence(rc.seed).spawn(2)
    pos_std = math.sqrt(rc.pose_noise_var_m2)
    pose_noise = NormalBlocks(
        np.random.default_rng(pose_seed), (pos_std, pos_std, math.sqrt(rc.yaw_noise_var_rad2))
    )
    cov = (rc.pose_noise_var_m2, 0.0, 0.0,
           0.0, rc.pose_noise_var_m2, 0.0,
           0.0, 0.0, rc.yaw_noise_var_rad2)  # fmt: skip
    bad = BadMessages(log)
    gate = CommandGate(cfg.robot, rc.watchdog_timeout_s, bad, rc.max_command_age_s)

    def on_cmd(sample: zenoh.Sample) -> None:
        try:
            cmd = decode_cmd_vel(sample.payload.to_bytes())
        except WireError as exc:
            bad.drop("cmd_vel", exc.reason)
            return
        gate.offer(cmd, time.monotonic(), time.time_ns())

    def on_estop(sample: zenoh.Sample) -> None:
        try:
            req = decode_estop(sample.payload.to_bytes())
        except WireError as exc:
            bad.drop("estop", exc.reason)
            return
        gate.estop(req, time.time_ns())

    with ExitStack() as stack:
        # The renderer process starts first: it boots while the world is built.
        camera = CameraWorker(cfg) if rc.camera_rate_hz > 0 else None
        if camera is not None:
            stack.callback(camera.close)
        sim = RobotSim(
            cfg.robot,
            dt,
            wheel_diameter_ratio=rc.wheel_diameter_ratio,
            wheelbase_scale=rc.wheelbase_scale,
            room=rc.room,
        )
        stack.callback(sim.close)
        odom = Odometer(cfg.robot, rc.wheel_slip_std, np.random.default_rng(slip_seed), sim.pose())
        collisions = CollisionCounter(max(1, round(COLLISION_QUIET_S / dt)))
        session = open_session(cfg.zenoh, "remote")
        stack.callback(session.close)
        pose_pub = session.declare_publisher(keys.out(REMOTE, "pose"))
        truth_pub = session.declare_publisher(keys.truth)
        odom_pub = session.declare_publisher(keys.out(REMOTE, "odom"))
        collision_pub = session.declare_publisher(keys.out(REMOTE, "collisions"))
        stats_pub = session.declare_publisher(keys.out(REMOTE, "stats"))
        sub = session.declare_subscriber(keys.inp(REMOTE, "cmd_vel"), on_cmd)
        estop_sub = session.declare_subscriber(keys.inp(REMOTE, "estop"), on_estop)
        if camera is not None and not camera.wait_started(CAMERA_START_TIMEOUT_S):
            log.warning("camera: the renderer is not up; frames are skipped until it is")
        # Alive means obeying commands: the token appears as the loop starts.
        token = session.liveliness().declare_token(keys.remote_alive)
        odom_due = Schedule(rc.rate_hz, rc.odom_rate_hz).due
        contacts_due = Schedule(rc.rate_hz, COLLISION_CHECK_HZ).due
        camera_due = Schedule(rc.rate_hz, rc.camera_rate_hz).due
        stats_every = max(1, round(rc.rate_hz))
        timer = SectionTimer()
        totals = timer.total_ns
        odom_sent = 0
        stats_seq = 0
        log.info("robot %s up at %.0f Hz", keys.root, rc.rate_hz)
        # Everything built so far lives for the whole run: moving it out of the
        # collector's reach keeps full collections (a pause of milliseconds) rare
        # and short inside the loop.
        gc.collect()
        gc.freeze()
        # Simulated time keeps up with the wall clock through stalls of up to
        # CATCH_UP_S (the steps missed run back to back), so a starved machine
        # does not slow the robot's world down; each step's stamp is the time it
        # was due, not when a late step ran.
        loop = RateLoop(rc.rate_hz, resync_periods=max(10, round(CATCH_UP_S * rc.rate_hz)))
        cpu_mark, wall_mark = time.process_time(), time.monotonic()
        step = 0
        clock = time.perf_counter_ns
        while not stop.is_set():
            t0 = clock()
            motor = gate.output(time.monotonic(), dt)
            sim.step(motor.linear_mps, motor.angular_radps)
            step += 1
            t1 = clock()

            x, y, yaw = sim.pose()
            stamp = time.time_ns() - (0 if sim_time else int(loop.lateness_s() * 1e9))
            truth_pub.put(encode_pose(Pose(step, stamp, step, x, y, yaw, motor.cmd_seq)))
            nx, ny, nyaw = pose_noise.next()
            myaw = math.remainder(yaw + nyaw, 2 * math.pi)
            measured = Pose(step, stamp, step, x + nx, y + ny, myaw, motor.cmd_seq, cov)
            pose_pub.put(encode_pose(measured))
            t2 = clock()

            odom.update(*sim.wheel_speeds(), dt)
            if odom_due(step):
                ox, oy, oyaw = odom.pose
                msg = Odometry(step, stamp, step, ox, oy, oyaw, odom.wheel_left, odom.wheel_right)
                odom_pub.put(encode_odom(msg))
                odom_sent += 1
            t3 = clock()

            for name in collisions.update(step, sim.touching()) if contacts_due(step) else ():
                log.warning("collision %d: the robot hit %s", collisions.count, name)
                event = Collision(collisions.count, stamp, step, collisions.count, name)
                collision_pub.put(encode_collision(event))
            t4 = clock()

            if camera is not None:
                due = camera_due(step)
                camera.poll(CAMERA_SYNC_WAIT_S if sim_time and due else 0.0)
                if due:
                    position, orientation = sim.camera_pose()
                    camera.request(FrameRequest(step, stamp, sim.time_s, position, orientation))
            t5 = clock()

            if step % stats_every == 0:
                cpu, wall = time.process_time(), time.monotonic()
                p50, p99 = loop.recent_percentiles_ms(stats_every)
                stats = {
                    "ver": WIRE_VERSION,
                    "seq": stats_seq,
                    "stamp_ns": stamp,
                    "step": step,
                    "period_p50_ms": p50,
                    "period_p99_ms": p99,
                    "deadline_misses": loop.deadline_misses,
                    "cpu_share": (cpu - cpu_mark) / max(wall - wall_mark, 1e-9),
                    "section_us": timer.report_us(),
                    "odom_sent": odom_sent,
                    "camera_frames": camera.frames if camera else 0,
                    "camera_skipped": camera.skipped if camera else 0,
                    "collisions": collisions.count,
                    "watchdog_trips": gate.watchdog_trips,
                    "estop_latched": gate.estopped,
                    "bad_messages": bad.total,
                }
                stats_pub.put(msgpack.packb(stats))
                stats_seq += 1
                cpu_mark, wall_mark = cpu, wall
            t6 = clock()

            totals["physics"] += t1 - t0
            totals["pose"] += t2 - t1
            totals["odom"] += t3 - t2
            totals["world"] += t4 - t3
            totals["camera"] += t5 - t4
            totals["stats"] += t6 - t5
            timer.steps += 1
            if not sim_time:
                loop.wait()
        gc.unfreeze()
        sub.undeclare()
        estop_sub.undeclare()
        token.undeclare()
        print(
            f"tp-remote: {step} steps; {loop.summary()}; watchdog trips {gate.watchdog_trips}; "
            f"collisions {collisions.count}",
            flush=True,
        )
        frames = f"{camera.frames} frames ({camera.skipped} skipped)" if camera else "off"
        print(f"tp-remote: sensors: odom {odom_sent} messages, camera {frames}", flush=True)
        if collisions.count:
            print(f"tp-remote: collisions by obstacle: {collisions.by_obstacle}", flush=True)
        if bad.total:
            print(f"tp-remote: dropped commands: {bad.summary()}", flush=True)
    return 0
