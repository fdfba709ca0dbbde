"""The operator site process: the operator's loop (:mod:`operator_site.loop`)
wired to Zenoh, the display, the views renderer and the clock.

The loop decides what to command, estimate and draw; this module only moves
what arrives into it and what it returns out. Decisions made here:

* Poses, truth and camera frames are decoded in Zenoh's threads into an
  :class:`Inbox`; every pose is kept (each one is fused, with its own lag) and
  stamped with its arrival on the wall clock, the clock of the poses' stamps;
  of the camera frames only the newest by stamp is kept (a late frame is not
  worth drawing after a newer one).
* Commands are published at real-time priority, express (not batched), and
  block rather than drop under congestion: a command is small, and a dropped
  one is a tick the robot drives on the last.
* The loop's ticks are on absolute deadlines from the start, on the wall clock
  the measurement lags come from. It wakes for the next tick that sends a
  command or draws (``[operator] command_rate_hz``, ``display_rate_hz``,
  ``view_rate_hz``) and sleeps on the inbox meanwhile: arriving poses wake it,
  at most once a ``fuse_interval_s``, and every tick due by then is run in one
  batch. Waking for every 2 ms step, or for every pose, is what made the loop
  oversubscribe the machine.
* Ticks the loop could not keep up with (a stalled machine) are run in the
  next batch like any other, predicted with the command the robot holds, and
  counted.
* Malformed messages are dropped and counted per topic (:class:`BadMessages`);
  valid ones are counted too, in ``metrics.json``.
* With the browser console (``[operator.ui]``, :mod:`operator_site.web`) the
  loop hands each wake-up's output to it without waiting, and the command
  source is wrapped in the console's e-stop hold. E-stop messages go out as
  soon as a page asks, from the console's thread, with the commands' sender id
  and their own ``seq`` (docs/protocol.md), express and at real-time priority
  like the commands.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zenoh

from operator_site.estop import EStopSender, declare_estop_publisher
from operator_site.loop import SAMPLES_KEPT, Arrival, OperatorLoop, TickInput, TickOutput
from operator_site.mcap_record import FILE_NAME as MCAP_FILE_NAME
from operator_site.metrics import format_table
from operator_site.report import Evaluation, evaluate, percentiles, task_summary
from operator_site.run_guard import METRICS_NAME, RunGuard
from operator_site.sinks import RRD_NAME, Frame, Opening, Sink, open_sinks
from operator_site.sources import CommandSource, EStopHold, WebSource, make_source
from operator_site.views import Views
from operator_site.web_viewer import WebViewer
from tp_common import jsonio
from tp_common.cli import StopFlag
from tp_common.config import RunConfig
from tp_common.session import open_session
from tp_common.timing import RateLoop
from tp_common.tomlfile import config_text
from tp_common.trajectory import write_trajectory
from tp_common.wire import (
    OPERATOR,
    BadMessages,
    CameraFrame,
    CmdVel,
    Keys,
    Pose,
    WireError,
    decode_camera,
    decode_pose,
    decode_remote_stats,
    decode_truth,
    encode_cmd_vel,
)

if TYPE_CHECKING:
    from operator_site.web.server import ConsoleServer

log = logging.getLogger("tp-operator")

#: How long to wait for the operator's renderer to come up (s).
VIEWS_START_TIMEOUT_S = 30.0
#: How often ``metrics.json`` is rewritten as a snapshot of the run so far (s).
SNAPSHOT_PERIOD_S = 5.0
#: The resolved configuration a run ran with, in its folder.
CONFIG_NAME = "config.toml"


@dataclass(frozen=True)
class RunResult:
    """What a run produced."""

    run_dir: Path
    rrd_path: Path
    metrics_path: Path
    metrics: dict[str, dict[str, float]]
    summary: dict[str, object]
    #: The run as ROS 2 messages (``[operator.record] mcap``), if written.
    mcap_path: Path | None = None


class Inbox:
    """Poses, truth and camera frames received by Zenoh's threads, drained by the
    control loop; :attr:`wake` is set when a pose arrives."""

    def __init__(self, bad: BadMessages) -> None:
        self._bad = bad
        self._lock = threading.Lock()
        self.poses: deque[Arrival] = deque()
        self.truth: list[Pose] = []
        self.frame: CameraFrame | None = None
        self.first_pose = threading.Event()
        self.wake = threading.Event()
        self.received: dict[str, int] = {"pose": 0, "truth": 0, "camera": 0}

    def on_pose(self, sample: zenoh.Sample) -> None:
        """Subscriber callback of the delayed poses."""
        arrived = time.time_ns()
        try:
            pose = decode_pose(sample.payload.to_bytes())
        except WireError as exc:
            self._bad.drop("pose", exc.reason)
            return
        self.add_pose(pose, arrived)

    def add_pose(self, pose: Pose, arrived: int) -> None:
        """Keep a decoded pose that arrived at ``arrived`` (wall clock, ns)."""
        with self._lock:
            self.poses.append(Arrival(pose, arrived))
            self.received["pose"] += 1
        self.first_pose.set()
        self.wake.set()

    def on_truth(self, sample: zenoh.Sample) -> None:
        """Subscriber callback of the ground truth (a batch of poses a message;
        ``received["truth"]`` counts the poses)."""
        try:
            batch = decode_truth(sample.payload.to_bytes())
        except WireError as exc:
            self._bad.drop("truth", exc.reason)
            return
        self.add_truth(batch)

    def add_truth(self, batch: Sequence[Pose]) -> None:
        """Keep decoded truth poses."""
        with self._lock:
            self.truth.extend(batch)
            self.received["truth"] += len(batch)

    def on_camera(self, sample: zenoh.Sample) -> None:
        """Subscriber callback of the delayed camera frames: the newest is kept."""
        try:
            frame = decode_camera(sample.payload.to_bytes())
        except WireError as exc:
            self._bad.drop("camera", exc.reason)
            return
        self.add_frame(frame)

    def add_frame(self, frame: CameraFrame) -> None:
        """Keep a decoded camera frame if it is the newest."""
        with self._lock:
            self.received["camera"] += 1
            if self.frame is None or frame.stamp_ns > self.frame.stamp_ns:
                self.frame = frame

    def drain(self) -> list[Arrival]:
        """All poses received since the last call, with their arrival times."""
        with self._lock:
            out = list(self.poses)
            self.poses.clear()
        return out

    def take_truth(self) -> list[Pose]:
        """The truth poses received since the last call, in arrival order."""
        with self._lock:
            out, self.truth = self.truth, []
        return out

    def take_frame(self) -> CameraFrame | None:
        """The newest camera frame not taken yet, if any."""
        with self._lock:
            f, self.frame = self.frame, None
        return f


class RobotPresence:
    """The robot's liveliness token, watched from Zenoh's threads."""

    def __init__(self) -> None:
        self.changes: deque[bool] = deque()
        self._lock = threading.Lock()

    def on_token(self, sample: zenoh.Sample) -> None:
        """Liveliness subscriber callback: the token appeared or went away."""
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            self.changes.append(alive)

    def take_changes(self) -> list[bool]:
        """Changes since the last call (True: appeared)."""
        with self._lock:
            out = list(self.changes)
            self.changes.clear()
        return out


def _new_run_dir(out_dir: Path) -> Path:
    """A fresh directory for this run; never reuses an earlier run's."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for i in range(1000):
        d = out_dir / (f"run-{stamp}" if i == 0 else f"run-{stamp}-{i}")
        try:
            d.mkdir(parents=True, exist_ok=False)
            return d
        except FileExistsError:
            continue
    raise RuntimeError(f"cannot create a run directory in {out_dir}")


