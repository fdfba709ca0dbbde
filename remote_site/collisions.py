"""The robot's collision episodes: the one counter is on the shared floor
(:mod:`tp_common.collisions`), where the task metrics count them too."""

from __future__ import annotations

from tp_common.collisions import COLLISION_QUIET_S, CollisionCounter

__all__ = ["COLLISION_QUIET_S", "CollisionCounter"]
