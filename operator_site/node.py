"""The operator site process: drives a command source, runs the estimators on the
late poses, logs the predictive display and reports each estimator's error.

Decisions made here:

* Every received pose reaches the known-lag AS-EKF with its own lag (from its
  ``stamp_ns``; the sites' clocks are synchronised, by NTP across hosts),
  whatever order it arrives in. It is fused as soon as it arrives, not at the
  next tick: the loop sleeps on the inbox, so the estimate is at most a fusion
  away from the newest pose.
* The estimators are driven by the commands as the robot applies them (round-trip
  compensation, :mod:`operator_site.roundtrip`), and the display shows where
  the command being sent now will take effect.
* The EKF baseline fuses each pose as it arrives, as if it were current (the
  paper's baseline). The naive "delayed measurement" display (``measured``)
  keeps the newest pose by stamp.
* Faults: no pose for ``feedback_timeout_s`` -> the display and the log say the
  feedback is lost (the estimators keep predicting, their covariance growing).
  The robot's liveliness token gone -> the operator sends zero commands, no
  longer asks its command source (a scripted path pauses where it was) and says
  so; the token back -> the source resumes.
* Malformed messages are dropped and counted per topic (:class:`BadMessages`);
  valid ones are counted too, in ``metrics.json``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import secrets
import threading
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from estimator.base import Estimator
from operator_site.display import Display
from operator_site.estimators import make_estimators
from operator_site.metrics import format_table, interpolate_truth, pose_errors
from operator_site.roundtrip import CommandTimeline
from operator_site.sources import CommandSource, make_source
from operator_site.views import Views
from tp_common.cli import StopFlag
from tp_common.config import RunConfig
from tp_common.model.drive import DriveLimiter
from tp_common.model.room import ScriptedPath
from tp_common.session import open_session
from tp_common.timing import RateLoop
from tp_common.trajectory import Trajectory, write_trajectory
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
    encode_cmd_vel,
)

log = logging.getLogger("tp-operator")

#: Ring of received pose seqs the downlink loss is counted in.
SEQ_RING = 4096
#: Window (s) of the downlink loss, and how far behind the newest pose it ends
#: (so that late poses of a reordering link have arrived).
LOSS_WINDOW_S = 1.0
LOSS_LAG_S = 0.5
#: Recent samples (latencies, realised delays) kept for the percentiles at exit.
SAMPLES_KEPT = 100_000
#: Scheduling delay of this loop the estimators' horizon allows for (s): a pose
#: fused this much later than it arrived is still used.
LOOP_JITTER_S = 0.05
#: How long to wait for the operator's renderer to come up (s).
VIEWS_START_TIMEOUT_S = 30.0


@dataclass(frozen=True)
class RunResult:
    """What a run produced."""

    run_dir: Path
    rrd_path: Path
    metrics_path: Path
    metrics: dict[str, dict[str, float]]
    summary: dict[str, object]


class Inbox:
    """Poses, truth and camera frames received by Zenoh's threads, drained by the
    control loop; :attr:`wake` is set when a pose arrives."""

    def __init__(self, bad: BadMessages) -> None:
        self._bad = bad
        self._lock = threading.Lock()
        self.poses: deque[tuple[Pose, int]] = deque()
        self.truth: list[tuple[int, float, float, float, int]] = []
        self.frame: CameraFrame | None = None
        self.first_pose = threading.Event()
        self.wake = threading.Event()
        self.received: dict[str, int] = {"pose": 0, "truth": 0, "camera": 0}
        self.last_pose_mono = math.nan

    def on_pose(self, sample: zenoh.Sample) -> None:
        """Subscriber callback of the delayed poses."""
        arrived = time.perf_counter_ns()
        try:
            pose = decode_pose(sample.payload.to_bytes())
        except WireError as exc:
            self._bad.drop("pose", exc.reason)
            return
        with self._lock:
            self.poses.append((pose, arrived))
            self.received["pose"] += 1
            self.last_pose_mono = time.monotonic()
        self.first_pose.set()
        self.wake.set()

    def on_truth(self, sample: zenoh.Sample) -> None:
        """Subscriber callback of the ground truth."""
        try:
            p = decode_pose(sample.payload.to_bytes())
        except WireError as exc:
            self._bad.drop("truth", exc.reason)
            return
        with self._lock:
            self.truth.append((p.stamp_ns, p.x, p.y, p.yaw, p.cmd_seq))
            self.received["truth"] += 1

    def on_camera(self, sample: zenoh.Sample) -> None:
        """Subscriber callback of the delayed camera frames: the newest is kept."""
        try:
            frame = decode_camera(sample.payload.to_bytes())
        except WireError as exc:
            self._bad.drop("camera", exc.reason)
            return
        with self._lock:
            self.received["camera"] += 1
            if self.frame is None or frame.stamp_ns > self.frame.stamp_ns:
                self.frame = frame

    def drain(self) -> list[tuple[Pose, int]]:
        """All poses received since the last call, with their arrival times
        (``perf_counter_ns``)."""
        with self._lock:
            out = list(self.poses)
            self.poses.clear()
        return out

    def take_frame(self) -> CameraFrame | None:
        """The newest camera frame not taken yet, if any."""
        with self._lock:
            f, self.frame = self.frame, None
        return f

    def latest_truth(self) -> np.ndarray | None:
        """The newest truth pose (3,) received, if any."""
        with self._lock:
            last = self.truth[-1] if self.truth else None
        return None if last is None else np.array(last[1:4])

    def truth_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Truth stamps (ns), poses (k, 3) and applied ``cmd_seq`` (k,), in stamp order."""
        with self._lock:
            rows = sorted(self.truth)
        if not rows:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
        stamps = np.array([r[0] for r in rows], dtype=np.int64)
        poses = np.array([r[1:4] for r in rows], dtype=float)
        cmd_seq = np.array([r[4] for r in rows], dtype=np.int64)
        return stamps, poses, cmd_seq

    def feedback_age_s(self) -> float:
        """Time since the last pose arrived (s)."""
        with self._lock:
            last = self.last_pose_mono
        return time.monotonic() - last