def run_operator(cfg: RunConfig, stop: StopFlag, *, viewer: str | WebViewer = "none") -> int:
    """Drive the command source, estimate, display; print the error table at the end."""
    result = drive(cfg, stop, viewer=viewer)
    if result is None:
        return 1
    print(format_table(result.metrics), flush=True)
    extra = result.summary
    landing = extra.get("landing_rmse_mm")
    views = extra.get("view_error")
    if isinstance(landing, float) and math.isfinite(landing):
        print(
            f"command landing pose: RMSE {landing:.2f} mm against where the robot was", flush=True
        )
    if isinstance(views, dict) and views.get("samples"):
        print(
            f"view error (mean |pixel difference| against the true view, 0..255): "
            f"delayed pose {views['delayed_mean_px']:.2f}, AS-EKF {views['asekf_mean_px']:.2f} "
            f"({views['ratio_delayed_over_asekf']:.1f}x lower)",
            flush=True,
        )
    task = extra.get("task")
    if isinstance(task, dict):
        print(
            "task: " + ", ".join(f"{k} {v:.6g}" for k, v in task.items() if v is not None),
            flush=True,
        )
    print(f"recording: {result.rrd_path}  (open it with: rerun {result.rrd_path})", flush=True)
    if result.mcap_path is not None:
        print(
            f"ros 2 bag: {result.mcap_path}  (Foxglove, ros2 bag info, rerun mcap convert)",
            flush=True,
        )
    print(f"metrics:   {result.metrics_path}", flush=True)
    return 0


