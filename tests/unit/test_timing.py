"""The loop clock's pacing and period statistics, on a fake clock (no real sleeps)."""

from __future__ import annotations

import pytest

from tp_common.timing import RateLoop


class FakeClock:
    """A clock that moves only when told to, or when slept on."""

    def __init__(self, t_s: float = 1000.0) -> None:
        self.t_s = t_s
        self.sleeps_s: list[float] = []

    def __call__(self) -> float:
        return self.t_s

    def advance(self, dt_s: float) -> None:
        """Work (or a stall) that takes ``dt_s``."""
        self.t_s += dt_s

    def sleep(self, dt_s: float) -> None:
        self.sleeps_s.append(dt_s)
        self.t_s += dt_s


def _loop(rate_hz: float, clock: FakeClock, **kw: int) -> RateLoop:
    return RateLoop(rate_hz, clock=clock, sleep=clock.sleep, **kw)


def test_a_restart_keeps_the_set_up_out_of_the_periods() -> None:
    """Made, then set up for a while, then run: the first period is measured
    from the restart, not from when the clock was made."""
    t = FakeClock()
    clock = _loop(50.0, t)
    t.advance(0.06)  # set-up: three periods long
    clock.restart()
    for _ in range(3):
        t.advance(0.02)
        clock.record()
    assert clock.max_period_s == pytest.approx(0.02)
    assert clock.deadline_misses == 0
    # Without the restart the set-up is the longest period, and a miss.
    plain = _loop(50.0, t)
    t.advance(0.06)
    plain.record()
    assert plain.max_period_s == pytest.approx(0.06)
    assert plain.deadline_misses == 1


def test_the_longest_period_is_stamped_with_the_clock() -> None:
    """A benchmark finds when the longest period was (to tell whether the whole
    machine stalled then): its end is the clock's time at its record."""
    t = FakeClock()
    clock = _loop(100.0, t)
    clock.restart()
    t.advance(0.01)
    clock.record()
    t.advance(0.05)  # the longest
    t_long = clock.record()
    t.advance(0.01)
    clock.record()
    assert t_long == t.t_s - 0.01
    assert clock.max_period_end_s == t_long
    assert clock.max_period_s == pytest.approx(0.05)


def test_the_default_clock_is_the_machines() -> None:
    """Live, the stamps are ``time.monotonic()``, comparable across processes."""
    import time

    clock = RateLoop(100.0)
    before = time.monotonic()
    end = clock.record()
    assert before <= end <= time.monotonic()


def test_the_longest_periods_are_kept_longest_first_each_with_its_end() -> None:
    """A benchmark can set aside those of the longest periods the machine stalled
    and still find the loop's own longest."""
    t = FakeClock()
    clock = _loop(1000.0, t)
    clock.restart()
    ends = {}
    for ms in (10, 40, 1, 25, 60, 2):
        t.advance(ms * 1e-3)
        ends[ms] = clock.record()
    for _ in range(2 * RateLoop.LONGEST_KEPT):  # short periods do not push them out
        t.advance(1e-4)
        clock.record()
    kept = clock.longest_periods()
    assert len(kept) == RateLoop.LONGEST_KEPT
    assert [d for d, _ in kept] == sorted((d for d, _ in kept), reverse=True)
    top = kept[:4]
    assert [end for _, end in top] == [ends[60], ends[40], ends[25], ends[10]]
    assert top[0][0] == clock.max_period_s and top[0][1] == clock.max_period_end_s


def test_wait_sleeps_to_absolute_deadlines() -> None:
    """Work of varying length inside each period: the loop sleeps the rest of the
    period, so its periods are exact and it does not drift."""
    t = FakeClock()
    clock = _loop(100.0, t)
    clock.restart()
    start = t.t_s
    for i in range(50):
        t.advance(0.001 * (i % 7))  # 0 to 6 ms of work
        clock.wait()
    assert t.t_s == pytest.approx(start + 50 * 0.01)
    assert clock.deadline_misses == 0
    assert clock.percentiles_ms() == pytest.approx((0.0, 0.0), abs=1e-6)
    assert clock.max_period_s == pytest.approx(0.01)


def test_a_loop_a_little_behind_catches_up_back_to_back() -> None:
    """One 35 ms iteration at 100 Hz: the next periods run without sleeping until
    the loop is back on its original deadlines."""
    t = FakeClock()
    clock = _loop(100.0, t)
    clock.restart()
    start = t.t_s
    t.advance(0.035)
    clock.wait()  # late: no sleep
    assert clock.lateness_s() == pytest.approx(0.025)
    assert clock.deadline_misses == 1
    for _ in range(9):
        clock.wait()
    # Ten periods from the start, on the original grid: caught up.
    assert t.t_s == pytest.approx(start + 0.10)
    assert clock.lateness_s() == pytest.approx(0.0)
    assert clock.iterations == 10


def test_a_loop_far_behind_resynchronises() -> None:
    """Stalled for more than ``resync_periods``: the loop does not run the lost
    periods back to back; its next deadline is a period from now."""
    t = FakeClock()
    clock = _loop(100.0, t, resync_periods=10)
    clock.restart()
    t.advance(0.5)  # fifty periods
    clock.wait()
    after_stall = t.t_s
    t.sleeps_s.clear()
    clock.wait()
    assert t.sleeps_s == [pytest.approx(0.01)]
    assert t.t_s == pytest.approx(after_stall + 0.01)
    assert clock.lateness_s() == pytest.approx(0.0)
