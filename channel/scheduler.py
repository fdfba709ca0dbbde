"""One release scheduler for every delayed message: a heap and a single timer thread.

Messages are released at their target time (``time.monotonic()``), lowest
priority number first among messages due at the same time. The thread sleeps on
a condition until shortly before the earliest target, then yields the CPU in a
short spin until the target: a condition wait alone overshoots by 100-200 µs
here. A message scheduled earlier than the current earliest wakes it. No thread
or timer is made per message. The order itself is :class:`ReleaseQueue`'s, which
has no clock: the offline lab releases from one in simulated time.

Under load (a channel serving many robots releases a message every few tens of
µs) the thread takes every message already due in one turn of the lock, so the
lock and the GIL change hands once per batch, not once per message.
"""

from __future__ import annotations

import heapq
import itertools
import math
import threading
import time
from collections.abc import Callable
from typing import Generic, TypeVar

import numpy as np

T = TypeVar("T")


class ReleaseStats:
    """Realized minus target release time of released messages (s), over the whole run.

    Errors are kept as a histogram of :data:`BIN_S` bins up to :data:`RANGE_S`
    (larger ones in one overflow bin), so recording costs the same whatever the
    rate and percentiles cover every release, not only the recent ones.
    """

    #: A release later than this after its target counts as late (s).
    LATE_S = 1e-3
    #: Histogram resolution and range (s).
    BIN_S = 1e-6
    RANGE_S = 20e-3

    def __init__(self) -> None:
        self.released = 0
        self.late = 0
        self.max_error_s = 0.0
        self._nbins = round(self.RANGE_S / self.BIN_S)
        # A numpy array, so that percentiles (every second, for every link) cost
        # microseconds, not a conversion that would hold the GIL for a millisecond.
        self._hist = np.zeros(self._nbins + 1, dtype=np.int64)
        # Released from the timer thread and, for messages due at once, from
        # the receiving threads.
        self._lock = threading.Lock()

    def record(self, error_s: float) -> None:
        """Record one release that happened ``error_s`` after its target."""
        i = min(max(int(error_s / self.BIN_S), 0), self._nbins)
        with self._lock:
            self.released += 1
            self._hist[i] += 1
            if error_s > self.LATE_S:
                self.late += 1
            if error_s > self.max_error_s:
                self.max_error_s = error_s

    def percentiles_s(self, qs: tuple[float, ...]) -> tuple[float, ...]:
        """Release-error percentiles (``qs`` in [0, 100]) of every release so far (s),
        to the bin's resolution; 0 before the first release."""
        with self._lock:
            hist = self._hist.copy()
            top = self.max_error_s
        n = int(hist.sum())
        if n == 0:
            return tuple(0.0 for _ in qs)
        cum = np.cumsum(hist)
        out = []
        for q in qs:
            i = int(np.searchsorted(cum, max(1, math.ceil(q / 100.0 * n))))
            out.append(top if i >= self._nbins else min((i + 0.5) * self.BIN_S, top))
        return tuple(out)


#: The last stretch before a target (s) is waited by yielding, not by sleeping.
SPIN_S = 0.0
#: Most messages released in one turn of the lock.
MAX_BATCH = 256


class ReleaseQueue(Generic[T]):
    """The release rule on its own, with no thread and no clock: messages leave
    by target time, lowest priority number first among messages due at the
    same time, then in the order they were scheduled.

    The live :class:`Scheduler` keeps its messages in one, on the monotonic
    clock; the offline lab keeps its own in simulated time, so both release in
    the same order. Not thread-safe: the scheduler holds its lock around it.
    """

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, int, T]] = []
        self._counter = itertools.count()

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, target_s: float, priority: int, item: T) -> bool:
        """Schedule ``item`` for ``target_s`` (s); whether it is now the earliest."""
        entry = (target_s, priority, next(self._counter), item)
        heapq.heappush(self._heap, entry)
        return self._heap[0] is entry

    def next_target_s(self) -> float:
        """The earliest target (s); infinity when empty."""
        return self._heap[0][0] if self._heap else math.inf

    def pop_due(self, now_s: float, max_n: int | None = None) -> list[tuple[float, T]]:
        """Take what is due at ``now_s`` (target at or before it), in release
        order, at most ``max_n`` of them: ``(target_s, item)`` pairs."""
        heap = self._heap
        due: list[tuple[float, T]] = []
        while heap and heap[0][0] <= now_s and (max_n is None or len(due) < max_n):
            target, _, _, item = heapq.heappop(heap)
            due.append((target, item))
        return due


_Release = tuple[Callable[[], None], ReleaseStats | None]


class Scheduler:
    """Releases callbacks at target monotonic times from one thread.

    Parameters
    ----------
    name : thread name.
    """

    def __init__(self, name: str = "release") -> None:
        self._queue: ReleaseQueue[_Release] = ReleaseQueue()
        self._cond = threading.Condition()
        self._stopping = False
        # Entries taken off the heap and not yet released: while there are any,
        # nothing may be released by a caller (it would overtake them).
        self._in_flight = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def schedule(
        self,
        target_s: float,
        release: Callable[[], None],
        *,
        priority: int = 0,
        stats: ReleaseStats | None = None,
    ) -> None:
        """Call ``release()`` at monotonic time ``target_s``.

        ``priority``: lower runs first among messages due together (commands
        before bulk data). ``stats``: where the release error is recorded.
        """
        with self._cond:
            if self._queue.push(target_s, priority, (release, stats)):
                self._cond.notify()

    def close(self, timeout_s: float = 1.0) -> None:
        """Stop the thread; messages not yet due are discarded (as a cut link would)."""
        with self._cond:
            self._stopping = True
            self._cond.notify()
        self._thread.join(timeout_s)

    def due_now(self, target_s: float) -> bool:
        """Whether a message for ``target_s`` may be released at once by the caller:
        it is due, nothing scheduled is due before it, and the release thread is
        not in the middle of releasing (so order is kept: a message with the same
        delay as the one being released must not overtake it)."""
        now = time.monotonic()
        if target_s > now:
            return False
        with self._cond:
            return self._in_flight == 0 and self._queue.next_target_s() > now

    def _take_due(self) -> list[tuple[float, _Release]] | None:
        """Wait until something is due and pop it (with whatever else is due); ``None``
        once closed."""
        queue = self._queue
        with self._cond:
            while True:
                if self._stopping:
                    return None
                now = time.monotonic()
                wait = queue.next_target_s() - now
                if wait <= 0.0:
                    due = queue.pop_due(now, MAX_BATCH)
                    self._in_flight = len(due)
                    return due
                if wait > SPIN_S:
                    self._cond.wait(None if wait == math.inf else wait - SPIN_S)
                    continue
                # Spin for the last stretch, releasing the lock (and the GIL)
                # each turn so receivers can still schedule.
                self._cond.release()
                try:
                    time.sleep(0)
                finally:
                    self._cond.acquire()

    def _run(self) -> None:
        while (due := self._take_due()) is not None:
            for target, (release, stats) in due:
                release()
                if stats is not None:
                    stats.record(time.monotonic() - target)
            with self._cond:
                self._in_flight = 0
