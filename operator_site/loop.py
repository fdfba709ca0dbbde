"""The operator's loop: what it does with what arrived, tick by tick, with no
network, no display library, no sleeping and no clock inside.

:class:`OperatorLoop` is driven from outside (:mod:`operator_site.node` wires it
to Zenoh, rerun and the clock; a test drives it with synthetic inputs):

* :meth:`OperatorLoop.tick` once a tick, with what arrived (:class:`TickInput`)
  and the time; it returns what to send and what to draw (:class:`TickOutput`);
* :meth:`OperatorLoop.on_poses` whenever poses arrive between ticks;
* :meth:`OperatorLoop.catch_up` for ticks the caller could not keep up with;
* :meth:`OperatorLoop.halt` for the zero commands sent at the end.

Times are wall-clock nanoseconds (``time.time_ns()`` live), the clock the poses'
stamps are on: the tick's time, and each pose's arrival (:class:`Arrival`). Run
time on the display is ``ticks * dt_s``.

Decisions made here:

* Every received pose reaches the known-lag AS-EKF with its own lag (from its
  ``stamp_ns``; the sites' clocks are synchronised, by NTP across hosts),
  whatever order it arrives in. It is fused as soon as it is handed over
  (:meth:`OperatorLoop.on_poses`), not at the next tick, with its lag at the
  time of the current estimate (the last tick's).
* The feedback age is the time since the newest arrival (not the newest stamp:
  a link that is slow but alive is not a lost feedback).
* The estimators are driven by the commands as the robot applies them (round-trip
  compensation, :mod:`operator_site.roundtrip`), and the display shows where
  the command being sent now will take effect.
* The EKF baseline fuses each pose as it arrives, as if it were current (the
  paper's baseline). The naive "delayed measurement" display (``measured``)
  keeps the newest pose by stamp.
* Faults: no pose for ``feedback_timeout_s`` -> a "feedback lost" event (the
  estimators keep predicting, their covariance growing), and "feedback back"
  when one arrives. The robot's liveliness token gone -> the loop sends zero
  commands, no longer asks its command source (a scripted path pauses where it
  was) and says so; the token back -> the source resumes.
* Ticks the caller could not keep up with (a stalled machine) are predicted
  with the command the robot keeps applying (the last one sent), not dropped;
  a scripted source moves on through them as time does.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from estimator.base import Estimator
from operator_site.estimators import make_estimators
from operator_site.roundtrip import CommandTimeline
from operator_site.sources import CommandSource
from tp_common.config import RunConfig
from tp_common.model.room import ScriptedPath
from tp_common.wire import CameraFrame, CmdVel, Pose

log = logging.getLogger("tp-operator")

#: Ring of received pose seqs the downlink loss is counted in.
SEQ_RING = 4096
#: Window (s) of the downlink loss, and how far behind the newest pose it ends
#: (so that late poses of a reordering link have arrived).
LOSS_WINDOW_S = 1.0
LOSS_LAG_S = 0.5
#: Recent samples (realised delays) kept for the percentiles at exit.
SAMPLES_KEPT = 100_000
#: Scheduling delay of the live loop the estimators' horizon allows for (s): a
#: pose fused this much later than it arrived is still used.
LOOP_JITTER_S = 0.05
#: Zero commands sent when the loop ends (one may be lost on the way).
HALT_COMMANDS = 3


class Arrival(NamedTuple):
    """A delayed pose and when it arrived (ns, wall clock)."""

    pose: Pose
    arrived_ns: int


@dataclass(frozen=True)
class TickInput:
    """What arrived since the last tick (all optional)."""

    #: Delayed poses not handed over yet (fused in this tick).
    poses: Sequence[Arrival] = ()
    #: Ground-truth poses (they do not pass through the channel), oldest first.
    truth: Sequence[Pose] = ()
    #: The newest delayed camera frame not drawn yet.
    frame: CameraFrame | None = None
    #: The view rendered from the AS-EKF pose (RGB bytes of the camera's size).
    predicted_view: bytes | None = None
    #: Changes of the robot's liveliness token, oldest first (True: appeared).
    presence: Sequence[bool] = ()


@dataclass(frozen=True)
class Event:
    """A link or robot event for the display's log."""

    text: str
    level: str = "WARN"


