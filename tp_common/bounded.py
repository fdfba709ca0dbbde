"""Bounded per-sender state: a map that forgets its least recently used keys.

Anything kept per sender id (sequence numbers, e-stop holders, rate-limit
buckets) is keyed by a string a peer chooses; an unbounded map lets a peer that
invents ids grow a receiver's memory without limit. Each user decides what
forgetting a key means for it, and says so where it uses the map.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator
from typing import Generic, TypeVar

K = TypeVar("K")
V = TypeVar("V")


class LruDict(Generic[K, V]):
    """A mapping of at most ``capacity`` keys; storing a new key beyond that
    evicts the least recently used one (``get`` and ``put`` both count as use).

    Not thread-safe: callers hold their own lock.

    Parameters
    ----------
    capacity : most keys kept (>= 1).
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, not {capacity}")
        self.capacity = capacity
        self._items: OrderedDict[K, V] = OrderedDict()
        #: Keys evicted so far.
        self.evictions = 0

    def get(self, key: K) -> V | None:
        """The value of ``key`` (marking it used), or None."""
        value = self._items.get(key)
        if value is not None:
            self._items.move_to_end(key)
        return value

    def put(self, key: K, value: V) -> tuple[K, V] | None:
        """Store ``value`` under ``key``; the evicted ``(key, value)``, if any."""
        self._items[key] = value
        self._items.move_to_end(key)
        if len(self._items) <= self.capacity:
            return None
        self.evictions += 1
        return self._items.popitem(last=False)

    def pop(self, key: K) -> V | None:
        """Remove ``key``; its value, or None."""
        return self._items.pop(key, None)

    def clear(self) -> None:
        """Forget every key (evictions are not counted)."""
        self._items.clear()

    def items(self) -> Iterator[tuple[K, V]]:
        """The ``(key, value)`` pairs, least recently used first (a snapshot)."""
        return iter(list(self._items.items()))

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key: object) -> bool:
        return key in self._items