class _Station:
    """One run's wiring around the loop: Zenoh in (the inbox, the robot's
    presence) and out (the command publisher), the outputs (:mod:`operator_site.sinks`),
    the views renderer, and what only the live loop measures (its timing, the
    fusion latency)."""

    def __init__(
        self,
        run_dir: Path,
        inbox: Inbox,
        presence: RobotPresence,
        put_cmd: Callable[[CmdVel], None],
        sinks: Sequence[Sink],
        views: Views | None,
        bad: BadMessages,
        command_rate_hz: float,
        console: ConsoleServer | None = None,
        web: WebSource | None = None,
    ) -> None:
        self.run_dir = run_dir
        #: The run's outputs: each is handed every wake-up's frame and the commands sent.
        self.sinks = list(sinks)
        #: The browser console, for its summary in metrics.json.
        self.console = console
        #: The web source, whose changes are sent at once.
        self.web = web
        self.inbox = inbox
        self.presence = presence
        self.views = views
        self.bad = bad
        self._put_cmd = put_cmd
        self.latencies_ns: deque[int] = deque(maxlen=SAMPLES_KEPT)
        #: The commands' period: the loop's own.
        self.timing = RateLoop(command_rate_hz)
        self.wakes = 0
        #: How long each metrics.json snapshot took (s), and those not written.
        self.snapshot_s: list[float] = []
        self.snapshots_failed = 0
        self.longest_wake_gap_s = 0.0
        self._last_wake_ns = 0

    def advance(self, loop: OperatorLoop, now_ns: int) -> TickOutput:
        """Hand what arrived to ``loop`` woken at ``now_ns``; send and draw what it
        returns."""
        inbox, views, web = self.inbox, self.views, self.web
        arrived = inbox.drain()
        changed = False
        if web is not None and web.changed.is_set():
            web.changed.clear()  # what changes from here on is sent with the next
            changed = True
        inputs = TickInput(
            poses=arrived,
            truth=inbox.take_truth(),
            frame=inbox.take_frame(),
            predicted_view=views.poll() if views is not None else None,
            presence=self.presence.take_changes(),
            command_now=changed,
        )
        out = loop.advance(inputs, now_ns)
        done = time.time_ns()
        self.latencies_ns.extend(done - a.arrived_ns for a in arrived)
        if out.commands:
            self.send(out.commands)
            if not out.prompt:  # the loop's period is the command clock's
                self.timing.record()
        frame = Frame(loop, inputs, out, done)
        for sink in self.sinks:
            sink.frame(frame)
        if (r := out.view_request) is not None and views is not None:
            views.request(r.step, r.asekf, r.truth, r.delayed)
        self.wakes += 1
        if self._last_wake_ns:
            gap_s = (now_ns - self._last_wake_ns) * 1e-9
            self.longest_wake_gap_s = max(self.longest_wake_gap_s, gap_s)
        self._last_wake_ns = now_ns
        return out

    def send(self, commands: Sequence[CmdVel]) -> None:
        """Publish ``commands`` (and hand them to the outputs)."""
        for c in commands:
            self._put_cmd(c)
        for sink in self.sinks:
            sink.sent(commands)

    def close_sinks(self, t_s: float) -> dict[str, object]:
        """Close every output at run time ``t_s`` (s); what they add to metrics.json."""
        said: dict[str, object] = {}
        for sink in self.sinks:
            said.update(sink.close(t_s))
        return said


def _sender() -> str:
    """A sender id of this process that a restarted operator does not share."""
    return f"operator-{os.getpid()}-{secrets.token_hex(4)}"


