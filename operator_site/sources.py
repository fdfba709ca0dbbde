"""Command sources behind one interface: what the operator sends, tick by tick.

* :class:`PathSource`: a planned command sequence, the paper's raster scan
  (:func:`operator_site.paths.raster_path`);
* :class:`WaypointSource`: waypoints from a CSV file, followed closed-loop on
  the estimate (the pose where the command sent now will take effect);
* :class:`KeyboardSource`: teleoperation in a terminal with the keys of ROS's
  ``teleop_twist_keyboard`` (works over SSH: it reads the terminal, not a
  window system);
* :class:`WebSource`: teleoperation from the browser console
  (:mod:`operator_site.web`): the keys, stick or gamepad the page holds;
* :class:`PursuitDriver` and :class:`MoveAndWaitDriver`: operator models, a
  repeatable human driving a task (``[operator.task]``) on the pose a display
  shows (:mod:`operator_site.shown`).

A source that steers on a pose names the display mode it steers on
(``display``; None: it steers on nothing); the loop hands it what that display
shows (:class:`~operator_site.shown.Shown`) with each request. :data:`SOURCES`
builds the source ``[operator] source`` names.

:class:`EStopHold` wraps any of them for the console's e-stop: while it is
engaged the source is not asked (a path pauses where it was) and the command
is zero.

A source is asked for a command only while the robot is there to obey it: when
the robot is gone the operator sends zeros and does not ask, so a scripted path
pauses where it was instead of running on without the robot.
"""

from __future__ import annotations

import logging
import math
import os
import select
import sys
import termios
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TextIO

import numpy as np

from estimator import motion
from operator_site.paths import PlannedPath, raster_path
from operator_site.shown import Shown
from tp_common.config import ConfigError, OperatorConfig, RobotConfig
from tp_common.task import read_task
from tp_common.trajectory import read_waypoints

log = logging.getLogger("tp-operator")


class CommandSource(Protocol):
    """Yields the velocity command of each tick the robot is there for."""

    #: Short name for logs and metrics.
    name: str
    #: The display mode it steers on (:data:`operator_site.shown.DISPLAYS`);
    #: None: it steers on no pose.
    display_mode: str | None

    def next(self, pose: np.ndarray, shown: Shown | None = None) -> tuple[float, float]:
        """The command (linear m/s, angular rad/s) of the next tick; ``pose`` (3,)
        is the pose of the source's display (``shown.pose``), ``shown`` what
        that display shows (None for a source that steers on nothing)."""
        ...

    @property
    def done(self) -> bool:
        """Whether the source has nothing more to send."""
        ...

    def close(self) -> None:
        """Release what the source holds (a terminal's mode)."""
        ...


class PathSource:
    """A planned path, one command per tick; pausing does not skip any of it."""

    display_mode: str | None = None

    def __init__(self, path: PlannedPath, name: str = "raster") -> None:
        self.name = name
        self._path = path
        self._i = 0

    def next(self, pose: np.ndarray, shown: Shown | None = None) -> tuple[float, float]:
        u = self._path.command(self._i)
        self._i += 1
        return u

    @property
    def done(self) -> bool:
        return self._path.done(self._i)

    def close(self) -> None:
        pass