@dataclass(frozen=True)
class DisplayFrame:
    """One frame of the predictive display."""

    #: Poses (3,) by name: the estimators', ``measured``, ``truth`` (when known)
    #: and ``landing`` (where the command sent now takes effect).
    poses: dict[str, np.ndarray]
    #: The AS-EKF's position covariance (2, 2) (m²), if it runs.
    cov_xy: np.ndarray | None
    #: The people's scripted positions now (k, 2) (m), if any.
    people_xy: np.ndarray | None
    #: Plot points: (entity, value) (mm, ms, %, NIS).
    scalars: tuple[tuple[str, float], ...]
    #: The link status panel (markdown).
    status: str


@dataclass(frozen=True)
class Image:
    """An RGB image to draw (``height`` rows of ``width`` pixels)."""

    entity: str
    rgb: bytes
    width: int
    height: int


@dataclass(frozen=True)
class ViewRequest:
    """Render the view from ``asekf`` (3,); with ``truth`` and ``delayed`` the
    view error's two views too."""

    step: int
    asekf: np.ndarray
    truth: np.ndarray | None
    delayed: np.ndarray | None


@dataclass(frozen=True)
class TickOutput:
    """What one tick sends and draws."""

    #: The command to publish.
    command: CmdVel
    #: Run time of the tick (s).
    t_s: float
    events: tuple[Event, ...]
    #: A display frame, at the display rate.
    frame: DisplayFrame | None
    #: At most one image a tick (the delayed camera first); none: pump the display.
    image: Image | None
    #: A view to render, at the view rate.
    view_request: ViewRequest | None
    #: The source is done and the run has settled: stop ticking.
    finished: bool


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


class LinkState:
    """What the operator knows of the link: delays, loss, feedback and presence."""

    def __init__(self, rate_hz: float, first: Pose) -> None:
        self.rate = rate_hz
        self.seq_ring = np.full(SEQ_RING, -1, dtype=np.int64)
        self.newest_seq = -1
        self.first_seq = first.seq + 1
        self.newest_stamp = first.stamp_ns
        self.newest_pose = np.array([first.x, first.y, first.yaw])
        self.newest_step = first.step
        self.downlink_s: deque[float] = deque(maxlen=SAMPLES_KEPT)
        self.uplink_s: deque[float] = deque(maxlen=SAMPLES_KEPT)
        self.lag_sum = 0.0
        self.lag_n = 0
        self.feedback_lost = False
        self.feedback_losses = 0
        self.alive = False
        self.robot_gone = False
        self.robot_losses = 0

    def remember(self, p: Pose) -> None:
        """Count a received pose (for the loss) and keep the newest by stamp."""
        self.seq_ring[p.seq % SEQ_RING] = p.seq
        self.newest_seq = max(self.newest_seq, p.seq)
        if p.stamp_ns > self.newest_stamp:
            self.newest_stamp = p.stamp_ns
            self.newest_pose = np.array([p.x, p.y, p.yaw])
            self.newest_step = p.step

    def downlink_loss(self) -> float:
        """Fraction of poses missing in the loss window (NaN before it fills)."""
        hi = self.newest_seq - round(LOSS_LAG_S * self.rate)
        lo = hi - round(LOSS_WINDOW_S * self.rate) + 1
        if lo < self.first_seq or hi - lo + 1 > SEQ_RING:
            return math.nan
        got = np.count_nonzero((self.seq_ring >= lo) & (self.seq_ring <= hi))
        return 1.0 - got / (hi - lo + 1)


def _every(rate_hz: float, of_hz: float) -> int:
    """Ticks of a ``rate_hz`` loop between events at ``of_hz`` (0: never)."""
    return max(1, round(rate_hz / of_hz)) if of_hz > 0 else 0