def _start_console(
    cfg: RunConfig, session: zenoh.Session, keys: Keys, sender: str, bad: BadMessages
) -> ConsoleServer:
    """Serve the browser console; print its address (one line, with the token)."""
    from operator_site.web.server import ConsoleServer  # aiohttp loads only when served

    estops = EStopSender(declare_estop_publisher(session, keys), sender)
    console = ConsoleServer(cfg, estops.send, bad)
    print(f"operator console: {console.start()}", flush=True)
    return console


def _robot_stats(console: ConsoleServer, bad: BadMessages) -> Callable[[zenoh.Sample], None]:
    """Subscriber callback of the robot's (delayed) stats, for the console."""

    def on_stats(sample: zenoh.Sample) -> None:
        try:
            console.note_robot(decode_remote_stats(sample.payload.to_bytes()))
        except WireError as exc:
            bad.drop("stats", exc.reason)

    return on_stats


def drive(cfg: RunConfig, stop: StopFlag, *, viewer: str | WebViewer = "none") -> RunResult | None:
    """The operator's run; ``None`` if the robot never answered."""
    with ExitStack() as stack:
        return _drive(cfg, stop, viewer, stack)


def _drive(
    cfg: RunConfig, stop: StopFlag, viewer: str | WebViewer, stack: ExitStack
) -> RunResult | None:
    """:func:`drive`, with every resource it opens closed by ``stack``."""
    keys = Keys(cfg.zenoh.namespace, cfg.zenoh.robot_id)
    op = cfg.operator
    bad = BadMessages(log)
    inbox = Inbox(bad)
    presence = RobotPresence()
    session = open_session(cfg.zenoh, "operator")
    stack.callback(session.close)
    sender = _sender()
    console: ConsoleServer | None = None
    if op.console:
        console = _start_console(cfg, session, keys, sender, bad)
        stack.callback(console.close)
    put_cmd, pose_key, subs, close_wire = _wire(cfg, session, keys, inbox, presence, bad)
    if console is not None:
        stats = _robot_stats(console, bad)
        subs.append(session.declare_subscriber(keys.inp(OPERATOR, "stats"), stats))
    first = _first_pose(inbox, stop, pose_key, op.wait_for_robot_s)
    if first is None:
        return None
    source: CommandSource = make_source(op, cfg.robot, op.command_dt_s)
    web = source if isinstance(source, WebSource) else None
    if web is not None:
        web.on_change = inbox.wake.set  # a key pressed or released wakes the loop
    if console is not None:
        source = EStopHold(source)
        console.attach(source)
    stack.callback(source.close)
    loop = OperatorLoop(cfg, source, first, sender)
    views: Views | None = None
    if op.view_rate_hz > 0:
        views = Views(cfg)
        stack.callback(views.close)
    run_dir = _new_run_dir(Path(op.out_dir))
    # Beside the run from its first instant: a crash leaves the folder readable.
    guard = RunGuard(run_dir)
    (run_dir / CONFIG_NAME).write_text(config_text(cfg))
    sinks = open_sinks(Opening(cfg, run_dir, loop, viewer, console), stack)
    if views is not None and not views.wait_started(VIEWS_START_TIMEOUT_S):
        log.warning("views: the renderer is not up; no predicted view until it is")
    station = _Station(
        run_dir, inbox, presence, put_cmd, sinks, views, bad, 1.0 / op.command_dt_s, console, web
    )
    # Poses that arrived while the run was set up are older than its start:
    # counted as received, not fused.
    loop.note_poses(inbox.drain())
    log.info("driving with the %s source", source.name)
    # What was built so far lives for the whole run: out of the collector's
    # reach, full collections (tens of ms with rerun and pybullet loaded)
    # stay short inside the loop, as in the remote.
    gc.collect()
    gc.freeze()
    station.timing.restart()  # the set-up above is not a command period
    loop.start(time.time_ns())
    snapshots = _Snapshots(loop, station)
    try:
        _run(loop, station, stop, op.fuse_interval_s)
    finally:
        snapshots.stop()
    gc.unfreeze()
    station.send(loop.halt(time.time_ns()))
    for sub in subs:
        sub.undeclare()
    close_wire()
    # The outputs are finished before the figures, which say what they wrote.
    said = station.close_sinks(loop.ticks * loop.dt_s)
    log.info(
        "loop: commands %s; %d wake-ups; %d ticks caught up, %d commands skipped",
        station.timing.summary(), station.wakes, loop.late_ticks, loop.skipped_commands,
    )  # fmt: skip
    if stop.is_set():
        log.info("stopped by %s after %d ticks", stop.signal_name or "request", loop.ticks)
    result = _finish(loop, station, "interrupted" if stop.is_set() else "completed", said)
    guard.done()
    return result