class WaypointSource:
    """Drives through waypoints in order: turn toward the next one, go forward
    as the heading allows, slow down into the last one.

    Parameters
    ----------
    waypoints : (k, 2) points (m).
    linear_mps, angular_radps : speed limits of the path.
    tolerance_m : a waypoint this close is reached.
    heading_gain_per_s : turn rate per radian of heading error.
    accel_mps2 : the deceleration planned into the last waypoint.
    """

    name = "waypoints"
    #: It steers on the pose where the command sent now takes effect.
    display_mode: str | None = "landing"

    def __init__(
        self,
        waypoints: np.ndarray,
        linear_mps: float,
        angular_radps: float,
        tolerance_m: float,
        heading_gain_per_s: float,
        accel_mps2: float,
    ) -> None:
        self.waypoints = np.asarray(waypoints, dtype=float)
        self._v = linear_mps
        self._w = angular_radps
        self._tol = tolerance_m
        self._k = heading_gain_per_s
        self._a = accel_mps2
        self.index = 0

    def next(self, pose: np.ndarray, shown: Shown | None = None) -> tuple[float, float]:
        while self.index < len(self.waypoints):
            dx, dy = self.waypoints[self.index] - pose[:2]
            dist = math.hypot(dx, dy)
            if dist > self._tol:
                break
            log.info("waypoint %d of %d reached", self.index + 1, len(self.waypoints))
            self.index += 1
        else:
            return 0.0, 0.0
        err = motion.wrap_angle(math.atan2(dy, dx) - float(pose[2]))
        w = max(-self._w, min(self._w, self._k * err))
        v = self._v * max(0.0, math.cos(err)) ** 2 if abs(err) < math.pi / 2 else 0.0
        if self.index == len(self.waypoints) - 1:
            v = min(v, math.sqrt(2.0 * self._a * max(0.0, dist - 0.5 * self._tol)))
        return v, w

    @property
    def done(self) -> bool:
        return self.index >= len(self.waypoints)

    def close(self) -> None:
        pass


#: Motion keys of teleop_twist_keyboard: (linear, angular) directions.
MOVE_KEYS: dict[str, tuple[int, int]] = {
    "i": (1, 0),
    "o": (1, -1),
    "j": (0, 1),
    "l": (0, -1),
    "u": (1, 1),
    ",": (-1, 0),
    ".": (-1, 1),
    "m": (-1, -1),
}
#: Speed keys: factors of (linear, angular) speed.
SPEED_KEYS: dict[str, tuple[float, float]] = {
    "q": (1.1, 1.1),
    "z": (0.9, 0.9),
    "w": (1.1, 1.0),
    "x": (0.9, 1.0),
    "e": (1.0, 1.1),
    "c": (1.0, 0.9),
}
KEY_HELP = """\
Driving the robot from the keyboard (teleop_twist_keyboard keys):
   u    i    o
   j    k    l
   m    ,    .
i/, forward/back, j/l turn, u/o/m/. both; k or space (any other key) stops.
q/z: all speeds +/-10 %, w/x: linear only, e/c: angular only. Ctrl-C ends the run.
"""


