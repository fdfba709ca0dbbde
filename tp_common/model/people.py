"""Where the room's people walk: a scripted path is a function of time, pure
geometry with no simulator, so the operator's loop (its predicted view's people)
and the robot's world (:mod:`tp_common.model.room`, in pybullet) share it."""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Iterable


class ScriptedPath:
    """Where a person walking a polyline at constant speed is at a given time.

    Parameters
    ----------
    points_m : sequence of (x, y)
        Waypoints (m); the walk starts at the first.
    speed_mps : float
        Walking speed (m/s).
    loop : bool
        Walk the closed polyline (last point back to the first) again and again;
        otherwise stop at the last point.
    """

    def __init__(
        self, points_m: Iterable[Iterable[float]], speed_mps: float, *, loop: bool
    ) -> None:
        pts = [(float(x), float(y)) for x, y in points_m]
        if not pts:
            raise ValueError("a path needs at least one point")
        if loop and len(pts) > 1:
            pts.append(pts[0])
        self._pts = pts
        self._speed = speed_mps
        self._loop = loop
        self._cum = [0.0]
        for (x0, y0), (x1, y1) in itertools.pairwise(pts):
            self._cum.append(self._cum[-1] + math.hypot(x1 - x0, y1 - y0))

    @property
    def length_m(self) -> float:
        """Length of one walk along the path (m), the closing segment included."""
        return self._cum[-1]

    def at(self, t_s: float) -> tuple[float, float]:
        """Position ``(x, y)`` (m) at time ``t_s`` (s) after the walk started."""
        total = self._cum[-1]
        if total == 0.0:
            return self._pts[0]
        s = self._speed * max(t_s, 0.0)
        s = math.fmod(s, total) if self._loop else min(s, total)
        i = min(bisect.bisect_right(self._cum, s), len(self._cum) - 1)
        (x0, y0), (x1, y1) = self._pts[i - 1], self._pts[i]
        seg = self._cum[i] - self._cum[i - 1]
        f = (s - self._cum[i - 1]) / seg if seg > 0.0 else 0.0
        return x0 + f * (x1 - x0), y0 + f * (y1 - y0)


__all__ = ["ScriptedPath"]
