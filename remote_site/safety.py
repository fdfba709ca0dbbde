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
  and counted: driving on a command that old is driving blind.
* Emergency stop: ``engage`` latches a stop that only an explicit ``clear``
  releases; while latched the target is zero whatever arrives.
* Watchdog: no valid command for ``watchdog_timeout_s`` -> the target becomes
  zero and the robot brakes at its acceleration limits (the Beam driver and
  twist_mux do the same with their command timeouts).
* Limits: speed and acceleration are clamped to the robot's driver limits
  whatever is asked.
* Absurd commands (|linear| > 100 m/s or |angular| > 100 rad/s) are refused,
  never clamped: they are a bug or an attack, not a wish to go fast.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass

from tp_common.config import RobotConfig
from tp_common.wire import BadMessages, CmdVel

log = logging.getLogger("tp-remote")

#: A seq this far below the last one from a sender is a restart, not a reorder.
MAX_REORDER = 10_000
#: Larger speeds than these are refused as absurd (m/s, rad/s).
ABSURD_LINEAR_MPS = 100.0
ABSURD_ANGULAR_RADPS = 100.0


@dataclass(frozen=True)
class MotorCommand:
    """What the wheels get this step: body speeds (m/s, rad/s) and the ``seq`` of
    the command they come from (-1 before the first)."""

    linear_mps: float
    angular_radps: float
    cmd_seq: int


def _toward(current: float, target: float, max_delta: float) -> float:
    return current + max(-max_delta, min(max_delta, target - current))


class DriveLimiter:
    """The robot driver's speed and acceleration limits, one step at a time.

    The one model of what the wheels do with a target speed: the command gate
    drives the robot through it, and the operator predicts with it what the
    robot applies.

    Parameters
    ----------
    robot : limits of the robot.
    """

    def __init__(self, robot: RobotConfig) -> None:
        self._robot = robot
        self.linear = 0.0
        self.angular = 0.0

    def step(self, target_linear: float, target_angular: float, dt_s: float) -> tuple[float, float]:
        """Body speeds (m/s, rad/s) of the step of ``dt_s`` (s) toward the target speeds."""
        r = self._robot
        v = max(-r.max_linear_mps, min(r.max_linear_mps, target_linear))
        w = max(-r.max_angular_radps, min(r.max_angular_radps, target_angular))
        self.linear = _toward(self.linear, v, r.max_linear_accel_mps2 * dt_s)
        self.angular = _toward(self.angular, w, r.max_angular_accel_radps2 * dt_s)
        return self.linear, self.angular


class CommandGate:
    """Turns received commands into safe motor commands, one step at a time.

    ``offer`` is called from Zenoh's threads, ``output`` from the control loop.

    Parameters
    ----------
    robot : limits of the robot.
    watchdog_timeout_s : brake when no valid command arrived for this long (s).
    bad : where refused commands are counted.
    """

    def __init__(
        self,
        robot: RobotConfig,
        watchdog_timeout_s: float,
        bad: BadMessages,
        max_command_age_s: float = 0.0,
    ) -> None:
        self._timeout_s = watchdog_timeout_s
        self._max_age_ns = int(max_command_age_s * 1e9)
        self._estop = False
        self.estop_engagements = 0
        self._bad = bad
        self._lock = threading.Lock()
        self._target: CmdVel | None = None
        self._last_rx_s = -math.inf
        self._last_seq: dict[str, int] = {}
        self._limiter = DriveLimiter(robot)
        self._applied_seq = -1
        self.watchdog_trips = 0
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
        with self._lock:
            last = self._last_seq.get(cmd.sender)
            if last is not None and last - MAX_REORDER <= cmd.seq <= last:
                stale = True
            else:
                stale = False
                self._last_seq[cmd.sender] = cmd.seq
                self._target = cmd
                self._last_rx_s = now_s
        if stale:
            self._bad.drop("cmd_vel", "out of order")
            return False
        return True

    def estop(self, engage: bool) -> None:
        """Engage (latch) or clear the emergency stop."""
        with self._lock:
            if engage and not self._estop:
                self.estop_engagements += 1
                log.warning("emergency stop engaged: braking, latched until cleared")
            elif not engage and self._estop:
                log.info("emergency stop cleared")
                # Commands sent while latched must not resume motion by themselves.
                self._target = None
            self._estop = engage

    @property
    def estopped(self) -> bool:
        """Whether the emergency stop is latched."""
        return self._estop

    def output(self, now_s: float, dt_s: float) -> MotorCommand:
        """The motor command for the step starting at monotonic ``now_s``."""
        with self._lock:
            target = self._target
            fresh = now_s - self._last_rx_s <= self._timeout_s
            estop = self._estop
        if estop:
            want_v = want_w = 0.0
        elif fresh and target is not None:
            if self._tripped:
                log.info("commands received: driving")
            self._tripped = False
            want_v, want_w = target.linear, target.angular
            self._applied_seq = target.seq
        else:
            if not self._tripped:
                self.watchdog_trips += 1
                log.warning("watchdog: no valid command for %.3f s: braking", self._timeout_s)
            self._tripped = True
            want_v = want_w = 0.0
        v, w = self._limiter.step(want_v, want_w, dt_s)
        return MotorCommand(v, w, self._applied_seq)

    @property
    def stopped_by_watchdog(self) -> bool:
        """Whether the watchdog currently holds the target at zero."""
        return self._tripped
