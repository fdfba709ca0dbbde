"""Fixed-rate loops that measure themselves: deadline misses and period errors."""

from __future__ import annotations

import heapq
import time
from collections.abc import Callable

import numpy as np


class RateLoop:
    """Paces a loop at ``rate_hz`` on absolute deadlines and records its timing.

    Call :meth:`wait` at the end of each iteration. A period longer than two
    nominal periods counts as a deadline miss. A loop a little behind runs its
    periods back to back until it has caught up; one more than
    ``resync_periods`` behind (the machine stalled) resynchronises instead.

    Parameters
    ----------
    rate_hz : loop rate (Hz).
    keep : how many recent period errors are kept for percentiles.
    resync_periods : how far behind (periods) the loop may catch up before it
        resynchronises (default :data:`RESYNC_PERIODS`).
    clock : the clock it keeps time by (s; default ``time.monotonic``, the
        machine's, which a benchmark compares with other processes' stamps).
    sleep : how it sleeps for a duration (s; default ``time.sleep``). A test
        passes a fake clock and a sleep that advances it.
    """

    #: Behind by more than this many periods: resynchronise.
    RESYNC_PERIODS = 10
    #: How many of the longest periods are kept, with the time each ended.
    LONGEST_KEPT = 16

    def __init__(
        self,
        rate_hz: float,
        keep: int = 50000,
        resync_periods: int | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self._clock = clock
        self._sleep = sleep
        self.period_s = 1.0 / rate_hz
        self._resync = self.RESYNC_PERIODS if resync_periods is None else resync_periods
        self.iterations = 0
        self.deadline_misses = 0
        self.max_period_s = 0.0
        #: The clock at the end of the longest period (s; by default
        #: ``time.monotonic()``, the machine's, shared by its processes: a
        #: benchmark can tell what else happened in that period).
        self.max_period_end_s = 0.0
        # The longest periods, a min-heap of (period s, end on the clock s).
        self._longest: list[tuple[float, float]] = []
        self._errors = np.zeros(keep)
        self._next = clock() + self.period_s
        self._last = clock()

    def restart(self) -> None:
        """Start the clock now: the next deadline is a period from here, and the
        next :meth:`record` measures its period from here (for a loop that
        starts well after it was made; its set-up is not a period)."""
        now = self._clock()
        self._next = now + self.period_s
        self._last = now

    def lateness_s(self) -> float:
        """How far past its scheduled start the current period is running (s, >= 0)."""
        return max(0.0, self._clock() - (self._next - self.period_s))

    def record(self) -> float:
        """Record the period just ended without sleeping (for a caller that paces
        itself, e.g. on its own absolute deadlines); returns the clock's time (s)."""
        now = self._clock()
        period = now - self._last
        self._last = now
        self._errors[self.iterations % len(self._errors)] = period - self.period_s
        self.iterations += 1
        if period > 2.0 * self.period_s:
            self.deadline_misses += 1
        if period > self.max_period_s:
            self.max_period_s = period
            self.max_period_end_s = now
        longest = self._longest
        if len(longest) < self.LONGEST_KEPT:
            heapq.heappush(longest, (period, now))
        elif period > longest[0][0]:
            heapq.heapreplace(longest, (period, now))
        return now

    def longest_periods(self) -> list[tuple[float, float]]:
        """The :data:`LONGEST_KEPT` longest periods, longest first, each as
        ``(period s, the clock at its end)``: a benchmark can tell which
        of them the machine itself stalled."""
        return sorted(self._longest, reverse=True)

    def wait(self) -> None:
        """Sleep until the next deadline and record the period just ended."""
        sleep = self._next - self._clock()
        if sleep > 0:
            self._sleep(sleep)
        now = self.record()
        self._next += self.period_s
        if now - self._next > self._resync * self.period_s:
            self._next = now + self.period_s

    def percentiles_ms(self, q: tuple[float, ...] = (50.0, 99.0)) -> tuple[float, ...]:
        """Percentiles of the absolute period error (ms) over the kept periods."""
        n = min(self.iterations, len(self._errors))
        if n == 0:
            return tuple(0.0 for _ in q)
        e = np.abs(self._errors[:n]) * 1e3
        return tuple(float(v) for v in np.percentile(e, q))

    def recent_percentiles_ms(
        self, n: int, q: tuple[float, ...] = (50.0, 99.0)
    ) -> tuple[float, ...]:
        """Percentiles of the absolute period error (ms) over the last ``n`` periods.

        Cheap enough to call from inside the loop once a second (``n`` of a few
        hundred), unlike :meth:`percentiles_ms` over the whole record.
        """
        n = min(n, self.iterations, len(self._errors))
        if n == 0:
            return tuple(0.0 for _ in q)
        end = self.iterations % len(self._errors)
        idx = np.arange(end - n, end) % len(self._errors)
        e = np.abs(self._errors[idx]) * 1e3
        return tuple(float(v) for v in np.percentile(e, q))

    def summary(self) -> str:
        """One line for the console."""
        p50, p99 = self.percentiles_ms()
        return (
            f"{self.iterations} periods, {self.deadline_misses} deadline misses, "
            f"period error p50 {p50:.3f} ms p99 {p99:.3f} ms, "
            f"longest period {self.max_period_s * 1e3:.1f} ms"
        )