class RobotPresence:
    """The robot's liveliness token, watched from Zenoh's threads."""

    def __init__(self) -> None:
        self._alive = threading.Event()
        self.changes: deque[bool] = deque()
        self._lock = threading.Lock()

    def on_token(self, sample: zenoh.Sample) -> None:
        """Liveliness subscriber callback: the token appeared or went away."""
        alive = sample.kind == zenoh.SampleKind.PUT
        if alive:
            self._alive.set()
        else:
            self._alive.clear()
        with self._lock:
            self.changes.append(alive)

    @property
    def alive(self) -> bool:
        """Whether the robot's token is there."""
        return self._alive.is_set()

    def take_changes(self) -> list[bool]:
        """Changes since the last call (True: appeared)."""
        with self._lock:
            out = list(self.changes)
            self.changes.clear()
        return out


class Recorder:
    """Per-tick records in arrays that grow as needed (runs of unknown length)."""

    def __init__(self, names: tuple[str, ...], capacity: int) -> None:
        self.n = 0
        self.tick_ns = np.zeros(capacity, dtype=np.int64)
        self.applied = np.zeros((capacity, 2))
        self.tracks = {n: np.full((capacity, 3), np.nan) for n in names}

    def _grow(self) -> None:
        cap = 2 * len(self.tick_ns)
        self.tick_ns = np.resize(self.tick_ns, cap)
        self.applied = np.resize(self.applied, (cap, 2))
        for n, tr in self.tracks.items():
            grown = np.full((cap, 3), np.nan)
            grown[: len(tr)] = tr
            self.tracks[n] = grown

    def add(self, tick_ns: int, applied: np.ndarray, estimates: dict[str, np.ndarray]) -> None:
        """Record one tick."""
        if self.n == len(self.tick_ns):
            self._grow()
        i = self.n
        self.tick_ns[i] = tick_ns
        self.applied[i] = applied
        for name, x in estimates.items():
            self.tracks[name][i] = x
        self.n += 1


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


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _percentiles(values: Iterable[float], scale: float = 1.0) -> dict[str, float]:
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


def run_operator(cfg: RunConfig, stop: StopFlag, *, viewer: str = "none") -> int:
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
    print(f"recording: {result.rrd_path}  (open it with: rerun {result.rrd_path})", flush=True)
    print(f"metrics:   {result.metrics_path}", flush=True)
    return 0


