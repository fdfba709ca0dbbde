"""Rate limits: a token bucket for requests, a throttle for log lines.

Both take the time from the caller (monotonic seconds), so they are pure and
tested without sleeping, and both bound their per-key state
(:class:`~tp_common.bounded.LruDict`): keys come from the network.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

from tp_common.bounded import LruDict

#: Most keys a :class:`KeyedBuckets` or :class:`LogThrottle` keeps.
MAX_KEYS = 256


@dataclass
class TokenBucket:
    """At most ``burst`` requests at once, refilled at ``rate_per_s``.

    Not thread-safe: callers hold their own lock (:class:`KeyedBuckets` does).
    """

    rate_per_s: float
    burst: float
    tokens: float = -1.0
    last_s: float = 0.0

    def take(self, now_s: float) -> bool:
        """Whether a request at monotonic ``now_s`` may go ahead (and spend a token)."""
        if self.tokens < 0.0:  # first use: full
            self.tokens, self.last_s = self.burst, now_s
        self.tokens = min(self.burst, self.tokens + (now_s - self.last_s) * self.rate_per_s)
        self.last_s = now_s
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class KeyedBuckets:
    """One :class:`TokenBucket` per key, and one for all keys together.

    The shared bucket bounds the total when keys are chosen by the requester
    (a requester that invents keys gets a full bucket each time, and the shared
    one stops it). A forgotten key (beyond :data:`MAX_KEYS`) starts full again,
    which the shared bucket also bounds. Thread-safe.
    """

    def __init__(self, rate_per_s: float, burst: float, total_rate_per_s: float) -> None:
        self._rate, self._burst = rate_per_s, burst
        self._total = TokenBucket(total_rate_per_s, max(burst, total_rate_per_s))
        self._buckets: LruDict[str, TokenBucket] = LruDict(MAX_KEYS)
        self._lock = threading.Lock()

    def take(self, key: str, now_s: float) -> bool:
        """Whether a request of ``key`` at monotonic ``now_s`` may go ahead."""
        with self._lock:
            bucket = self._buckets.get(key)
            if bucket is None:
                bucket = TokenBucket(self._rate, self._burst)
                self._buckets.put(key, bucket)
            # Peek at both before spending: a refusal by one must not cost the other.
            if not bucket.take(now_s):
                return False
            if not self._total.take(now_s):
                bucket.tokens += 1.0
                return False
            return True


class LogThrottle:
    """Log at most one line per key per ``interval_s``, saying how many were held back.

    Thread-safe.
    """

    def __init__(self, logger: logging.Logger, interval_s: float = 1.0) -> None:
        self._log = logger
        self._interval_s = interval_s
        self._lock = threading.Lock()
        # key -> (time of the last line logged, lines held back since)
        self._state: LruDict[str, tuple[float, int]] = LruDict(MAX_KEYS)
        #: Lines held back so far.
        self.suppressed = 0

    def log(self, level: int, key: str, now_s: float, msg: str, *args: object) -> bool:
        """Log ``msg % args`` at ``level`` unless ``key`` was logged less than
        ``interval_s`` before monotonic ``now_s``; whether it was logged."""
        with self._lock:
            last = self._state.get(key)
            if last is not None and now_s - last[0] < self._interval_s:
                self._state.put(key, (last[0], last[1] + 1))
                self.suppressed += 1
                return False
            held = last[1] if last is not None else 0
            self._state.put(key, (now_s, 0))
        if held:
            msg += " (%d more like it held back)"
            args = (*args, held)
        self._log.log(level, msg, *args)
        return True