class KeyboardSource:
    """Teleoperation from a terminal: keys of ``teleop_twist_keyboard``.

    A reader thread takes single key presses from the terminal (cbreak mode: no
    echo, no line buffering, Ctrl-C still interrupts); the control loop asks
    for the current command each tick. A key other than a motion or speed key
    stops the robot. With ``key_timeout_s`` > 0 a motion key holds only that
    long (keep it pressed: the terminal repeats it).

    Parameters
    ----------
    linear_mps, angular_radps : speeds of the motion keys at start.
    max_linear_mps, max_angular_radps : the robot's limits, which the speed
        keys do not go beyond.
    key_timeout_s : how long a motion key holds (0: until the next key).
    terminal : the terminal to read (default: standard input, else ``/dev/tty``).

    Raises
    ------
    ConfigError
        When there is no terminal to read.
    """

    name = "keyboard"
    display_mode: str | None = None

    def __init__(
        self,
        linear_mps: float,
        angular_radps: float,
        max_linear_mps: float,
        max_angular_radps: float,
        key_timeout_s: float = 0.0,
        terminal: TextIO | None = None,
    ) -> None:
        self._tty = terminal if terminal is not None else _open_terminal()
        self._fd = self._tty.fileno()
        self._saved = termios.tcgetattr(self._fd)
        tty.setcbreak(self._fd)
        self.linear_mps = min(linear_mps, max_linear_mps)
        self.angular_radps = min(angular_radps, max_angular_radps)
        self._max = (max_linear_mps, max_angular_radps)
        self._timeout = key_timeout_s
        self._lock = threading.Lock()
        self._dir = (0, 0)
        self._pressed_at = -math.inf
        self.keys = 0
        self._closing = threading.Event()
        self._out = sys.stderr
        self._out.write(KEY_HELP)
        self._status()
        self._thread = threading.Thread(target=self._read, name="keyboard", daemon=True)
        self._thread.start()

    def _status(self) -> None:
        v, w = self._dir
        self._out.write(
            f"\rspeeds: linear {self.linear_mps:.2f} m/s, angular {self.angular_radps:.2f} rad/s"
            f"  command: ({v * self.linear_mps:+.2f} m/s, {w * self.angular_radps:+.2f} rad/s)  "
        )
        self._out.flush()

    def press(self, key: str) -> None:
        """Act on one key press."""
        with self._lock:
            self.keys += 1
            if key in MOVE_KEYS:
                self._dir = MOVE_KEYS[key]
                self._pressed_at = time.monotonic()
            elif key in SPEED_KEYS:
                fv, fw = SPEED_KEYS[key]
                self.linear_mps = min(self._max[0], self.linear_mps * fv)
                self.angular_radps = min(self._max[1], self.angular_radps * fw)
            else:
                self._dir = (0, 0)
        self._status()

    def _read(self) -> None:
        while not self._closing.is_set():
            ready, _, _ = select.select([self._fd], [], [], 0.1)
            if not ready:
                continue
            try:
                data = os.read(self._fd, 64)
            except OSError:
                return
            if not data:
                return
            for ch in data.decode(errors="replace"):
                self.press(ch)

    def next(self, pose: np.ndarray, shown: Shown | None = None) -> tuple[float, float]:
        with self._lock:
            v, w = self._dir
            if self._timeout > 0 and time.monotonic() - self._pressed_at > self._timeout:
                v = w = 0
            return v * self.linear_mps, w * self.angular_radps

    @property
    def done(self) -> bool:
        return False

    def close(self) -> None:
        if self._closing.is_set():
            return
        self._closing.set()
        self._thread.join(1.0)
        termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)
        self._out.write("\n")
        self._out.flush()


