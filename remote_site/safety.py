"""What the motors are allowed to do: the command gate between the network and the robot.

Decisions made here:

* Only the newest valid command is kept: a velocity command supersedes every
  earlier one, so there is no queue to drain after a network stall.
* Sequence numbers are kept per sender: a command whose ``seq`` is not above
  the last one applied from the same sender (a duplicate, or overtaken on a
  reordering link) is dropped and counted. A restarted operator is a new sender
  and is accepted at once. A ``seq`` more than :data:`MAX_REORDER` below the
  last one cannot be a reordered message (no link holds a command back that
  long): it is a restart under the same id, or the last one was forged, so it
  is accepted and becomes the new reference. A forged huge ``seq`` therefore
  cannot block the real sender's commands.
* Stale commands: a command whose ``stamp_ns`` is older than
  ``max_command_age_s`` (clocks synchronised; 0 turns the check off) is dropped
  and counted: driving on a command that old is driving blind. So is one stamped
  more than that *ahead* of the robot's clock: no synchronised clock is that far
  ahead, and a stamp from the future would otherwise pass every later check (it
  would even outlive an e-stop, being "newer" than the CLEAR that ends it).
* Emergency stop (:class:`EStopLatch`): ``engage`` latches a stop that only an
  explicit ``clear`` releases; while latched the target is zero whatever
  arrives. A network that delays, reorders, duplicates or replays must never
  release it, so:

  - An ENGAGE is always applied, whatever its age, order or sender: stopping
    is always safe, and a stop that arrives late or out of order is still a
    stop somebody asked for. (The price: an old ENGAGE overtaken by a newer
    CLEAR latches the robot again, and the operator clears once more.)
  - A CLEAR is applied only if it is fresh (stamped no more than
    ``max_command_age_s`` before its arrival, nor that much after it: a clock
    that far ahead is no clock to trust) and newer, by ``seq``, than the last
    e-stop message applied from its sender. A replayed or overtaken CLEAR
    fails one of the two.
  - ENGAGE dominates: a CLEAR releases the latch only if it is newer than every
    ENGAGE that holds it: by ``seq`` for its own sender's, by ``stamp_ns`` for
    other senders' (clocks synchronised). It drops the holders it is newer
    than; the robot stays latched while any remain.
  - Whatever cannot be decided keeps the robot latched: a CLEAR with no wall
    clock to check it against, a stamp out of range, an order in doubt.
  - The latch survives a restart of the robot's process
    (:mod:`remote_site.state`). A robot that starts latched (it was, or its last
    run did not end cleanly) is held as if by an ENGAGE of no sender stamped at
    its start (``hold_since``): only a CLEAR stamped after the start releases
    it, so no CLEAR sent before the restart, replayed or delayed, can.
  - A clear does not resume motion by itself: commands stamped before the CLEAR
    that released the latch were sent while it held, and are dropped.
* Per-sender state is bounded (:data:`MAX_SENDERS` ids, least recently used
  forgotten first), so a peer that invents sender ids cannot grow the robot's
  memory. Forgetting a command sender only means its next command is taken as
  a new sender's. E-stop holders are never forgotten: past the bound, the
  evicted holders' newest stamp is kept, and a CLEAR must be newer than it too.
* Watchdog: no valid command for ``watchdog_timeout_s`` -> the target becomes
  zero and the robot brakes at its acceleration limits (the Beam driver and
  twist_mux do the same with their command timeouts). A robot held still by the
  e-stop is not the watchdog's: when the latch clears, the wait for the next
  command is not counted as a trip.
* Limits: speed and acceleration are clamped to the robot's driver limits
  whatever is asked.
* Absurd commands (|linear| > 100 m/s or |angular| > 100 rad/s) are refused,
  never clamped: they are a bug or an attack, not a wish to go fast.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from estimator.motion import ABSURD_ANGULAR_RADPS, ABSURD_LINEAR_MPS
from tp_common.bounded import LruDict
from tp_common.config import RobotConfig
from tp_common.model.drive import DriveLimiter
from tp_common.ratelimit import LogThrottle
from tp_common.wire import BadMessages, CmdVel, EStop

log = logging.getLogger("tp-remote")

#: A seq this far below the last one from a sender is a restart, not a reorder.
MAX_REORDER = 10_000
#: Most sender ids whose state (command seq, e-stop seq, e-stop holders) is kept.
MAX_SENDERS = 64


@dataclass(frozen=True)
class MotorCommand:
    """What the wheels get this step: body speeds (m/s, rad/s) and the ``seq`` of
    the command they come from (-1 before the first)."""

    linear_mps: float
    angular_radps: float
    cmd_seq: int


@dataclass
class _Engage:
    """The newest ENGAGE of one sender that holds the latch."""

    seq: int
    stamp_ns: int


class EStopLatch:
    """The emergency-stop latch and the rules that set and release it (module
    docstring). Not thread-safe: the gate holds its lock around every call.

    Parameters
    ----------
    max_age_ns : how old (and how far ahead) a CLEAR's stamp may be (ns); 0 turns
        the freshness check off (unsynchronised clocks), leaving the ordering.
    """

    def __init__(self, max_age_ns: int) -> None:
        self._max_age_ns = max_age_ns
        self._last_seq: LruDict[str, int] = LruDict(MAX_SENDERS)
        self._holders: LruDict[str, _Engage] = LruDict(MAX_SENDERS)
        #: A CLEAR must be stamped after this to release the latch (ns), or None:
        #: the newest stamp of the holders evicted to bound the memory, or the
        #: start of a robot that came up latched (``hold_since``).
        self._floor_stamp_ns: int | None = None
        #: Whether the stop is latched.
        self.latched = False
        #: Times the latch went from released to latched.
        self.engagements = 0
        #: Stamp of the CLEAR that last released the latch (ns); -1 before one.
        self.released_stamp_ns = -1

    def offer(self, e: EStop, wall_ns: int | None) -> str | None:
        """Apply an e-stop message received at wall clock ``wall_ns`` (ns, None if
        unknown); None if applied in full, else why it was refused or why the
        latch still holds."""
        if e.engage:
            self._engage(e)
            return None
        return self._clear(e, wall_ns)

    def hold_since(self, stamp_ns: int) -> None:
        """Latch as if by an ENGAGE of no sender stamped ``stamp_ns`` (ns): a robot
        that starts latched is released only by a CLEAR stamped after its start."""
        self._raise_floor(stamp_ns)
        if not self.latched:
            self.engagements += 1
        self.latched = True

    def _raise_floor(self, stamp_ns: int) -> None:
        prior = self._floor_stamp_ns
        self._floor_stamp_ns = stamp_ns if prior is None else max(prior, stamp_ns)

    @property
    def senders_tracked(self) -> int:
        """Sender ids kept: last e-stop seq and latch holders."""
        return len(self._last_seq) + len(self._holders)

    def _engage(self, e: EStop) -> None:
        last = self._last_seq.get(e.sender)
        self._last_seq.put(e.sender, e.seq if last is None else max(last, e.seq))
        held = self._holders.get(e.sender)
        if held is None:
            held = _Engage(e.seq, e.stamp_ns)
        else:
            held = _Engage(max(held.seq, e.seq), max(held.stamp_ns, e.stamp_ns))
        evicted = self._holders.put(e.sender, held)
        if evicted is not None:
            self._raise_floor(evicted[1].stamp_ns)
        if not self.latched:
            self.engagements += 1
        self.latched = True

    def _clear(self, e: EStop, wall_ns: int | None) -> str | None:
        if self._max_age_ns > 0:
            if wall_ns is None:
                return "clear without a clock to check it"
            if wall_ns - e.stamp_ns > self._max_age_ns:
                return "stale clear"
            if e.stamp_ns - wall_ns > self._max_age_ns:
                return "clear stamped in the future"
        last = self._last_seq.get(e.sender)
        if last is not None and e.seq <= last:
            return "clear out of order"
        self._last_seq.put(e.sender, e.seq)
        for sender, held in self._holders.items():
            newer = e.seq > held.seq if sender == e.sender else e.stamp_ns > held.stamp_ns
            if newer:
                self._holders.pop(sender)
        floor = self._floor_stamp_ns
        if floor is not None and e.stamp_ns > floor:
            self._floor_stamp_ns = floor = None
        if len(self._holders) or floor is not None:
            return "clear older than an engage"
        if self.latched:
            self.latched = False
            self.released_stamp_ns = e.stamp_ns
        return None


class CommandGate:
    """Turns received commands into safe motor commands, one step at a time.

    ``offer`` is called from Zenoh's threads, ``output`` from the control loop.

    Parameters
    ----------
    robot : limits of the robot.
    watchdog_timeout_s : brake when no valid command arrived for this long (s).
    bad : where refused commands are counted.
    max_command_age_s : how old, or how far ahead of the robot's clock, a
        command's stamp may be (s); 0 turns the check off.
    on_latch : called with the latch's state whenever it changes (it saves the
        latch across restarts, :mod:`remote_site.state`); calls are serialised,
        and each passes the latch as it is when it runs, so the last one saved
        is the latch's present state.
    """

    def __init__(
        self,
        robot: RobotConfig,
        watchdog_timeout_s: float,
        bad: BadMessages,
        max_command_age_s: float = 0.0,
        on_latch: Callable[[bool], None] | None = None,
    ) -> None:
        self._timeout_s = watchdog_timeout_s
        self._max_age_ns = int(max_command_age_s * 1e9)
        self._latch = EStopLatch(self._max_age_ns)
        self._log = LogThrottle(log)
        self._bad = bad
        self._lock = threading.Lock()
        self._on_latch = on_latch
        self._save_lock = threading.Lock()
        self._target: CmdVel | None = None
        self._last_rx_s = -math.inf
        # Forgetting a sender only makes its next command count as a new sender's.
        self._last_seq: LruDict[str, int] = LruDict(MAX_SENDERS)
        self._limiter = DriveLimiter(robot)
        self._applied_seq = -1
        #: Times the watchdog braked a robot whose commands stopped unannounced.
        self.watchdog_trips = 0
        #: Times it braked after the operator ended its session (``CmdVel.end``).
        self.sessions_ended = 0
        self._tripped = True  # nothing received yet: stay still

    def offer(self, cmd: CmdVel, now_s: float, wall_ns: int | None = None) -> bool:
        """Offer a decoded command received at monotonic ``now_s`` (and wall clock
        ``wall_ns``, for the age check); whether it was kept."""
        if abs(cmd.linear) > ABSURD_LINEAR_MPS or abs(cmd.angular) > ABSURD_ANGULAR_RADPS:
            self._bad.drop("cmd_vel", "absurd speed")
            return False
        if self._max_age_ns > 0 and wall_ns is not None:
            if wall_ns - cmd.stamp_ns > self._max_age_ns:
                self._bad.drop("cmd_vel", "stale")
                return False
            if cmd.stamp_ns - wall_ns > self._max_age_ns:
                self._bad.drop("cmd_vel", "stamped in the future")
                return False
        with self._lock:
            last = self._last_seq.get(cmd.sender)
            if last is not None and last - MAX_REORDER <= cmd.seq <= last:
                refused = "out of order"
            elif cmd.stamp_ns < self._latch.released_stamp_ns:
                refused = "sent while e-stopped"
            else:
                refused = ""
                self._last_seq.put(cmd.sender, cmd.seq)
                self._target = cmd
                self._last_rx_s = now_s
        if refused:
            self._bad.drop("cmd_vel", refused)
            return False
        return True

    def estop(self, req: EStop, wall_ns: int | None = None) -> bool:
        """Offer a decoded e-stop message received at wall clock ``wall_ns`` (ns);
        whether it was applied in full (a refused CLEAR is counted, and the
        robot stays latched)."""
        with self._lock:
            was = self._latch.latched
            refused = self._latch.offer(req, wall_ns)
            now = self._latch.latched
            if was and not now:
                # Commands sent while latched must not resume motion by themselves.
                self._target = None
        # Throttled: a peer toggling the latch must not flood the robot's log.
        if now and not was:
            self._log.log(
                logging.WARNING, "engaged", time.monotonic(),
                "emergency stop engaged by %r: braking, latched until cleared", req.sender,
            )  # fmt: skip
        elif was and not now:
            self._log.log(
                logging.INFO,
                "cleared",
                time.monotonic(),
                "emergency stop cleared by %r",
                req.sender,
            )
        if now != was:
            self._save_latch()
        if refused:
            self._bad.drop("estop", refused)
            return False
        return True

    def hold_since(self, stamp_ns: int) -> None:
        """Start latched: only a CLEAR stamped after ``stamp_ns`` (ns) releases
        the robot (:meth:`EStopLatch.hold_since`)."""
        with self._lock:
            self._latch.hold_since(stamp_ns)
        self._save_latch()

    def _save_latch(self) -> None:
        if self._on_latch is None:
            return
        # Serialised, and each call saves the latch as it is now: two changes
        # racing on two threads cannot leave the older one on disk.
        with self._save_lock:
            with self._lock:
                latched = self._latch.latched
            self._on_latch(latched)

    @property
    def estopped(self) -> bool:
        """Whether the emergency stop is latched."""
        return self._latch.latched

    @property
    def estop_engagements(self) -> int:
        """Times the emergency stop went from released to latched."""
        return self._latch.engagements

    @property
    def senders_tracked(self) -> int:
        """Sender ids whose state the gate keeps (bounded by ``MAX_SENDERS`` per kind)."""
        with self._lock:
            return len(self._last_seq) + self._latch.senders_tracked

    def output(self, now_s: float, dt_s: float) -> MotorCommand:
        """The motor command for the step starting at monotonic ``now_s``."""
        with self._lock:
            target = self._target
            fresh = now_s - self._last_rx_s <= self._timeout_s
            estop = self._latch.latched
        if estop:
            # Held still by the e-stop, not by the watchdog: after the CLEAR the
            # wait for the next command is no trip.
            self._tripped = True
            want_v = want_w = 0.0
        elif fresh and target is not None:
            if self._tripped:
                log.info("commands received: driving")
            self._tripped = False
            want_v, want_w = target.linear, target.angular
            self._applied_seq = target.seq
        else:
            if not self._tripped:
                # The same braking either way; only the account differs. A
                # session ends with zero commands marked so: a moving command
                # marked as an end is not believed.
                if target is not None and target.end and not (target.linear or target.angular):
                    self.sessions_ended += 1
                    log.info("the operator %r ended its session: stopped", target.sender)
                else:
                    self.watchdog_trips += 1
                    log.warning("watchdog: no valid command for %.3f s: braking", self._timeout_s)
            self._tripped = True
            want_v = want_w = 0.0
        v, w = self._limiter.step(want_v, want_w, dt_s)
        return MotorCommand(v, w, self._applied_seq)

    @property
    def stopped_by_watchdog(self) -> bool:
        """Whether the target is held at zero for want of a command: by the
        watchdog, or by the e-stop until a command follows its CLEAR."""
        return self._tripped
