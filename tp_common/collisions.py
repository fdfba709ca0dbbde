"""Collisions of the robot, counted in contact *episodes*: a robot that scrapes
along a wall, or bounces off a box and touches it again a few milliseconds later,
has collided once."""

from __future__ import annotations

from collections.abc import Iterable

#: A contact with an obstacle that has not been touched for this long is a new collision (s).
COLLISION_QUIET_S = 0.5


class CollisionCounter:
    """Counts collisions as contact episodes, one per obstacle.

    An episode with an obstacle begins at the first step the robot touches it and
    ends once it has not touched it for ``quiet_steps`` steps; only its beginning
    counts. Pure bookkeeping: the caller says what is touched at each step.

    Parameters
    ----------
    quiet_steps : int
        Steps without contact that end an episode (>= 1).
    """

    def __init__(self, quiet_steps: int) -> None:
        if quiet_steps < 1:
            raise ValueError(f"quiet_steps must be >= 1, got {quiet_steps}")
        self._quiet = quiet_steps
        self._last_touch: dict[str, int] = {}
        self.count = 0
        self.by_obstacle: dict[str, int] = {}

    def update(self, step: int, touching: Iterable[str]) -> list[str]:
        """Record what the robot touches at ``step``; return the obstacles hit anew."""
        new = []
        for name in touching:
            last = self._last_touch.get(name)
            if last is None or step - last > self._quiet:
                new.append(name)
                self.count += 1
                self.by_obstacle[name] = self.by_obstacle.get(name, 0) + 1
            self._last_touch[name] = step
        return new


__all__ = ["COLLISION_QUIET_S", "CollisionCounter"]