def _wire(
    cfg: RunConfig,
    session: zenoh.Session,
    keys: Keys,
    inbox: Inbox,
    presence: RobotPresence,
    bad: BadMessages,
) -> tuple[Callable[[CmdVel], None], str, list[Any], Callable[[], None]]:
    """Where commands go and poses, truth and frames come from: the native keys, or
    (``[operator] interface = "ros2"``) the ROS 2 node's topics. What sends a command,
    the key the poses arrive on (for the log), the subscribers, and what closes the rest."""
    if cfg.operator.interface == "ros2":
        from operator_site.ros2 import RosOperator  # ROS types load only when used

        ros = RosOperator(session, cfg, inbox, presence, bad)
        return ros.put_cmd, ros.pose_key, [], ros.close
    subs: list[Any] = [
        session.declare_subscriber(keys.inp(OPERATOR, "pose"), inbox.on_pose),
        session.declare_subscriber(keys.truth, inbox.on_truth),
        session.declare_subscriber(keys.inp(OPERATOR, "camera"), inbox.on_camera),
        session.liveliness().declare_subscriber(keys.remote_alive, presence.on_token, history=True),
    ]
    cmd_pub = session.declare_publisher(
        keys.out(OPERATOR, "cmd_vel"),
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.REAL_TIME,
        express=True,
    )

    def put_cmd(c: CmdVel) -> None:
        cmd_pub.put(encode_cmd_vel(c))

    return put_cmd, keys.inp(OPERATOR, "pose"), subs, cmd_pub.undeclare


def _first_pose(inbox: Inbox, stop: StopFlag, key: str, wait_s: float) -> Arrival | None:
    """The newest pose once the robot has been heard from; ``None`` if it was not
    within ``wait_s`` (s), or the run was stopped."""
    log.info("waiting for the robot's pose on %s", key)
    deadline = time.monotonic() + wait_s
    while not inbox.first_pose.wait(0.05):
        if stop.is_set() or time.monotonic() > deadline:
            print(f"tp-operator: no pose from the robot on {key} within {wait_s:.0f} s", flush=True)
            return None
    return inbox.drain()[-1]


def _run(loop: OperatorLoop, station: _Station, stop: StopFlag, fuse_interval_s: float) -> None:
    """Wake ``loop`` until it is finished or ``stop`` is set: at the next tick that
    sends or draws something, and when poses arrive (at most once a
    ``fuse_interval_s``, so that a burst of poses is fused in one batch)."""
    wake = station.inbox.wake
    interval_ns = round(fuse_interval_s * 1e9)
    while not stop.is_set():
        woke_ns = time.time_ns()
        wake.clear()  # what arrives from here on is drained now or wakes the next
        if station.advance(loop, woke_ns).finished:
            break
        due_ns = loop.next_due_ns()
        while (remaining := (due_ns - time.time_ns()) * 1e-9) > 0:
            if wake.wait(remaining):
                hold = (woke_ns + interval_ns - time.time_ns()) * 1e-9
                if hold > 0:
                    time.sleep(min(hold, remaining))
                break


class _Snapshots:
    """``metrics.json`` as the run stands, every :data:`SNAPSHOT_PERIOD_S`, marked
    ``"ended": "running"`` (the run guard marks it ``crashed`` if the operator
    dies before its end).

    On a thread of its own, not the loop's: the figures take tens of ms late in
    a long run (vectorised; numpy lets the loop's thread run meanwhile), which
    would be a late command on the loop's. It reads the loop's growing records
    as the loop writes them: a snapshot is of a moment within its own making,
    and one that meets the loop mid-change is skipped and counted, never
    allowed to reach the loop."""

    def __init__(self, loop: OperatorLoop, station: _Station) -> None:
        self._loop, self._station = loop, station
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="snapshots", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(SNAPSHOT_PERIOD_S):
            self.write()

    def write(self) -> None:
        """Write one snapshot now."""
        loop, station = self._loop, self._station
        t0 = time.perf_counter()
        try:
            summary = _summary(loop, station, evaluate(loop, trajectory=False), "running")
            jsonio.write_atomic(station.run_dir / METRICS_NAME, summary)
        except Exception as exc:  # a race with the loop, a full disk: the next one
            station.snapshots_failed += 1
            log.debug("metrics.json: snapshot not written (%s: %s)", type(exc).__name__, exc)
            return
        station.snapshot_s.append(time.perf_counter() - t0)

    def stop(self) -> None:
        """No more snapshots (the final metrics.json follows)."""
        self._stop.set()
        self._thread.join()


