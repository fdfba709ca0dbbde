"""The operator's loop: what it does with what arrived, tick by tick, with no
network, no display library, no sleeping and no clock inside.

:class:`OperatorLoop` is driven from outside (:mod:`operator_site.node` wires it
to Zenoh, rerun and the clock; a test drives it with synthetic inputs): the
caller wakes it when something is due (:meth:`OperatorLoop.next_due_ns`) or
poses have arrived, and calls :meth:`OperatorLoop.advance` with what arrived
and the time. The loop runs every tick due by then, in a batch (the paper's
500 Hz step, whatever the wake-up rate), fuses the poses and returns what to
send and what to draw (:class:`TickOutput`); :meth:`OperatorLoop.halt` gives
the zero commands sent at the end.

Times are wall-clock nanoseconds (``time.time_ns()`` live), the clock the poses'
stamps are on. Tick ``k`` is due at ``start + k * dt_s`` (``start``: the time
given to the constructor) and its estimate is the robot's pose at that time;
run time on the display is ``ticks * dt_s``.

Decisions made here:

* Every received pose reaches the known-lag AS-EKF with its own lag (from its
  ``stamp_ns``; the sites' clocks are synchronised, by NTP across hosts),
  whatever order it arrives in. It is fused as soon as it is handed over, at
  the newest tick due then, with its lag from that tick's time; that tick's
  estimate includes it. Poses are told apart by their source's session and
  ``seq``: a restarted robot counts from 0 again, and its poses are fused at
  once, not taken for duplicates.
* A new session of the robot is a robot started again, perhaps somewhere
  else (the simulated one starts again at its start pose; a real one's pose
  frame may be reset): the estimators start again at its first pose, as at the
  run's start, and do not take it for an outlier of the old robot (the gate
  would refuse it, and the estimate stay with the old robot until the gate's
  lockout gives way). Their counters go on. Poses of an older session that
  arrive after it (a late copy on a reordering link) are of a robot that is no
  more: counted, not fused.
* Commands go out every ``command_every`` ticks (``[operator]
  command_rate_hz``); the robot holds the last one in between, and the
  estimators are driven with it. When several command ticks fell due in one
  wake-up (a stalled machine), the source moves on through all of them, as
  time does, and only the newest command is sent (an older one would be stale
  on arrival).
* A command the operator changes by hand (``TickInput.command_now``: a key
  pressed or released in the browser console) is sent at once, in the newest
  tick due, not at the next command tick: the command clock would add up to a
  period (20 ms) between the key and the wire. Unless a command tick is due in
  that wake-up anyway, which then sends it. The clock's cadence is unchanged.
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
* A display frame is drawn for the newest display tick of a batch, a view
  asked for at the newest view tick; at most one image a wake-up.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from estimator.base import Estimator
from operator_site.estimators import make_estimators
from operator_site.roundtrip import MEDIAN_EVERY, CommandTimeline
from operator_site.shown import DISPLAYS, Shown, covariance_uncertainty_m, unseen_motion_m
from operator_site.sources import CommandSource
from tp_common.bounded import LruDict
from tp_common.config import RunConfig
from tp_common.model.people import ScriptedPath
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
#: Sessions of the robot remembered (a pose of a forgotten one counts as a restart).
MAX_SESSIONS = 64
#: Bits of a pose's identity that hold its ``seq`` (the rest: its session's number).
SEQ_BITS = 40


class Arrival(NamedTuple):
    """A delayed pose and when it arrived (ns, wall clock)."""

    pose: Pose
    arrived_ns: int


class TruthRecord(NamedTuple):
    """The ground truth received (k samples), in stamp order."""

    #: When each sample was true (ns, wall clock) (k,).
    stamp_ns: np.ndarray
    #: The true poses (k, 3).
    pose: np.ndarray
    #: The ``cmd_seq`` the robot had applied (k,).
    cmd_seq: np.ndarray
    #: The robot's session of each sample, numbered in the order first received (k,).
    session: np.ndarray
    #: The robot's step of each sample (k,) (a ROS 2 truth's: its message's seq).
    step: np.ndarray


class _TruthArrays:
    """:class:`TruthRecord` of a growing list of truth rows (arrival order), kept
    as arrays: each :meth:`update` converts only the rows added since the last
    (a Python loop over a 10-minute run's 300,000 rows took a snapshot 0.8 s),
    and sorts by stamp only when the new rows do not follow the old ones."""

    def __init__(self) -> None:
        self._lock = threading.Lock()  # the snapshots' thread and the loop's
        self._n = 0
        self._numbers: dict[str, int] = {}
        empty = np.zeros(0, dtype=np.int64)
        self._record = TruthRecord(empty, np.zeros((0, 3)), empty, empty, empty)

    def update(self, rows: list[tuple[int, float, float, float, int, str, int]]) -> TruthRecord:
        """The record of ``rows`` (which only ever grows), in stamp order."""
        with self._lock:
            return self._update(rows)

    def _update(self, rows: list[tuple[int, float, float, float, int, str, int]]) -> TruthRecord:
        new = rows[self._n :]
        if not new:
            return self._record
        self._n += len(new)
        numbers = self._numbers
        for r in new:  # sessions numbered in the order they were received
            numbers.setdefault(r[5], len(numbers))
        chunk = TruthRecord(
            np.array([r[0] for r in new], dtype=np.int64),
            np.array([r[1:4] for r in new], dtype=float),
            np.array([r[4] for r in new], dtype=np.int64),
            np.array([numbers[r[5]] for r in new], dtype=np.int64),
            np.array([r[6] for r in new], dtype=np.int64),
        )
        old = self._record
        in_order = bool(np.all(np.diff(chunk.stamp_ns) >= 0)) and (
            len(old.stamp_ns) == 0 or chunk.stamp_ns[0] >= old.stamp_ns[-1]
        )
        merged = TruthRecord(*(np.concatenate([a, b]) for a, b in zip(old, chunk, strict=True)))
        if not in_order:
            order = np.argsort(merged.stamp_ns, kind="stable")
            merged = TruthRecord(*(a[order] for a in merged))
        self._record = merged
        return merged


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
    #: The source's command changed by the operator's hand: send it now.
    command_now: bool = False


@dataclass(frozen=True)
class Event:
    """A link or robot event for the display's log."""

    text: str
    level: str = "WARN"


@dataclass(frozen=True)
class LinkStatus:
    """What the link status panel says."""

    #: The robot's liveliness token is there (it obeys commands).
    alive: bool
    #: No pose for ``feedback_timeout_s``: the display shows a prediction only.
    feedback_lost: bool
    #: Time since the newest pose arrived (s).
    feedback_age_s: float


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
    #: The link status panel (markdown), and what it says.
    status: str
    link: LinkStatus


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
    """What one wake-up of the loop sends and draws."""

    #: The commands to publish (none between command ticks).
    commands: tuple[CmdVel, ...]
    #: Run time of the newest tick run (s).
    t_s: float
    #: Ticks run in this wake-up (the display is pumped once for each).
    ticks: int
    events: tuple[Event, ...]
    #: A display frame, when a display tick was run.
    frame: DisplayFrame | None
    #: At most one image a wake-up (the delayed camera first); none: pump the display.
    image: Image | None
    #: A view to render, when a view tick was run.
    view_request: ViewRequest | None
    #: The source is done and the run has settled: stop.
    finished: bool
    #: A command went out off the command clock (``TickInput.command_now``).
    prompt: bool = False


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

    def add(
        self, tick_ns: np.ndarray, applied: np.ndarray, estimates: dict[str, np.ndarray]
    ) -> None:
        """Record a batch of ticks: their times (k,), the commands applied (k, 2)
        and each estimator's estimates (k, 3)."""
        k = len(tick_ns)
        while self.n + k > len(self.tick_ns):
            self._grow()
        i, j = self.n, self.n + k
        self.tick_ns[i:j] = tick_ns
        self.applied[i:j] = applied
        for name, x in estimates.items():
            self.tracks[name][i:j] = x
        self.n = j

    def amend(self, estimates: dict[str, np.ndarray]) -> None:
        """Replace the newest tick's estimates (3,) (after a fusion in it)."""
        if self.n:
            for name, x in estimates.items():
                self.tracks[name][self.n - 1] = x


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

    def restart(self, p: Pose) -> None:
        """The robot restarted (a new session): its ``seq`` counts from 0 again,
        so the loss is counted afresh from ``p``."""
        self.seq_ring[:] = -1
        self.newest_seq = -1
        self.first_seq = p.seq + 1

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


def _next_multiple(k: int, every: int) -> int:
    """The first multiple of ``every`` at or after ``k``."""
    return -(-k // every) * every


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

    def __init__(
        self,
        cfg: RunConfig,
        source: CommandSource,
        first: Arrival,
        sender: str,
        start_ns: int | None = None,
    ) -> None:
        op = cfg.operator
        first_pose = first.pose
        self.cfg = cfg
        self.dt_s = op.dt_s
        self._dt_ns = round(op.dt_s * 1e9)
        #: When tick 0 is due (ns): the first pose's arrival unless given.
        self.start_ns = first.arrived_ns if start_ns is None else start_ns
        self.source = source
        self.sender = sender
        self.x0 = np.array([first_pose.x, first_pose.y, first_pose.yaw])
        delay_cdf = self._delay_cdf = cfg.channel.downlink.delay.build().cdf
        #: The display mode the source steers on, and the estimator it draws
        #: (run whether or not it is compared).
        self.display_mode = (
            DISPLAYS[source.display_mode] if source.display_mode is not None else None
        )
        names = tuple(cfg.estimator.run)
        if self.display_mode is not None and self.display_mode.estimator not in names:
            names += (self.display_mode.estimator,)
        self.estimators: dict[str, Estimator] = make_estimators(
            cfg.estimator, self.x0, self.dt_s, delay_cdf, names, jitter_s=LOOP_JITTER_S
        )
        self.track_names = tuple(self.estimators)
        self.asekf = self.estimators.get("asekf")
        #: The estimate whose NIS is plotted.
        self.ctl = self.asekf if self.asekf is not None else next(iter(self.estimators.values()))
        #: What the source's display showed at the last command tick.
        self.shown: Shown | None = None
        self.timeline = CommandTimeline(cfg.robot, self.dt_s, cfg.channel.uplink.delay.build())
        # A ROS 2 robot echoes no cmd_seq: the uplink delay may be taken as the downlink's.
        self._uplink_from_downlink = op.interface == "ros2" and cfg.ros2.uplink_delay == "downlink"
        self._next_assume = MEDIAN_EVERY
        self._fused_n = 0
        people = cfg.remote.room.people
        self.people = [ScriptedPath(p.path_m, p.speed_mps, loop=p.loop) for p in people]
        self.link = LinkState(op.rate_hz, first_pose)
        self.recorder = Recorder(self.track_names, 1 << 15)
        #: Ground truth received: (stamp_ns, x, y, yaw, cmd_seq, sender, step),
        #: in arrival order (``sender``: the robot's session).
        self.truth: list[tuple[int, float, float, float, int, str, int]] = []
        self._truth_arrays = _TruthArrays()
        #: The commands sent (linear, angular), by seq.
        self.commands: list[tuple[float, float]] = []
        #: Landing poses drawn: (seq of the command, x, y).
        self.landings: list[tuple[int, float, float]] = []
        self.ticks = 0
        #: Ticks run later than a command period after they were due (a stall).
        self.late_ticks = 0
        #: Command ticks whose command was not sent (a newer one was due too).
        self.skipped_commands = 0
        #: Robot restarts seen (poses from a new session).
        self.restarts = 0
        #: The ticks from which the estimators followed a new session of the
        #: robot (they started again at its first pose: its estimate is that
        #: tick's), oldest first.
        self.followed_from: list[int] = []
        #: Poses of an older session than the one followed, not fused.
        self.stale_session_poses = 0
        self._seq = 0
        self._command_every = op.command_every
        self._late_ns = round(op.command_dt_s * 1e9)
        self._display_every = _every(op.rate_hz, op.display_rate_hz)
        self._view_every = _every(op.rate_hz, op.view_rate_hz)
        self._error_every = _every(op.rate_hz, op.view_error_rate_hz)
        self._settle_ticks = round(op.settle_s * op.rate_hz)
        self._done_at: int | None = None
        # A command asked for now that no tick has been run for yet.
        self._command_now = False
        # The estimate is of the pose at the time of the last tick run.
        self._state_ns = self.start_ns - self._dt_ns
        self._last_arrival_ns = first.arrived_ns
        self._age_s = 0.0
        self._commanding = False
        self._last_cmd = (0.0, 0.0)
        # Sessions of the robot seen, numbered: a pose's identity is (session, seq).
        self._sessions: LruDict[str, int] = LruDict(MAX_SESSIONS)
        self._sessions.put(first_pose.sender, 0)
        self._session_count = 1
        # The number of the session the estimators follow.
        self._followed = 0
        self._restarted_events: list[Event] = []

    # -- what the caller drives ------------------------------------------------------

    def start(self, now_ns: int) -> None:
        """Start the run's ticks at ``now_ns`` (ns): tick 0 is due then."""
        if self.ticks:
            raise RuntimeError("the loop has already run")
        self.start_ns = now_ns
        self._state_ns = now_ns - self._dt_ns

    def due_ns(self, tick: int) -> int:
        """When ``tick`` is due (ns, wall clock)."""
        return self.start_ns + tick * self._dt_ns

    def next_due_ns(self) -> int:
        """When the loop must next be woken even if nothing arrives (ns): the next
        tick that sends a command, draws a frame or asks for a view."""
        k = self.ticks
        due = [_next_multiple(k, self._command_every), _next_multiple(k, self._display_every)]
        if self._view_every:
            due.append(_next_multiple(k, self._view_every))
        return self.due_ns(min(due))

    def note_poses(self, arrivals: Sequence[Arrival]) -> None:
        """Poses that arrived while the run was set up, before its start: counted
        as received (for the loss, the newest pose and the feedback age), not
        fused (they are older than the estimators' start)."""
        self._arrived(arrivals)
        for a in arrivals:
            self._identity(a.pose)
            self.link.remember(a.pose)

    def advance(self, inputs: TickInput, now_ns: int) -> TickOutput:
        """Wake up at ``now_ns`` (ns): take what arrived, run every tick due by
        then (the commands, the predictions), fuse the poses at the newest tick,
        and return what to send and draw."""
        self._arrived(inputs.poses)
        for p in inputs.truth:
            self.truth.append((p.stamp_ns, p.x, p.y, p.yaw, p.cmd_seq, p.sender, p.step))
        events = self._presence(inputs.presence) + self._feedback(now_ns)
        events += self._restarted_events
        self._restarted_events = []
        last = (now_ns - self.start_ns) // self._dt_ns  # the newest tick due
        send_at = last - last % self._command_every  # the newest command tick due
        first = self.ticks
        self._command_now |= inputs.command_now
        prompt = self._command_now and first <= last and not first <= send_at <= last
        if self._command_now and first <= last:
            self._command_now = False
            send_at = last if prompt else send_at
        commands: list[CmdVel] = []
        drew = viewed = False
        # Two batches: up to the command tick due, then from it, so that its
        # command is chosen on the estimate of the tick before, as tick by tick.
        cut = send_at if first <= send_at <= last else last + 1
        for k0, k1 in ((first, cut), (cut, last + 1)):
            if k1 <= k0:
                continue
            commands += self._run_ticks(k0, k1, now_ns, send_at)
            drew |= _next_multiple(k0, self._display_every) < k1
            viewed |= bool(self._view_every) and _next_multiple(k0, self._view_every) < k1
        # The poses arrived are fused at the newest tick, whose estimate then
        # includes them (the ticks before it ran before they had arrived).
        if inputs.poses:
            self._fuse(inputs.poses)
            self.recorder.amend({n: e.x for n, e in self.estimators.items()})
        ran = self.ticks - first
        t_s = max(0, self.ticks - 1) * self.dt_s
        frame = self._frame(now_ns) if drew else None
        view = self._view_request(self.ticks - 1) if viewed else None
        finished = self._settled()
        return TickOutput(
            tuple(commands), t_s, ran, tuple(events), frame, self._image(inputs), view, finished,
            prompt,
        )  # fmt: skip

    def halt(self, now_ns: int) -> list[CmdVel]:
        """The zero commands that end the run, marked as its end (``end``: the
        robot then knows its watchdog's braking was meant)."""
        return [self._next_cmd(now_ns, 0.0, 0.0, end=True) for _ in range(HALT_COMMANDS)]

    def truth_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Truth stamps (ns), poses (k, 3) and applied ``cmd_seq`` (k,), in stamp order."""
        t = self.truth_record()
        return t.stamp_ns, t.pose, t.cmd_seq

    def truth_record(self) -> TruthRecord:
        """The truth received, in stamp order, with the robot's session of each sample.

        Built incrementally: only the rows received since the last call are
        converted, so that ``metrics.json``'s snapshots cost the loop the new
        rows, not the whole run's."""
        return self._truth_arrays.update(self.truth)

    # -- the parts of a wake-up -----------------------------------------------------

    def _run_ticks(self, k0: int, k1: int, now_ns: int, send_at: int) -> list[CmdVel]:
        """Run ticks ``k0`` to ``k1 - 1`` at ``now_ns``: their commands (the one of
        ``send_at`` sent), then every estimator's predictions in one batch."""
        sent = [c for k in range(k0, k1) if (c := self._command(k, now_ns, send=k == send_at))]
        us = np.array([self.timeline.applied(k) for k in range(k0, k1)])
        estimates = {n: e.predict_batch(us, self.dt_s) for n, e in self.estimators.items()}
        due = self.start_ns + np.arange(k0, k1, dtype=np.int64) * self._dt_ns
        self.late_ticks += int(np.count_nonzero(now_ns - due > self._late_ns))
        self._state_ns = int(due[-1])
        self.recorder.add(due, us, estimates)
        self.ticks = k1
        return sent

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

    def _command(self, tick: int, now_ns: int, *, send: bool) -> CmdVel | None:
        """The command of ``tick``: at a command tick (or one sent at once) the
        source's (zero while the robot is gone), sent if ``send``; the robot holds
        the last one sent."""
        timeline = self.timeline
        if tick % self._command_every and not send:
            timeline.sent(tick, -1, 0, self._last_cmd)
            return None
        source = self.source
        commanding = self._commanding = not self.link.robot_gone and not source.done
        if send and commanding and self.display_mode is not None:
            # A source that steers on a pose sees its display as it is now.
            self.shown = self._shown(tick)
        shown = self.shown
        if commanding:
            v, w = source.next(shown.pose, shown) if shown is not None else source.next(self.x0)
        else:
            v, w = 0.0, 0.0
        if not send:  # a newer command tick is due too: this one is stale
            self.skipped_commands += 1
            timeline.sent(tick, -1, 0, self._last_cmd)
            return None
        cmd = self._next_cmd(now_ns, v, w)
        self._last_cmd = (v, w)
        self.commands.append((v, w))
        timeline.sent(tick, cmd.seq, cmd.stamp_ns, (v, w))
        return cmd

    def _shown(self, tick: int) -> Shown:
        """What the source's display shows in ``tick``, before its command
        (:mod:`operator_site.shown`)."""
        d = self.display_mode
        assert d is not None
        est = self.estimators[d.estimator]
        x = est.x
        pose = self.timeline.landing(x) if d.landing else x
        half = 0.5 * self.cfg.robot.base_length_m
        uncertainty = covariance_uncertainty_m(est.P, half)
        if d.of_the_past:
            # The robot has moved since the pose was taken: by the commands it
            # applied since then, and it will by those still in flight.
            rec = self.recorder
            i0 = max(0, round((self.link.newest_stamp - self.start_ns) / self._dt_ns))
            uncertainty += unseen_motion_m(rec.applied[i0 : rec.n], self.dt_s, half)
            ahead = self.timeline.landing(x)
            uncertainty += float(np.hypot(*(ahead[:2] - x[:2])))
            uncertainty += half * abs(math.remainder(float(ahead[2] - x[2]), math.tau))
        return Shown(pose, tick * self.dt_s, self._age_s, uncertainty)

    def _next_cmd(self, now_ns: int, linear: float, angular: float, end: bool = False) -> CmdVel:
        cmd = CmdVel(self._seq, now_ns, linear, angular, self.sender, end)
        self._seq += 1
        return cmd

    def _fuse(self, arrivals: Sequence[Arrival]) -> None:
        """Fuse the poses arrived, with their lags at the time of the current
        estimate: in runs of one session each, the estimators started again at
        the first pose of a newer session than they follow."""
        if not arrivals:
            return
        poses = [a.pose for a in arrivals]
        state_ns, rate = self._state_ns, self.cfg.operator.rate_hz
        zs = np.array([(p.x, p.y, p.yaw) for p in poses])
        lags = [max(0, round((state_ns - p.stamp_ns) * 1e-9 * rate)) for p in poses]
        seqs = [self._identity(p) for p in poses]
        sessions = [s >> SEQ_BITS for s in seqs]
        fresh = [True] * len(poses)
        i = 0
        while i < len(poses):
            session = sessions[i]
            j = i + 1
            while j < len(poses) and sessions[j] == session:
                j += 1
            if session > self._followed:
                self._follow(session, zs[i], lags[i])
            if session == self._followed:
                for est in self.estimators.values():
                    est.update_batch(zs[i:j], lags[i:j], seqs[i:j])
            else:
                self.stale_session_poses += j - i
                fresh[i:j] = [False] * (j - i)
            i = j
        link = self.link
        for a, ok in zip(arrivals, fresh, strict=True):
            p = a.pose
            d = (a.arrived_ns - p.stamp_ns) * 1e-9  # the realised downlink delay
            link.downlink_s.append(d)
            link.lag_sum += d
            link.lag_n += 1
            up = self.timeline.echo(p.cmd_seq, p.stamp_ns)
            if up is not None:
                link.uplink_s.append(up)
            if ok:  # an old session's seq would count in the new one's loss
                link.remember(p)
        self._fused_n += len(arrivals)
        if self._uplink_from_downlink and self._fused_n >= self._next_assume:
            self._next_assume = self._fused_n + MEDIAN_EVERY
            self.timeline.assume(float(np.median(link.downlink_s)))

    def _follow(self, session: int, z: np.ndarray, lag: int) -> None:
        """Start the estimators again at ``z`` (3,), the first pose of
        ``session``, a newer session of the robot than they followed, taken
        ``lag`` ticks ago: there then (as at the run's start, they take it that
        the robot sat there before), and moved on since by the commands applied
        in those ticks (a robot may be restarted while it moves)."""
        fresh = make_estimators(
            self.cfg.estimator, z, self.dt_s, self._delay_cdf, self.track_names,
            jitter_s=LOOP_JITTER_S,
        )  # fmt: skip
        rec = self.recorder
        since = rec.applied[max(0, rec.n - lag) : rec.n]
        for name, est in fresh.items():
            if len(since):
                est.predict_batch(since, self.dt_s)
            est.stats = self.estimators[name].stats  # the run's counts go on
            self.estimators[name] = est
        self.asekf = self.estimators.get("asekf")
        self.ctl = self.asekf if self.asekf is not None else next(iter(self.estimators.values()))
        self._followed = session
        self.followed_from.append(max(0, self.ticks - 1))
        log.info("the estimators start again at the new session's first pose")

    def _identity(self, p: Pose) -> int:
        """A pose's identity for the estimators' duplicate check: its session's
        number and its ``seq`` in one integer. A new session is a restarted
        robot: counted, told on the display, its loss counted afresh."""
        number = self._sessions.get(p.sender)
        if number is None:
            number = self._session_count
            self._sessions.put(p.sender, number)
            self._session_count += 1
            self.restarts += 1
            self.link.restart(p)
            log.warning("the robot restarted (a new session, %s): its poses are fused", p.sender)
            self._restarted_events.append(Event(f"robot restarted (session {p.sender})"))
        return (number << SEQ_BITS) | (p.seq & ((1 << SEQ_BITS) - 1))

    def _latest_truth(self) -> np.ndarray | None:
        """The newest truth pose (3,) received, if any."""
        return np.array(self.truth[-1][1:4]) if self.truth else None

    def _at_latest_truth(self, name: str) -> np.ndarray:
        """Estimator ``name``'s estimate (3,) for the time of the newest truth
        received (the truth comes in batches, up to a batch old): the one it
        recorded at that tick, else (the truth is of no tick run) its current one."""
        rec = self.recorder
        i = round((self.truth[-1][0] - self.start_ns) / self._dt_ns) if self.truth else -1
        if 0 <= i < rec.n:
            return np.array(rec.tracks[name][i])
        return np.array(self.estimators[name].x)

    def _frame(self, now_ns: int) -> DisplayFrame:
        """The display frame of this tick."""
        link, asekf = self.link, self.asekf
        poses = {n: np.array(e.x) for n, e in self.estimators.items()}
        poses.setdefault("measured", link.newest_pose)  # drawn even when not compared
        scalars: list[tuple[str, float]] = []
        truth = self._latest_truth()
        if truth is not None:
            poses["truth"] = truth
            for n in self.track_names:  # each estimate against the truth of its time
                e = float(np.hypot(*(self._at_latest_truth(n)[:2] - truth[:2]))) * 1e3
                scalars.append((f"errors/{n}", e))
        if asekf is not None:
            # Where the next command lands (sent at the next command tick; the
            # robot holds the last one until then).
            ahead = _next_multiple(self.ticks, self._command_every) - (self.ticks - 1)
            landing = self.timeline.landing(asekf.x, ahead)
            poses["landing"] = landing
            self.landings.append((self._seq, float(landing[0]), float(landing[1])))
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
        status = self._link_status()
        return DisplayFrame(
            poses, cov, people_xy, tuple(scalars), self._status_text(status), status
        )

    def _link_status(self) -> LinkStatus:
        """The link's state now, for the status panel."""
        link, age_s = self.link, self._age_s
        lost = link.feedback_lost or age_s > self.cfg.operator.feedback_timeout_s
        return LinkStatus(link.alive and not link.robot_gone, lost, age_s)

    def _status_text(self, status: LinkStatus) -> str:
        """The link status panel (markdown)."""
        age_s = status.feedback_age_s
        if status.alive:
            robot = "**robot: alive**"
        else:
            robot = "**ROBOT GONE: commands stopped**"
        if status.feedback_lost:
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

    def _view_request(self, tick: int) -> ViewRequest | None:
        """The view to render at ``tick`` (a view tick was run); the view error's
        views with it at the view error rate, when the truth is known."""
        every, asekf = self._view_every, self.asekf
        if asekf is None:
            return None
        truth = self._latest_truth() if self._error_every else None
        if truth is None or tick % self._error_every >= every:
            return ViewRequest(tick, np.array(asekf.x), None, None)
        # The view error's three views are of one instant, the newest truth's:
        # the AS-EKF's estimate for it, and the newest delayed pose then.
        delayed = np.array(self.link.newest_pose)
        return ViewRequest(tick, self._at_latest_truth("asekf"), truth, delayed)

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
    "LinkStatus",
    "OperatorLoop",
    "Recorder",
    "TickInput",
    "TickOutput",
    "ViewRequest",
]
