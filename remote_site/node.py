"""The remote site process: steps the simulated robot in its room in real time,
publishes its measured pose, ground truth, odometry, camera frames, collisions and
loop statistics; obeys velocity commands through the gate.

The loop itself (:class:`~remote_site.loop.RemoteLoop`) knows no network: this
module wires Zenoh around it (subscribers feed its gate, publishers send what
each tick returns, the liveliness token says the robot obeys), runs the camera's
renderer process and keeps the time (real time with catch-up, or simulated time).

Freshness: the command subscriber keeps only the newest valid command (see
:mod:`remote_site.safety`); nothing is queued. The camera keeps at most one frame
in flight and skips a frame rather than queue one (:mod:`remote_site.camera`).

Rates: the simulation steps at ``[remote] rate_hz``; pose and truth go out every
step, odometry and camera frames at their own rates (:mod:`remote_site.loop`).
"""

from __future__ import annotations

import gc
import logging
import os
import secrets
import time
from contextlib import ExitStack

import zenoh

from remote_site.camera import CameraWorker
from remote_site.loop import Outbox, RemoteLoop, make_sim
from remote_site.ros2 import RosRobot
from remote_site.safety import CommandGate
from remote_site.state import Boot, LatchStore
from tp_common.cli import StopFlag
from tp_common.config import RunConfig
from tp_common.session import open_session
from tp_common.timing import RateLoop
from tp_common.wire import (
    REMOTE,
    BadMessages,
    Keys,
    WireError,
    decode_cmd_vel,
    decode_estop,
    encode_collision,
    encode_odom,
    encode_pose,
    encode_remote_stats,
    encode_truth,
)

log = logging.getLogger("tp-remote")

#: How far behind the wall clock the simulation catches up rather than skip (s).
CATCH_UP_S = 0.25
#: How long to wait for the camera's renderer process to start (s).
CAMERA_START_TIMEOUT_S = 30.0
#: In simulated time the loop waits up to this long for a frame still being rendered
#: when the next one is due, so that the camera keeps up with the simulation (s).
CAMERA_SYNC_WAIT_S = 2.0


def _subscribe(
    session: zenoh.Session, keys: Keys, gate: CommandGate, bad: BadMessages, *, cmd_vel: bool
) -> list[zenoh.Subscriber[None]]:
    """E-stops and (``cmd_vel``: on the native key) commands, decoded and offered to the
    gate as they arrive."""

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

    subs = [session.declare_subscriber(keys.inp(REMOTE, "estop"), on_estop)]
    if cmd_vel:
        subs.append(session.declare_subscriber(keys.inp(REMOTE, "cmd_vel"), on_cmd))
    return subs


class Sender:
    """Publishes what a tick returns and hands frame requests to the camera.

    The time it takes is added to the loop's sections (``pose``, ``odom``,
    ``world``, ``camera``, ``stats``), so the published ``section_us`` covers
    sending as it did when the loop published itself.

    Parameters
    ----------
    session, keys : where to publish.
    camera : the camera's renderer, ``None`` if it is off.
    camera_wait_s : how long to wait for the frame still being rendered when the
        next one is due (s; simulated time only, else 0).
    ros : the robot's ROS 2 node (``[remote] interface = "ros2"``): poses, truth and
        odometry go out as its ROS 2 messages instead of on the native keys.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        camera: CameraWorker | None,
        camera_wait_s: float,
        ros: RosRobot | None = None,
    ) -> None:
        if ros is None:
            self._pose = session.declare_publisher(keys.out(REMOTE, "pose"))
            self._truth = session.declare_publisher(keys.truth)
            self._odom = session.declare_publisher(keys.out(REMOTE, "odom"))
            self._send_poses, self._send_odom = self._native_poses, self._native_odom
        else:
            self._send_poses, self._send_odom = ros.send_poses, ros.send_odom
        self._collisions = session.declare_publisher(keys.out(REMOTE, "collisions"))
        self._stats = session.declare_publisher(keys.out(REMOTE, "stats"))
        self._camera = camera
        self._camera_wait_s = camera_wait_s
        self._clock = time.perf_counter_ns

    def send(self, out: Outbox, totals_ns: dict[str, int]) -> None:
        """Send one step's messages, adding the time of each section to ``totals_ns``."""
        clock = self._clock
        t0 = clock()
        self._send_poses(out)
        t1 = clock()
        self._send_odom(out)
        t2 = clock()
        for event in out.collisions:
            self._collisions.put(encode_collision(event))
        t3 = clock()
        camera, frame = self._camera, out.frame
        if camera is not None:
            camera.poll(self._camera_wait_s if frame is not None else 0.0)
            if frame is not None:
                camera.request(frame)
        t4 = clock()
        if out.stats is not None:
            self._stats.put(encode_remote_stats(out.stats))
        t5 = clock()
        totals_ns["pose"] += t1 - t0
        totals_ns["odom"] += t2 - t1
        totals_ns["world"] += t3 - t2
        totals_ns["camera"] += t4 - t3
        totals_ns["stats"] += t5 - t4

    def _native_poses(self, out: Outbox) -> None:
        if out.truth_batch:
            self._truth.put(encode_truth(out.truth_batch))
        self._pose.put(encode_pose(out.pose))

    def _native_odom(self, out: Outbox) -> None:
        if out.odom is not None:
            self._odom.put(encode_odom(out.odom))