class WebSource:
    """Teleoperation from the browser console: what the driving page holds.

    The page sends its drive axes (linear and angular, each in [-1, 1]: a key is
    ±1, a stick anything between) whenever they change and again every
    heartbeat while they are not zero; the console's thread hands them over
    with :meth:`drive`, and the control loop asks for the command each command
    tick. The command is the axes times the speed step's fraction of the
    robot's limits.

    Decisions made here (the deadman rules):

    * Nothing from the page for ``deadman_timeout_s`` (a closed tab, a lost
      Wi-Fi, a frozen page) and the command is zero at once, without waiting for
      the robot's own watchdog.
    * After a stop that the operator did not ask for with the drive controls
      (the deadman, a change of driver, the page gone, an e-stop and its clear)
      the source stays at zero until a fresh press: what the page holds then
      counts only once it has held nothing (every key and the stick released).
      A key still held, or a stick left deflected, never starts the robot by
      itself; a new driver's page must first say that it holds nothing.

    Parameters
    ----------
    max_linear_mps, max_angular_radps : the robot's limits.
    speed_steps : fractions of the limits, increasing; the speed steps.
    start_step : the step at start (an index of ``speed_steps``).
    deadman_timeout_s : the deadman's timeout (s).
    clock : monotonic seconds (a test's clock in tests).

    Attributes
    ----------
    changed : set when what the page holds changes the command (a press, a
        release, a stop, a speed step while held): the operator sends the new
        command at once (``TickInput.command_now``) and clears it.
    on_change : called after ``changed`` is set (the operator wakes its loop).
    """

    name = "web"
    display_mode: str | None = None

    def __init__(
        self,
        max_linear_mps: float,
        max_angular_radps: float,
        speed_steps: tuple[float, ...],
        start_step: int,
        deadman_timeout_s: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.max_linear_mps = max_linear_mps
        self.max_angular_radps = max_angular_radps
        self.speed_steps = speed_steps
        self._step = start_step
        self._timeout_s = deadman_timeout_s
        self._clock = clock
        self._lock = threading.Lock()
        #: What the page holds, as it last said (None: not known), and the command's axes.
        self._held: tuple[float, float] | None = None
        self._axes = (0.0, 0.0)
        self._last_s = -math.inf
        # Armed: the page has held nothing since the last stop, so what it holds
        # now is a fresh press.
        self._armed = False
        #: Times the deadman zeroed a held command.
        self.deadman_stops = 0
        self.changed = threading.Event()
        self.on_change: Callable[[], None] | None = None

    def _set_axes(self, a: tuple[float, float]) -> None:
        """The command's axes from now (the lock held); note a change."""
        if a != self._axes:
            self._axes = a
            self.changed.set()
            if self.on_change is not None:
                self.on_change()

    def drive(self, linear: float, angular: float) -> None:
        """The page holds ``linear`` and ``angular`` (each clipped to [-1, 1])."""
        a = (max(-1.0, min(1.0, linear)), max(-1.0, min(1.0, angular)))
        with self._lock:
            self._last_s = self._clock()
            self._held = a
            if a == (0.0, 0.0):
                self._armed = True
            self._set_axes(a if self._armed else (0.0, 0.0))

    def stop(self, *, new_driver: bool = False) -> None:
        """Zero now; drive again only on a fresh press: at once if the page holds
        nothing, else once it has released everything. With ``new_driver`` what
        the page holds is not known until it says."""
        with self._lock:
            if new_driver:
                self._held = None
            self._set_axes((0.0, 0.0))
            self._armed = self._held == (0.0, 0.0)

    def step_speed(self, delta: int) -> None:
        """Move ``delta`` speed steps up (down if negative), within the steps."""
        with self._lock:
            step = max(0, min(len(self.speed_steps) - 1, self._step + delta))
            if step != self._step and self._axes != (0.0, 0.0):
                self.changed.set()
            self._step = step

    @property
    def step(self) -> int:
        """The speed step now (an index of :attr:`speed_steps`)."""
        return self._step

    @property
    def speeds(self) -> tuple[float, float]:
        """The full-stick speeds of the step now (m/s, rad/s)."""
        f = self.speed_steps[self._step]
        return f * self.max_linear_mps, f * self.max_angular_radps

    @property
    def waiting_for_release(self) -> bool:
        """Whether the page must release everything before it drives again."""
        return not self._armed

    def next(self, pose: np.ndarray, shown: Shown | None = None) -> tuple[float, float]:
        with self._lock:
            a, w = self._axes
            if (a, w) != (0.0, 0.0) and self._clock() - self._last_s > self._timeout_s:
                log.warning(
                    "console: nothing from the driving page for %.0f ms: stopping",
                    self._timeout_s * 1e3,
                )
                self.deadman_stops += 1
                self._axes, self._armed = (0.0, 0.0), False
                return 0.0, 0.0
        v, om = self.speeds
        return a * v, w * om

    @property
    def done(self) -> bool:
        return False

    def close(self) -> None:
        pass


class EStopHold:
    """A command source the console's e-stop holds.

    Engaged: the command is zero and ``inner`` is not asked (a scripted path
    pauses where it was, as it does while the robot is gone). Cleared: still
    zero until :meth:`resume`, so that a clear never restarts the robot by
    itself (a web source resumes at once: it stays at zero until a fresh
    press of its own, :class:`WebSource`).
    """

    def __init__(self, inner: CommandSource) -> None:
        self.inner = inner
        self.name = inner.name
        self.display_mode = inner.display_mode
        #: "running", "engaged" or "cleared" (waiting for :meth:`resume`).
        self.state = "running"

    def engage(self) -> None:
        """Hold the source: zero from now on."""
        self.state = "engaged"

    def clear(self) -> None:
        """Release the e-stop; the source waits for :meth:`resume`, or resumes at
        once if it is a web source."""
        if self.state == "engaged":
            self.state = "running" if isinstance(self.inner, WebSource) else "cleared"

    def resume(self) -> None:
        """Let a cleared source command again."""
        if self.state == "cleared":
            self.state = "running"

    def next(self, pose: np.ndarray, shown: Shown | None = None) -> tuple[float, float]:
        if self.state != "running":
            return 0.0, 0.0
        return self.inner.next(pose, shown)

    @property
    def done(self) -> bool:
        return self.inner.done

    def close(self) -> None:
        self.inner.close()


class PursuitDriver:
    """An operator model: a human-like driver tracking the next waypoint of a
    course on the pose its display shows.

    It sees the display as it was a reaction time ago (a person perceives,
    decides and acts in about 0.25 s) and steers on that pose toward the next
    waypoint: it turns in proportion to the heading error, drives as fast as
    the heading allows (``cos^2`` of the error, as the waypoint source) but no
    faster than its turn-rate limit can make the arc through the waypoint (a
    driver slows for a sharp turn rather than circle), turns in place when the
    waypoint is behind, and slows into the last waypoint at half the robot's
    deceleration. A waypoint is passed within
    ``corner_m`` (a driver starts the next leg before the corner, as it cuts
    it; the last one must be reached within ``tolerance_m``). It does not adapt
    to the delay: the operator who does is the move-and-wait driver. Before it
    has seen anything for a reaction time it sends zero; after ``timeout_s`` of
    run time it gives up (``gave_up``: the task is not done).

    Parameters
    ----------
    waypoints : (k, 2) the course (m).
    display : the display mode it steers on (:data:`operator_site.shown.DISPLAYS`).
    reaction_time_s : how old what it acts on is (s).
    linear_mps, angular_radps : its speed limits.
    tolerance_m : the last waypoint is reached this close (m).
    heading_gain_per_s : turn rate in place per radian of heading error (1/s).
    accel_mps2 : the deceleration it plans into the last waypoint.
    timeout_s : when it gives up (s of run time).
    corner_m : a waypoint before the last is passed this close (m).
    """

    name = "pursuit"

    def __init__(
        self,
        waypoints: np.ndarray,
        display: str,
        reaction_time_s: float,
        linear_mps: float,
        angular_radps: float,
        tolerance_m: float,
        heading_gain_per_s: float,
        accel_mps2: float,
        timeout_s: float,
        corner_m: float = 0.3,
    ) -> None:
        self.display_mode: str | None = display
        self.waypoints = np.asarray(waypoints, dtype=float)
        self.index = 0
        self.reaction_time_s = reaction_time_s
        self.timeout_s = timeout_s
        self.gave_up = False
        self._v, self._w = linear_mps, angular_radps
        self._tol, self._corner = tolerance_m, max(corner_m, tolerance_m)
        self._k, self._a = heading_gain_per_s, accel_mps2
        self._seen: deque[Shown] = deque()

    def steer(self, pose: np.ndarray) -> tuple[float, float]:
        """Pure pursuit of the next waypoint from ``pose`` (3,)."""
        n = len(self.waypoints)
        while self.index < n:
            dx, dy = self.waypoints[self.index] - pose[:2]
            dist = math.hypot(dx, dy)
            if dist > (self._tol if self.index == n - 1 else self._corner):
                break
            log.info("waypoint %d of %d reached", self.index + 1, n)
            self.index += 1
        else:
            return 0.0, 0.0
        alpha = motion.wrap_angle(math.atan2(dy, dx) - float(pose[2]))
        w = max(-self._w, min(self._w, self._k * alpha))
        if abs(alpha) >= math.pi / 2:  # behind: turn toward it in place
            return 0.0, w
        # As fast as the heading allows, and no faster than the turn-rate limit
        # makes the arc through the waypoint (else it would circle it).
        v = self._v * math.cos(alpha) ** 2
        if alpha != 0.0:
            v = min(v, self._w * dist / (2.0 * abs(math.sin(alpha))))
        if self.index == n - 1:
            v = min(v, math.sqrt(2.0 * self._a * max(0.0, dist - 0.5 * self._tol)))
        return v, w

    def perceive(self, shown: Shown) -> Shown | None:
        """Take in what the display shows now; what the driver acts on: the
        display as it was a reaction time ago (None before it has seen that long)."""
        seen = self._seen
        seen.append(shown)
        due = shown.t_s - self.reaction_time_s + 1e-9
        while len(seen) > 1 and seen[1].t_s <= due:
            seen.popleft()
        return seen[0] if seen[0].t_s <= due else None

    def next(self, pose: np.ndarray, shown: Shown | None = None) -> tuple[float, float]:
        if shown is None:
            raise ValueError(f"the {self.name} driver steers on a display: it needs what it shows")
        if shown.t_s > self.timeout_s and self.index < len(self.waypoints):
            if not self.gave_up:
                log.warning("%s driver: gave up after %.0f s", self.name, self.timeout_s)
            self.gave_up = True
        if self.done:
            return 0.0, 0.0
        seen = self.perceive(shown)
        return (0.0, 0.0) if seen is None else self.act(seen)

    def act(self, seen: Shown) -> tuple[float, float]:
        """The command for what the driver sees."""
        return self.steer(seen.pose)

    @property
    def done(self) -> bool:
        return self.index >= len(self.waypoints) or self.gave_up

    def close(self) -> None:
        pass


class MoveAndWaitDriver(PursuitDriver):
    """The pursuit driver with Ferrell's (1965) move-and-wait strategy: it stops
    when what it sees may be too far from where the robot is (the display's
    uncertainty above ``wait_uncertainty_m``) or is frozen (no pose for
    ``wait_feedback_age_s``), and goes on once the uncertainty is below
    ``resume_fraction`` of the threshold again and the display is live (the
    hysteresis keeps it from chattering at the threshold). ``stops`` counts its
    waits. On a display of now that is sure of itself it never waits: it is
    then the pursuit driver.
    """

    name = "move_and_wait"

    def __init__(
        self,
        *args: Any,
        wait_uncertainty_m: float,
        resume_fraction: float,
        wait_feedback_age_s: float,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        self.wait_uncertainty_m = wait_uncertainty_m
        self.resume_fraction = resume_fraction
        self.wait_feedback_age_s = wait_feedback_age_s
        self.waiting = False
        self.stops = 0

    def act(self, seen: Shown) -> tuple[float, float]:
        live = seen.age_s <= self.wait_feedback_age_s
        if self.waiting:
            if not live or seen.uncertainty_m > self.resume_fraction * self.wait_uncertainty_m:
                return 0.0, 0.0
            self.waiting = False
        elif not live or seen.uncertainty_m > self.wait_uncertainty_m:
            self.waiting = True
            self.stops += 1
            return 0.0, 0.0
        return super().act(seen)


def _open_terminal() -> TextIO:
    if sys.stdin.isatty():
        return sys.stdin
    try:
        return open("/dev/tty")  # held for the run, closed with the process
    except OSError:
        raise ConfigError(
            "operator.source", "keyboard", "needs a terminal (run tp-operator in one, or ssh -t)"
        ) from None


def _raster(op: OperatorConfig, robot: RobotConfig, dt_s: float) -> CommandSource:
    return PathSource(raster_path(op.raster, robot, dt_s))


def _waypoints(op: OperatorConfig, robot: RobotConfig, dt_s: float) -> CommandSource:
    wp = op.waypoints
    return WaypointSource(
        read_waypoints(Path(wp.file)),
        min(wp.linear_mps, robot.max_linear_mps),
        min(wp.angular_radps, robot.max_angular_radps),
        wp.tolerance_m,
        wp.heading_gain_per_s,
        0.5 * robot.max_linear_accel_mps2,
    )


def _keyboard(op: OperatorConfig, robot: RobotConfig, dt_s: float) -> CommandSource:
    kb = op.keyboard
    return KeyboardSource(
        kb.linear_mps, kb.angular_radps, robot.max_linear_mps, robot.max_angular_radps,
        kb.key_timeout_s,
    )  # fmt: skip


def _web(op: OperatorConfig, robot: RobotConfig, dt_s: float) -> CommandSource:
    ui = op.ui
    return WebSource(
        robot.max_linear_mps, robot.max_angular_radps, ui.speed_steps, ui.start_step,
        ui.deadman_timeout_s,
    )  # fmt: skip


def _driver_args(op: OperatorConfig, robot: RobotConfig) -> tuple[Any, ...]:
    """The pursuit law's arguments of ``[operator.task]``, within the robot's limits."""
    t = op.task
    return (
        read_task(Path(t.file)).waypoints,
        t.display,
        t.reaction_time_s,
        min(t.linear_mps, robot.max_linear_mps),
        min(t.angular_radps, robot.max_angular_radps),
        t.tolerance_m,
        t.heading_gain_per_s,
        0.5 * robot.max_linear_accel_mps2,
        t.timeout_s,
        t.corner_m,
    )


def _pursuit(op: OperatorConfig, robot: RobotConfig, dt_s: float) -> CommandSource:
    return PursuitDriver(*_driver_args(op, robot))


def _move_and_wait(op: OperatorConfig, robot: RobotConfig, dt_s: float) -> CommandSource:
    t = op.task
    return MoveAndWaitDriver(
        *_driver_args(op, robot),
        wait_uncertainty_m=t.wait_uncertainty_m,
        resume_fraction=t.resume_fraction,
        wait_feedback_age_s=t.wait_feedback_age_s,
    )


@dataclass(frozen=True)
class SourceEntry:
    """A command source ``[operator] source`` may name: how it is built from the
    operator's configuration, the robot's and the command period (s), its label,
    and what it needs."""

    factory: Callable[[OperatorConfig, RobotConfig, float], CommandSource]
    label: str
    #: An operator model driving a task: it needs ``[operator.task] file``.
    task_driver: bool = False


#: The command sources, by their name in ``[operator] source``.
SOURCES: dict[str, SourceEntry] = {
    "raster": SourceEntry(_raster, "raster scan"),
    "waypoints": SourceEntry(_waypoints, "waypoints file"),
    "keyboard": SourceEntry(_keyboard, "keyboard (terminal)"),
    "web": SourceEntry(_web, "browser console"),
    "pursuit": SourceEntry(_pursuit, "operator model: pursuit", task_driver=True),
    "move_and_wait": SourceEntry(_move_and_wait, "operator model: move and wait", task_driver=True),
}
#: The sources that are operator models driving a task.
TASK_DRIVERS = tuple(n for n, e in SOURCES.items() if e.task_driver)


def check_source(op: OperatorConfig) -> None:
    """Check that ``[operator] source`` is registered and has what it needs.

    Raises
    ------
    ConfigError
        Naming ``operator.source``.
    """
    entry = SOURCES.get(op.source)
    if entry is None:
        raise ConfigError("operator.source", op.source, f"not one of {', '.join(SOURCES)}")
    if entry.task_driver and not op.task.file:
        raise ConfigError("operator.source", op.source, "needs [operator.task] file")


def make_source(op: OperatorConfig, robot: RobotConfig, dt_s: float) -> CommandSource:
    """The command source ``[operator] source`` names."""
    return SOURCES[op.source].factory(op, robot, dt_s)


__all__ = [
    "SOURCES",
    "TASK_DRIVERS",
    "CommandSource",
    "EStopHold",
    "KeyboardSource",
    "MoveAndWaitDriver",
    "PathSource",
    "PursuitDriver",
    "SourceEntry",
    "WaypointSource",
    "WebSource",
    "check_source",
    "make_source",
    "read_waypoints",
]
