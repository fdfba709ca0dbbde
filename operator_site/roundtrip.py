"""Round-trip delay compensation: which command the robot applies now, and where
the command being sent now will take effect.

Commands are late too. The robot applies, at each of its steps, the newest
command that has reached it, through its driver's speed and acceleration limits
(:class:`remote_site.safety.DriveLimiter`, the same code the robot runs). The
operator does not see that happen for a downlink delay, but every pose echoes
``cmd_seq``, the command applied when it was taken: the first pose carrying a
``seq`` tells when that command arrived, so each echo is a measurement of the
uplink delay it had (clocks synchronised, as for the pose stamps).

Decisions made here:

* The uplink delay used is the median of the recent realised delays (a window of
  :data:`DELAY_WINDOW` echoes) once :data:`MIN_ECHOES` have been seen, and the
  median of the configured ``[channel.uplink.delay]`` model before that, or a
  measured delay the caller gives (:meth:`CommandTimeline.assume`: a ROS 2 robot's
  poses echo nothing, ``[ros2] uplink_delay = "downlink"``). The
  median of the echoed delays is also right for a reordering link: only
  commands that were applied are echoed, and those are the ones that matter.
* The estimators are driven, tick by tick, by the command the robot is
  predicted to apply in that tick: the one sent a delay ago, through the limiter.
* The "landing" pose of the command sent now is the current estimate rolled
  forward through the commands still in flight (sent within the last delay),
  through the limiter: where the robot will be when this command starts to act.
"""

from __future__ import annotations

import copy
import math
from collections import deque

import numpy as np

from estimator import motion
from tp_common.config import RobotConfig
from tp_common.model.delays import DelayModel
from tp_common.model.drive import DriveLimiter

#: Realised uplink delays the estimate is the median of.
DELAY_WINDOW = 250
#: Echoes needed before the realised delays replace the configured model.
MIN_ECHOES = 20
#: The median is taken again every this many echoes (0.1 s of them at 500 Hz).
MEDIAN_EVERY = 50
#: Commands remembered for the echoes to be matched with (ticks).
HISTORY_TICKS = 1 << 14


class CommandTimeline:
    """The commands sent, the uplink delay they meet, and what the robot applies.

    Call :meth:`sent` once a tick with the command sent in it, then
    :meth:`applied` for the command the robot applies in that tick; feed every
    pose's ``cmd_seq`` and stamp to :meth:`echo`.

    Parameters
    ----------
    robot : the robot's driver limits.
    dt_s : the operator's tick (s).
    uplink : the configured uplink delay model (used until echoes arrive).
    """

    def __init__(self, robot: RobotConfig, dt_s: float, uplink: DelayModel) -> None:
        self._dt = dt_s
        self._limiter = DriveLimiter(robot)
        self._model_ticks = round(uplink.median_s / dt_s)
        self._cmds = np.zeros((HISTORY_TICKS, 2))
        self._send_ns: dict[int, int] = {}
        self._seen: dict[int, int] = {}
        self._order: deque[int] = deque()
        self._delays: deque[float] = deque(maxlen=DELAY_WINDOW)
        self._delay_ticks = self._model_ticks
        self.tick = -1
        self.echoes = 0
        self.last_delay_s = float("nan")

    @property
    def delay_ticks(self) -> int:
        """The uplink delay in use (ticks)."""
        return self._delay_ticks

    @property
    def delay_s(self) -> float:
        """The uplink delay in use (s)."""
        return self._delay_ticks * self._dt

    def sent(self, tick: int, seq: int, stamp_ns: int, u: tuple[float, float]) -> None:
        """Record the command ``u`` (m/s, rad/s) sent in ``tick`` as ``seq`` at
        ``stamp_ns`` (``seq`` < 0: a tick in which nothing could be sent, and the
        last command holds)."""
        self.tick = tick
        self._cmds[tick % HISTORY_TICKS] = u
        if seq < 0:
            return
        self._send_ns[seq] = stamp_ns
        self._order.append(seq)
        while len(self._order) > HISTORY_TICKS:
            old = self._order.popleft()
            self._send_ns.pop(old, None)
            self._seen.pop(old, None)

    def echo(self, cmd_seq: int, stamp_ns: int) -> float | None:
        """A pose taken at ``stamp_ns`` says the robot applied ``cmd_seq``; the
        realised uplink delay of that command (s) the first time it is heard of."""
        sent_ns = self._send_ns.get(cmd_seq)
        if sent_ns is None:
            return None
        first = self._seen.get(cmd_seq)
        if first is not None and first <= stamp_ns:
            return None
        self._seen[cmd_seq] = stamp_ns
        if first is not None:  # an earlier pose, overtaken on the way: not a new echo
            return None
        d = max(0.0, (stamp_ns - sent_ns) * 1e-9)
        self._delays.append(d)
        self.echoes += 1
        self.last_delay_s = d
        if len(self._delays) >= MIN_ECHOES and self.echoes % MEDIAN_EVERY == 0:
            self._delay_ticks = round(float(np.median(self._delays)) / self._dt)
        return d

    def assume(self, delay_s: float) -> None:
        """Use ``delay_s`` (s) as the uplink delay while too few echoes have been heard.

        A robot whose poses echo no ``cmd_seq`` (a ROS 2 robot) never tells the uplink delay;
        a measured one (the downlink's, on a link taken as symmetric) is then a better guess
        than the configured model. Echoes, once :data:`MIN_ECHOES` are heard, take over.
        """
        if len(self._delays) < MIN_ECHOES and math.isfinite(delay_s):
            self._delay_ticks = max(0, round(delay_s / self._dt))

    def _target(self, tick: int) -> tuple[float, float]:
        """The command the robot aims at in ``tick``: the one sent a delay earlier
        (for a tick not run yet, the last one sent holds)."""
        src = min(tick - self._delay_ticks, self.tick)
        if src < 0 or src < self.tick - HISTORY_TICKS + 1:
            return 0.0, 0.0
        v, w = self._cmds[src % HISTORY_TICKS]
        return float(v), float(w)

    def applied(self, tick: int) -> np.ndarray:
        """The command (2,) the robot is predicted to apply in ``tick`` (call once a
        tick, in order, after :meth:`sent` of that tick)."""
        return np.array(self._limiter.step(*self._target(tick), self._dt))

    def landing(self, x_now: np.ndarray, ahead_ticks: int = 0) -> np.ndarray:
        """Where the command sent ``ahead_ticks`` after the current tick takes
        effect (0: the one sent in it): ``x_now`` (the estimate at the end of the
        current tick) rolled forward through the commands still in flight, and
        the last one held until then, to the start of the tick in which the
        robot first applies that command."""
        limiter = copy.copy(self._limiter)
        us = [limiter.step(*self._target(self.tick + k), self._dt)
              for k in range(1, self._delay_ticks + ahead_ticks)]  # fmt: skip
        return motion.roll_forward(x_now, np.array(us).reshape(-1, 2), self._dt)


__all__ = ["CommandTimeline"]