def _run(
    loop: RemoteLoop, pacing: RateLoop, sender: Sender, stop: StopFlag, sim_time: bool
) -> None:
    """Tick until ``stop`` is set: in real time on ``pacing``'s deadlines, or as
    fast as possible in simulated time."""
    totals = loop.timer.total_ns
    while not stop.is_set():
        now_s = time.monotonic()
        # A step's stamp is the time it was due, not when a late step ran.
        late_ns = 0 if sim_time else int(pacing.lateness_s() * 1e9)
        out = loop.tick(now_s, time.time_ns() - late_ns)
        sender.send(out, totals)
        if not sim_time:
            pacing.wait()


def run_remote(
    cfg: RunConfig, stop: StopFlag, store: LatchStore, boot: Boot, *, sim_time: bool = False
) -> int:
    """Run the robot until ``stop`` is set.

    Parameters
    ----------
    store, boot : the robot's e-stop latch on disk, opened (:meth:`LatchStore.open`)
        before anything else starts, and what it said; it is closed here.
    sim_time : step as fast as possible instead of in real time.
    """
    keys = Keys(cfg.zenoh.namespace, cfg.zenoh.robot_id)
    rc = cfg.remote
    bad = BadMessages(log)
    gate = CommandGate(
        cfg.robot, rc.watchdog_timeout_s, bad, rc.max_command_age_s, on_latch=store.write
    )
    if boot.latched:
        gate.hold_since(time.time_ns())
        log.warning(
            "e-stop: starting LATCHED because %s (%s); a CLEAR sent from now on "
            "releases it (the console's CLEAR, or tp-estop clear)",
            boot.why,
            store.path,
        )
    clean = False
    try:
        _drive(cfg, keys, gate, bad, stop, sim_time)
        clean = True
    finally:
        store.close(gate.estopped, clean=clean)
    return 0


def _drive(
    cfg: RunConfig, keys: Keys, gate: CommandGate, bad: BadMessages, stop: StopFlag, sim_time: bool
) -> None:
    """Build the robot's world, its sessions and its camera, and run its loop."""
    rc = cfg.remote
    with ExitStack() as stack:
        # The renderer process starts first: it boots while the world is built.
        camera = CameraWorker(cfg) if rc.camera_rate_hz > 0 else None
        if camera is not None:
            stack.callback(camera.close)
        sim = make_sim(cfg.robot, rc)
        stack.callback(sim.close)
        session = open_session(cfg.zenoh, "remote")
        stack.callback(session.close)
        # ROS 2: an adapter at this edge; the loop and the gate are the same.
        ros = RosRobot(session, cfg, gate, bad) if rc.interface == "ros2" else None
        if ros is not None:
            stack.callback(ros.close)
            log.info("ROS 2 node %s in domain %d", ros.node.info.name, cfg.ros2.domain_id)
        sender = Sender(session, keys, camera, CAMERA_SYNC_WAIT_S if sim_time else 0.0, ros)
        subs = _subscribe(session, keys, gate, bad, cmd_vel=ros is None)
        if camera is not None and not camera.wait_started(CAMERA_START_TIMEOUT_S):
            log.warning("camera: the renderer is not up; frames are skipped until it is")
        # Alive means obeying commands: the token appears as the loop starts.
        token = session.liveliness().declare_token(keys.remote_alive)
        log.info("robot %s up at %.0f Hz", keys.root, rc.rate_hz)
        # Everything built so far lives for the whole run: moving it out of the
        # collector's reach keeps full collections (a pause of milliseconds) rare
        # and short inside the loop.
        gc.collect()
        gc.freeze()
        # Simulated time keeps up with the wall clock through stalls of up to
        # CATCH_UP_S (the steps missed run back to back), so a starved machine
        # does not slow the robot's world down.
        pacing = RateLoop(rc.rate_hz, resync_periods=max(10, round(CATCH_UP_S * rc.rate_hz)))
        run_id = f"remote-{os.getpid()}-{secrets.token_hex(4)}"
        loop = RemoteLoop(cfg.robot, rc, sim, gate, bad, pacing, camera=camera, sender=run_id)
        _run(loop, pacing, sender, stop, sim_time)
        gc.unfreeze()
        for sub in subs:
            sub.undeclare()
        token.undeclare()
        for line in loop.report():
            print(line, flush=True)


__all__ = ["CATCH_UP_S", "Sender", "run_remote"]