def _finish(
    loop: OperatorLoop, station: _Station, ended: str, said: dict[str, object]
) -> RunResult:
    """Errors against truth, the trajectory CSV and metrics.json of a run that
    ``ended`` ("completed", or "interrupted" by a stop), with what its outputs
    ``said`` when they closed."""
    ev = evaluate(loop)
    if ev.trajectory is not None:
        write_trajectory(station.run_dir / "trajectory.csv", ev.trajectory, ev.trajectory_t0_s)
    summary = _summary(loop, station, ev, ended)
    summary.update(said)
    metrics_path = station.run_dir / METRICS_NAME
    jsonio.write_atomic(metrics_path, summary)
    mcap = station.run_dir / MCAP_FILE_NAME
    return RunResult(
        station.run_dir, station.run_dir / RRD_NAME, metrics_path, ev.metrics, summary,
        mcap if "mcap" in said else None,
    )  # fmt: skip


def _summary(
    loop: OperatorLoop, station: _Station, ev: Evaluation, ended: str
) -> dict[str, object]:
    """What ``metrics.json`` says of the run so far (docs/recording.md)."""
    cfg, link, timing = loop.cfg, loop.link, station.timing
    p50, p99 = timing.percentiles_ms()
    views = station.views
    summary: dict[str, object] = {
        # "completed", "interrupted" (stopped by a signal), "running" (a snapshot),
        # or "crashed" (written by the run guard).
        "ended": ended,
        "metrics": ev.metrics,
        "landing_rmse_mm": ev.landing_rmse_mm,
        "view_error": views.summary() if views is not None else {},
        "pose_to_estimate_latency_ms": percentiles(station.latencies_ns, 1e-6),
        "delays_ms": {
            "uplink": percentiles(link.uplink_s, 1e3),
            "downlink": percentiles(link.downlink_s, 1e3),
            "uplink_in_use": loop.timeline.delay_s * 1e3,
        },
        "ticks": loop.recorder.n,
        "rate_hz": cfg.operator.rate_hz,
        "source": cfg.operator.source,
        "command_rate_hz": cfg.operator.command_rate_hz,
        "loop": {
            # The loop's period is the commands': these are of the commands sent.
            "deadline_misses": timing.deadline_misses,
            "period_error_p50_ms": p50,
            "period_error_p99_ms": p99,
            "longest_period_ms": timing.max_period_s * 1e3,
            # CLOCK_MONOTONIC at its end, the machine's clock: what else happened then.
            "longest_period_end_monotonic_s": timing.max_period_end_s,
            # The longest few, as [ms, CLOCK_MONOTONIC at the end], longest first.
            "longest_periods": [[d * 1e3, end] for d, end in timing.longest_periods()],
            "ticks_caught_up": loop.late_ticks,
            "commands_skipped": loop.skipped_commands,
            "wakes": station.wakes,
            "longest_wake_gap_ms": station.longest_wake_gap_s * 1e3,
        },
        "faults": {
            "feedback_losses": link.feedback_losses,
            "robot_losses": link.robot_losses,
            "robot_restarts": loop.restarts,
            # Poses of an older session of the robot, late behind its restart: not fused.
            "stale_session_poses": loop.stale_session_poses,
        },
        "received": dict(station.inbox.received),
        "dropped_messages": station.bad.summary(),
        "estimator_stats": {k: e.stats.as_dict() for k, e in loop.estimators.items()},
        "truth_gaps": ev.gaps,
    }
    if station.console is not None:
        summary["console"] = station.console.summary()
    task = task_summary(loop)
    if task is not None:
        summary["task"] = task
    if station.snapshot_s:
        summary["snapshots"] = {
            "n": len(station.snapshot_s),
            "longest_ms": max(station.snapshot_s) * 1e3,
            "skipped": station.snapshots_failed,
        }
    return summary