class _Link:
    """What the operator knows of the link: delays, loss, feedback and presence."""

    def __init__(self, rate_hz: float) -> None:
        self.rate = rate_hz
        self.seq_ring = np.full(SEQ_RING, -1, dtype=np.int64)
        self.newest_seq = -1
        self.first_seq = 0
        self.newest_stamp = 0
        self.downlink_s: deque[float] = deque(maxlen=SAMPLES_KEPT)
        self.uplink_s: deque[float] = deque(maxlen=SAMPLES_KEPT)
        self.lag_sum = 0.0
        self.lag_n = 0
        self.feedback_lost = False
        self.feedback_losses = 0
        self.robot_gone = False
        self.robot_losses = 0

    def downlink_loss(self) -> float:
        """Fraction of poses missing in the loss window (NaN before it fills)."""
        hi = self.newest_seq - round(LOSS_LAG_S * self.rate)
        lo = hi - round(LOSS_WINDOW_S * self.rate) + 1
        if lo < self.first_seq or hi - lo + 1 > SEQ_RING:
            return math.nan
        got = np.count_nonzero((self.seq_ring >= lo) & (self.seq_ring <= hi))
        return 1.0 - got / (hi - lo + 1)


def drive(cfg: RunConfig, stop: StopFlag, *, viewer: str = "none") -> RunResult | None:
    """The operator's run; ``None`` if the robot never answered."""
    keys = Keys(cfg.zenoh.namespace, cfg.zenoh.robot_id)
    op = cfg.operator
    dt = op.dt_s
    rate = op.rate_hz
    bad = BadMessages(log)
    inbox = Inbox(bad)
    presence = RobotPresence()
    sender = f"operator-{os.getpid()}-{secrets.token_hex(4)}"
    session = open_session(cfg.zenoh, "operator")
    source: CommandSource | None = None
    views: Views | None = None
    try:
        subs = [
            session.declare_subscriber(keys.inp(OPERATOR, "pose"), inbox.on_pose),
            session.declare_subscriber(keys.truth, inbox.on_truth),
            session.declare_subscriber(keys.inp(OPERATOR, "camera"), inbox.on_camera),
        ]
        token_sub = session.liveliness().declare_subscriber(
            keys.remote_alive, presence.on_token, history=True
        )
        cmd_pub = session.declare_publisher(
            keys.out(OPERATOR, "cmd_vel"),
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        seq = 0
        commands: list[tuple[float, float]] = []  # by seq

        def send(linear: float, angular: float) -> tuple[int, int]:
            nonlocal seq
            stamp = time.time_ns()
            cmd_pub.put(encode_cmd_vel(CmdVel(seq, stamp, linear, angular, sender)))
            seq += 1
            return seq - 1, stamp

        log.info("waiting for the robot's pose on %s", keys.inp(OPERATOR, "pose"))
        deadline = time.monotonic() + op.wait_for_robot_s
        while not inbox.first_pose.wait(0.05):
            if stop.is_set() or time.monotonic() > deadline:
                print(
                    f"tp-operator: no pose from the robot on {keys.inp(OPERATOR, 'pose')} "
                    f"within {op.wait_for_robot_s:.0f} s",
                    flush=True,
                )
                return None
        first = inbox.drain()[-1][0]
        x0 = np.array([first.x, first.y, first.yaw])
        estimators = make_estimators(
            cfg.estimator, x0, dt, cfg.channel.downlink.delay.build().cdf, jitter_s=LOOP_JITTER_S
        )
        track_names = tuple(estimators)
        timeline = CommandTimeline(cfg.robot, dt, cfg.channel.uplink.delay.build())
        source = make_source(op, cfg.robot, dt)
        people = [ScriptedPath(p.path_m, p.speed_mps, loop=p.loop) for p in cfg.remote.room.people]
        if op.view_rate_hz > 0:
            views = Views(cfg)
        run_dir = _new_run_dir(Path(op.out_dir))
        display = Display(run_dir / "operator.rrd", cfg.robot, cfg.remote.room, viewer)
        if display.viewer_url:
            print(f"tp-operator: web viewer at {display.viewer_url}", flush=True)
        if views is not None and not views.wait_started(VIEWS_START_TIMEOUT_S):
            log.warning("views: the renderer is not up; no predicted view until it is")
        display_every = max(1, round(rate / op.display_rate_hz))
        view_every = max(1, round(rate / op.view_rate_hz)) if op.view_rate_hz > 0 else 0
        error_every = (
            max(1, round(rate / op.view_error_rate_hz)) if op.view_error_rate_hz > 0 else 0
        )
        rec = Recorder(track_names, 1 << 15)
        link = _Link(rate)
        link.newest_stamp = first.stamp_ns
        link.first_seq = first.seq + 1
        newest_pose = x0
        newest_step = first.step
        landings: list[tuple[int, float, float]] = []
        latencies_ns: deque[int] = deque(maxlen=SAMPLES_KEPT)
        asekf = estimators.get("asekf")
        ctl = asekf if asekf is not None else next(iter(estimators.values()))
        nis_est = ctl
        log.info("driving with the %s source", source.name)
        settle_ticks = round(op.settle_s * rate)
        done_at: int | None = None
        state_ns = time.time_ns()

        def fuse(now_ns: int) -> None:
            """Fuse every pose that has arrived, with its lag at ``now_ns``."""
            arrived = inbox.drain()
            if not arrived:
                return
            zs = np.array([(p.x, p.y, p.yaw) for p, _ in arrived])
            lags = [max(0, round((now_ns - p.stamp_ns) * 1e-9 * rate)) for p, _ in arrived]
            seqs = [p.seq for p, _ in arrived]
            for est in estimators.values():
                est.update_batch(zs, lags, seqs)
            done = time.perf_counter_ns()
            for p, at in arrived:
                latencies_ns.append(done - at)
                d = (now_ns - p.stamp_ns) * 1e-9
                link.downlink_s.append(d)
                link.lag_sum += d
                link.lag_n += 1
                up = timeline.echo(p.cmd_seq, p.stamp_ns)
                if up is not None:
                    link.uplink_s.append(up)
                remember(p)

        def remember(p: Pose) -> None:
            """Count a received pose (for the loss) and keep the newest by stamp."""
            nonlocal newest_pose, newest_step
            link.seq_ring[p.seq % SEQ_RING] = p.seq
            link.newest_seq = max(link.newest_seq, p.seq)
            if p.stamp_ns > link.newest_stamp:
                link.newest_stamp = p.stamp_ns
                newest_pose = np.array([p.x, p.y, p.yaw])
                newest_step = p.step

        # Poses that arrived while the run was set up are older than its start:
        # counted as received, not fused.
        for p, _ in inbox.drain():
            remember(p)
        loop = RateLoop(rate)
        t0, t0_ns = time.monotonic(), time.time_ns()
        tick = 0
        while not stop.is_set():
            now_ns = time.time_ns()
            t_s = tick * dt
            # -- presence and feedback -------------------------------------------------
            for alive in presence.take_changes():
                if alive and link.robot_gone:
                    link.robot_gone = False
                    log.info("the robot is back: commanding again")
                    display.event(t_s, "robot back: commanding again", "INFO")
                elif not alive and not link.robot_gone:
                    link.robot_gone = True
                    link.robot_losses += 1
                    log.warning("the robot is gone (liveliness lost): sending zero commands")
                    display.event(t_s, "robot gone (liveliness lost): commands stopped")
            age = inbox.feedback_age_s()
            if age > op.feedback_timeout_s and not link.feedback_lost:
                link.feedback_lost = True
                link.feedback_losses += 1
                log.warning("feedback lost: no pose for %.0f ms; predicting", age * 1e3)
                display.event(t_s, f"feedback lost: no pose for {age * 1e3:.0f} ms")
            elif age <= op.feedback_timeout_s and link.feedback_lost:
                link.feedback_lost = False
                log.info("feedback back")
                display.event(t_s, "feedback back", "INFO")
            # -- command ---------------------------------------------------------------
            commanding = not link.robot_gone and not source.done
            # Only a closed-loop source steers on a pose (the one its command lands at).
            control_pose = (
                timeline.landing(ctl.x) if commanding and source.name == "waypoints" else x0
            )
            v, w = source.next(control_pose) if commanding else (0.0, 0.0)
            cmd_seq, stamp = send(v, w)
            commands.append((v, w))
            timeline.sent(tick, cmd_seq, stamp, (v, w))
            u = timeline.applied(tick)
            for est in estimators.values():
                est.predict(u, dt)
            state_ns = now_ns
            fuse(state_ns)
            rec.add(now_ns, u, {n: e.x for n, e in estimators.items()})
            # -- display ---------------------------------------------------------------
            if tick % display_every == 0:
                poses = {n: e.x for n, e in estimators.items()}
                poses.setdefault("measured", newest_pose)  # drawn even when not compared
                truth = inbox.latest_truth()
                if truth is not None:
                    poses["truth"] = truth
                    for n in track_names:
                        e = float(np.hypot(*(poses[n][:2] - truth[:2]))) * 1e3
                        display.scalar(f"errors/{n}", t_s, e)
                if asekf is not None:
                    landing = timeline.landing(asekf.x)
                    poses["landing"] = landing
                    landings.append((cmd_seq, float(landing[0]), float(landing[1])))
                sim_now = newest_step * cfg.remote.dt_s + (now_ns - link.newest_stamp) * 1e-9
                people_xy = np.array([pp.at(sim_now) for pp in people]) if people else None
                cov = asekf.P[:2, :2] if asekf is not None else None
                display.frame(t_s, poses, cov, people_xy)
                display.scalar("delays/feedback_age", t_s, (now_ns - link.newest_stamp) * 1e-6)
                if link.lag_n:
                    display.scalar("delays/downlink", t_s, link.lag_sum / link.lag_n * 1e3)
                    link.lag_sum, link.lag_n = 0.0, 0
                display.scalar("delays/uplink", t_s, timeline.last_delay_s * 1e3)
                display.scalar("loss/downlink", t_s, link.downlink_loss() * 100.0)
                display.scalar("nis/asekf", t_s, nis_est.stats.last_nis)
                display.status(t_s, _status_text(link, presence.alive, age, op.feedback_timeout_s,
                                                 timeline.delay_s, source.name))  # fmt: skip
            # At most one image or one piece of the display frame per tick.
            frame = inbox.take_frame()
            predicted = views.poll() if views is not None else None
            if frame is not None:
                display.image("camera/delayed", t_s, frame.data, frame.width, frame.height)
            elif predicted is not None and views is not None:
                display.image("camera/predicted", t_s, predicted, views.width, views.height)
            else:
                display.pump()
            if views is not None and view_every and tick % view_every == 0 and asekf is not None:
                truth = inbox.latest_truth() if error_every else None
                triple = truth is not None and tick % error_every < view_every
                views.request(
                    tick, asekf.x, truth if triple else None, newest_pose if triple else None
                )
            tick += 1
            if source.done and done_at is None:
                done_at = tick
                log.info("the %s source is done; settling for %.1f s", source.name, op.settle_s)
            if done_at is not None and tick >= done_at + settle_ticks:
                break
            # -- wait for the next tick, fusing poses as they arrive ---------------------
            # Ticks are on absolute deadlines from the start, on the wall clock the
            # measurement lags come from.
            deadline = t0 + tick * dt
            while (remaining := deadline - time.monotonic()) > 0:
                if inbox.wake.wait(remaining):
                    inbox.wake.clear()
                    fuse(state_ns)
            loop.record()
            # Ticks the loop could not keep up with (a stalled machine) are predicted
            # with the command the robot keeps applying (the last one sent), not
            # dropped; a scripted source moves on through them as time does.
            behind = int((time.monotonic() - t0) / dt) - tick
            if behind > 0:
                for _ in range(behind):
                    if commanding and not source.done:
                        source.next(control_pose)
                    timeline.sent(tick, -1, 0, (v, w))
                    u = timeline.applied(tick)
                    for est in estimators.values():
                        est.predict(u, dt)
                    rec.add(t0_ns + round(tick * dt * 1e9), u,
                            {n: e.x for n, e in estimators.items()})  # fmt: skip
                    tick += 1
                loop.skip(behind)
        for _ in range(3):
            send(0.0, 0.0)
        for sub in subs:
            sub.undeclare()
        token_sub.undeclare()
        display.close(tick * dt)
        log.info("loop: %s; %d ticks caught up", loop.summary(), loop.skipped)
        if stop.is_set():
            log.info("stopped by %s after %d ticks", stop.signal_name or "request", tick)
        return _finish(cfg, run_dir, display, inbox, rec, estimators, track_names, loop, bad,
                       link, landings, latencies_ns, views, timeline, commands)  # fmt: skip
    finally:
        if source is not None:
            source.close()
        if views is not None:
            views.close()
        session.close()


def _status_text(
    link: _Link, alive: bool, age_s: float, timeout_s: float, uplink_s: float, source: str
) -> str:
    """The link status panel (markdown)."""
    robot = (
        "**robot: alive**" if alive and not link.robot_gone else "**ROBOT GONE: commands stopped**"
    )
    if link.feedback_lost or age_s > timeout_s:
        feedback = f"**FEEDBACK LOST**: no pose for {age_s * 1e3:.0f} ms; predicting"
    else:
        feedback = f"feedback: newest pose arrived {age_s * 1e3:.0f} ms ago"
    return (
        f"{robot} · {feedback}  \n"
        f"uplink delay in use {uplink_s * 1e3:.0f} ms · command source: {source}"
    )


def _finish(
    cfg: RunConfig,
    run_dir: Path,
    display: Display,
    inbox: Inbox,
    rec: Recorder,
    estimators: dict[str, Estimator],
    track_names: tuple[str, ...],
    loop: RateLoop,
    bad: BadMessages,
    link: _Link,
    landings: list[tuple[int, float, float]],
    latencies_ns: deque[int],
    views: Views | None,
    timeline: CommandTimeline,
    commands: list[tuple[float, float]],
) -> RunResult:
    """Errors against truth, the trajectory CSV and metrics.json of a run."""
    dt = cfg.operator.dt_s
    n = rec.n
    truth_t, truth, truth_cmd = inbox.truth_arrays()
    metrics: dict[str, dict[str, float]] = {}
    landing_rmse = math.nan
    if len(truth_t) >= 2 and n > 0:
        ref = interpolate_truth(rec.tick_ns[:n], truth_t, truth)
        metrics = {name: pose_errors(rec.tracks[name][:n], ref) for name in track_names}
        landing_rmse = _landing_rmse(landings, truth, truth_cmd)
        # The run as a trajectory CSV (truth at each tick, the command the robot
        # applied in it), to replay offline through the same models and estimators.
        ok = np.all(np.isfinite(ref), axis=1)
        if ok.sum() >= 2:
            first_ok, last_ok = int(np.argmax(ok)), len(ok) - int(np.argmax(ok[::-1]))
            seg = slice(first_ok, last_ok)
            if np.all(ok[seg]):
                applied = _applied_from_truth(cfg, rec, truth_t, truth_cmd, commands)
                traj = Trajectory(ref[seg], applied[seg][:-1], dt)
                write_trajectory(run_dir / "trajectory.csv", traj, first_ok * dt)
    p50, p99 = loop.percentiles_ms()
    summary: dict[str, object] = {
        "metrics": metrics,
        "landing_rmse_mm": landing_rmse,
        "view_error": views.summary() if views is not None else {},
        "pose_to_estimate_latency_ms": _percentiles(latencies_ns, 1e-6),
        "delays_ms": {
            "uplink": _percentiles(link.uplink_s, 1e3),
            "downlink": _percentiles(link.downlink_s, 1e3),
            "uplink_in_use": timeline.delay_s * 1e3,
        },
        "ticks": n,
        "rate_hz": cfg.operator.rate_hz,
        "source": cfg.operator.source,
        "loop": {
            "deadline_misses": loop.deadline_misses,
            "period_error_p50_ms": p50,
            "period_error_p99_ms": p99,
            "longest_period_ms": loop.max_period_s * 1e3,
            "ticks_caught_up": loop.skipped,
        },
        "faults": {
            "feedback_losses": link.feedback_losses,
            "robot_losses": link.robot_losses,
        },
        "received": dict(inbox.received),
        "dropped_messages": bad.summary(),
        "estimator_stats": {k: e.stats.as_dict() for k, e in estimators.items()},
    }
    metrics_path = run_dir / "metrics.json"
    _write_atomic(metrics_path, json.dumps(summary, indent=2))
    return RunResult(run_dir, display.rrd_path, metrics_path, metrics, summary)


def _landing_rmse(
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


def _applied_from_truth(
    cfg: RunConfig,
    rec: Recorder,
    truth_t: np.ndarray,
    truth_cmd: np.ndarray,
    commands: list[tuple[float, float]],
) -> np.ndarray:
    """The commands the robot applied in each tick: the command the truth's
    ``cmd_seq`` names at that time, through the driver's limits."""
    n = rec.n
    idx = np.clip(np.searchsorted(truth_t, rec.tick_ns[:n], side="right") - 1, 0, None)
    limiter = DriveLimiter(cfg.robot)
    out = np.zeros((n, 2))
    dt = cfg.operator.dt_s
    for i in range(n):
        s = int(truth_cmd[idx[i]])
        target = commands[s] if 0 <= s < len(commands) else (0.0, 0.0)
        out[i] = limiter.step(*target, dt)
    return out