class OperatorLoop:
    """The operator's control loop: the command source, the estimators on the
    late poses, round-trip compensation, the link's faults and the display's
    content, tick by tick.

    Parameters
    ----------
    cfg : the run.
    source : the command source (the caller closes it).
    first : the first pose heard from the robot (the estimators start there) and
        when it arrived.
    sender : the sender id the commands carry.
    """

    def __init__(self, cfg: RunConfig, source: CommandSource, first: Arrival, sender: str) -> None:
        op = cfg.operator
        now_ns = first.arrived_ns
        first_pose = first.pose
        self.cfg = cfg
        self.dt_s = op.dt_s
        self.source = source
        self.sender = sender
        self.x0 = np.array([first_pose.x, first_pose.y, first_pose.yaw])
        delay_cdf = cfg.channel.downlink.delay.build().cdf
        self.estimators: dict[str, Estimator] = make_estimators(
            cfg.estimator, self.x0, self.dt_s, delay_cdf, jitter_s=LOOP_JITTER_S
        )
        self.track_names = tuple(self.estimators)
        self.asekf = self.estimators.get("asekf")
        #: The estimate a closed-loop source steers on and whose NIS is plotted.
        self.ctl = self.asekf if self.asekf is not None else next(iter(self.estimators.values()))
        self.timeline = CommandTimeline(cfg.robot, self.dt_s, cfg.channel.uplink.delay.build())
        people = cfg.remote.room.people
        self.people = [ScriptedPath(p.path_m, p.speed_mps, loop=p.loop) for p in people]
        self.link = LinkState(op.rate_hz, first_pose)
        self.recorder = Recorder(self.track_names, 1 << 15)
        #: Ground truth received: (stamp_ns, x, y, yaw, cmd_seq), in arrival order.
        self.truth: list[tuple[int, float, float, float, int]] = []
        #: The commands sent (linear, angular), by seq.
        self.commands: list[tuple[float, float]] = []
        #: Landing poses drawn: (seq of the command, x, y).
        self.landings: list[tuple[int, float, float]] = []
        self.ticks = 0
        self._seq = 0
        self._display_every = _every(op.rate_hz, op.display_rate_hz)
        self._view_every = _every(op.rate_hz, op.view_rate_hz)
        self._error_every = _every(op.rate_hz, op.view_error_rate_hz)
        self._settle_ticks = round(op.settle_s * op.rate_hz)
        self._done_at: int | None = None
        self._state_ns = now_ns
        self._last_arrival_ns = now_ns
        self._age_s = 0.0
        self._commanding = False
        self._control_pose = self.x0
        self._last_cmd = (0.0, 0.0)

    # -- what the caller drives ------------------------------------------------------

    def note_poses(self, arrivals: Sequence[Arrival]) -> None:
        """Poses that arrived while the run was set up, before its start: counted
        as received (for the loss, the newest pose and the feedback age), not
        fused (they are older than the estimators' start)."""
        self._arrived(arrivals)
        for a in arrivals:
            self.link.remember(a.pose)

    def on_poses(self, arrivals: Sequence[Arrival]) -> None:
        """Fuse poses as they arrive between ticks, each with its lag at the time
        of the current estimate."""
        self._arrived(arrivals)
        self._fuse(arrivals)

    def tick(self, inputs: TickInput, now_ns: int) -> TickOutput:
        """One tick at ``now_ns`` (ns): take what arrived, pick and return the
        command, predict, fuse, and return what to draw."""
        t_s = self.ticks * self.dt_s
        self._arrived(inputs.poses)
        for p in inputs.truth:
            self.truth.append((p.stamp_ns, p.x, p.y, p.yaw, p.cmd_seq))
        events = self._presence(inputs.presence) + self._feedback(now_ns)
        cmd = self._command(now_ns)
        u = self.timeline.applied(self.ticks)
        for est in self.estimators.values():
            est.predict(u, self.dt_s)
        self._state_ns = now_ns
        self._fuse(inputs.poses)
        self.recorder.add(now_ns, u, {n: e.x for n, e in self.estimators.items()})
        frame = self._frame(now_ns, t_s, cmd.seq) if self.ticks % self._display_every == 0 else None
        image = self._image(inputs)
        view = self._view_request()
        self.ticks += 1
        return TickOutput(cmd, t_s, tuple(events), frame, image, view, self._settled())

    def catch_up(self, times_ns: Sequence[int]) -> None:
        """Ticks the caller could not keep up with, at ``times_ns`` (ns): predicted
        with the last command sent, which the robot keeps applying."""
        for t_ns in times_ns:
            if self._commanding and not self.source.done:
                self.source.next(self._control_pose)
            self.timeline.sent(self.ticks, -1, 0, self._last_cmd)
            u = self.timeline.applied(self.ticks)
            for est in self.estimators.values():
                est.predict(u, self.dt_s)
            self.recorder.add(t_ns, u, {n: e.x for n, e in self.estimators.items()})
            self.ticks += 1

    def halt(self, now_ns: int) -> list[CmdVel]:
        """The zero commands that end the run."""
        return [self._next_cmd(now_ns, 0.0, 0.0) for _ in range(HALT_COMMANDS)]

    def truth_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Truth stamps (ns), poses (k, 3) and applied ``cmd_seq`` (k,), in stamp order."""
        rows = sorted(self.truth)
        if not rows:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
        stamps = np.array([r[0] for r in rows], dtype=np.int64)
        poses = np.array([r[1:4] for r in rows], dtype=float)
        cmd_seq = np.array([r[4] for r in rows], dtype=np.int64)
        return stamps, poses, cmd_seq

    # -- the parts of a tick -------------------------------------------------------

    def _arrived(self, arrivals: Sequence[Arrival]) -> None:
        for a in arrivals:
            self._last_arrival_ns = max(self._last_arrival_ns, a.arrived_ns)

    def _presence(self, changes: Sequence[bool]) -> list[Event]:
        link = self.link
        events = []
        for alive in changes:
            link.alive = alive
            if alive and link.robot_gone:
                link.robot_gone = False
                log.info("the robot is back: commanding again")
                events.append(Event("robot back: commanding again", "INFO"))
            elif not alive and not link.robot_gone:
                link.robot_gone = True
                link.robot_losses += 1
                log.warning("the robot is gone (liveliness lost): sending zero commands")
                events.append(Event("robot gone (liveliness lost): commands stopped"))
        return events

    def _feedback(self, now_ns: int) -> list[Event]:
        link = self.link
        timeout_s = self.cfg.operator.feedback_timeout_s
        age = self._age_s = (now_ns - self._last_arrival_ns) * 1e-9
        if age > timeout_s and not link.feedback_lost:
            link.feedback_lost = True
            link.feedback_losses += 1
            log.warning("feedback lost: no pose for %.0f ms; predicting", age * 1e3)
            return [Event(f"feedback lost: no pose for {age * 1e3:.0f} ms")]
        if age <= timeout_s and link.feedback_lost:
            link.feedback_lost = False
            log.info("feedback back")
            return [Event("feedback back", "INFO")]
        return []

    def _command(self, now_ns: int) -> CmdVel:
        """The command of this tick: the source's, or zero while the robot is gone."""
        source = self.source
        commanding = self._commanding = not self.link.robot_gone and not source.done
        # Only a closed-loop source steers on a pose (the one its command lands at).
        closed = commanding and source.name == "waypoints"
        self._control_pose = self.timeline.landing(self.ctl.x) if closed else self.x0
        v, w = source.next(self._control_pose) if commanding else (0.0, 0.0)
        cmd = self._next_cmd(now_ns, v, w)
        self._last_cmd = (v, w)
        self.commands.append((v, w))
        self.timeline.sent(self.ticks, cmd.seq, cmd.stamp_ns, (v, w))
        return cmd

    def _next_cmd(self, now_ns: int, linear: float, angular: float) -> CmdVel:
        cmd = CmdVel(self._seq, now_ns, linear, angular, self.sender)
        self._seq += 1
        return cmd

    def _fuse(self, arrivals: Sequence[Arrival]) -> None:
        """Fuse the poses arrived, with their lags at the time of the current estimate."""
        if not arrivals:
            return
        poses = [a.pose for a in arrivals]
        state_ns, rate = self._state_ns, self.cfg.operator.rate_hz
        zs = np.array([(p.x, p.y, p.yaw) for p in poses])
        lags = [max(0, round((state_ns - p.stamp_ns) * 1e-9 * rate)) for p in poses]
        seqs = [p.seq for p in poses]
        for est in self.estimators.values():
            est.update_batch(zs, lags, seqs)
        link = self.link
        for p in poses:
            d = (state_ns - p.stamp_ns) * 1e-9
            link.downlink_s.append(d)
            link.lag_sum += d
            link.lag_n += 1
            up = self.timeline.echo(p.cmd_seq, p.stamp_ns)
            if up is not None:
                link.uplink_s.append(up)
            link.remember(p)

    def _latest_truth(self) -> np.ndarray | None:
        """The newest truth pose (3,) received, if any."""
        return np.array(self.truth[-1][1:4]) if self.truth else None

    def _frame(self, now_ns: int, t_s: float, cmd_seq: int) -> DisplayFrame:
        """The display frame of this tick."""
        link, asekf = self.link, self.asekf
        poses = {n: np.array(e.x) for n, e in self.estimators.items()}
        poses.setdefault("measured", link.newest_pose)  # drawn even when not compared
        scalars: list[tuple[str, float]] = []
        truth = self._latest_truth()
        if truth is not None:
            poses["truth"] = truth
            for n in self.track_names:
                e = float(np.hypot(*(poses[n][:2] - truth[:2]))) * 1e3
                scalars.append((f"errors/{n}", e))
        if asekf is not None:
            landing = self.timeline.landing(asekf.x)
            poses["landing"] = landing
            self.landings.append((cmd_seq, float(landing[0]), float(landing[1])))
        sim_now = link.newest_step * self.cfg.remote.dt_s + (now_ns - link.newest_stamp) * 1e-9
        people_xy = np.array([pp.at(sim_now) for pp in self.people]) if self.people else None
        cov = np.array(asekf.P[:2, :2]) if asekf is not None else None
        scalars.append(("delays/feedback_age", (now_ns - link.newest_stamp) * 1e-6))
        if link.lag_n:
            scalars.append(("delays/downlink", link.lag_sum / link.lag_n * 1e3))
            link.lag_sum, link.lag_n = 0.0, 0
        scalars.append(("delays/uplink", self.timeline.last_delay_s * 1e3))
        scalars.append(("loss/downlink", link.downlink_loss() * 100.0))
        scalars.append(("nis/asekf", self.ctl.stats.last_nis))
        return DisplayFrame(poses, cov, people_xy, tuple(scalars), self._status_text())

    def _status_text(self) -> str:
        """The link status panel (markdown)."""
        link, age_s = self.link, self._age_s
        if link.alive and not link.robot_gone:
            robot = "**robot: alive**"
        else:
            robot = "**ROBOT GONE: commands stopped**"
        if link.feedback_lost or age_s > self.cfg.operator.feedback_timeout_s:
            feedback = f"**FEEDBACK LOST**: no pose for {age_s * 1e3:.0f} ms; predicting"
        else:
            feedback = f"feedback: newest pose arrived {age_s * 1e3:.0f} ms ago"
        return (
            f"{robot} · {feedback}  \n"
            f"uplink delay in use {self.timeline.delay_s * 1e3:.0f} ms · "
            f"command source: {self.source.name}"
        )

    def _image(self, inputs: TickInput) -> Image | None:
        """At most one image a tick: the delayed camera frame first."""
        frame = inputs.frame
        if frame is not None:
            return Image("camera/delayed", frame.data, frame.width, frame.height)
        if inputs.predicted_view is not None:
            r = self.cfg.remote
            return Image(
                "camera/predicted", inputs.predicted_view, r.camera_width_px, r.camera_height_px
            )
        return None

    def _view_request(self) -> ViewRequest | None:
        """The view to render in this tick, at the view rate; the view error's
        views with it at the view error rate, when the truth is known."""
        tick, every, asekf = self.ticks, self._view_every, self.asekf
        if not every or tick % every or asekf is None:
            return None
        truth = self._latest_truth() if self._error_every else None
        triple = truth is not None and tick % self._error_every < every
        delayed = np.array(self.link.newest_pose) if triple else None
        return ViewRequest(tick, np.array(asekf.x), truth if triple else None, delayed)

    def _settled(self) -> bool:
        """Whether the source is done and the run has settled since."""
        if self.source.done and self._done_at is None:
            self._done_at = self.ticks
            log.info(
                "the %s source is done; settling for %.1f s",
                self.source.name,
                self.cfg.operator.settle_s,
            )
        return self._done_at is not None and self.ticks >= self._done_at + self._settle_ticks


__all__ = [
    "Arrival",
    "DisplayFrame",
    "Event",
    "Image",
    "OperatorLoop",
    "Recorder",
    "TickInput",
    "TickOutput",
    "ViewRequest",
]
