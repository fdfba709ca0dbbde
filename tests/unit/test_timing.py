"""The loop clock's period statistics."""

from __future__ import annotations

import time

import pytest

from tp_common.timing import RateLoop


def test_a_restart_keeps_the_set_up_out_of_the_periods() -> None:
    """Made, then set up for a while, then run: the first period is measured
    from the restart, not from when the clock was made."""
    clock = RateLoop(50.0)
    time.sleep(0.06)  # set-up: three periods long
    clock.restart()
    for _ in range(3):
        time.sleep(0.02)
        clock.record()
    assert clock.max_period_s < 0.05
    assert clock.deadline_misses == 0
    # Without the restart the set-up is the longest period, and a miss.
    plain = RateLoop(50.0)
    time.sleep(0.06)
    plain.record()
    assert plain.max_period_s == pytest.approx(0.06, abs=0.03)
    assert plain.deadline_misses == 1


def test_the_longest_period_is_stamped_with_the_machines_clock() -> None:
    """A benchmark finds when the longest period was (to tell whether the whole
    machine stalled then): its end is ``time.monotonic()`` of its record."""
    clock = RateLoop(100.0)
    clock.restart()
    time.sleep(0.01)
    clock.record()
    time.sleep(0.05)  # the longest
    t_long = clock.record()
    time.sleep(0.01)
    clock.record()
    assert clock.max_period_end_s == t_long
    assert clock.max_period_s == pytest.approx(0.05, abs=0.03)


def test_the_longest_periods_are_kept_longest_first_each_with_its_end() -> None:
    """A benchmark can set aside those of the longest periods the machine stalled
    and still find the loop's own longest."""
    clock = RateLoop(1000.0)
    clock.restart()
    ends = {}
    for ms in (10, 40, 1, 25, 60, 2):
        time.sleep(ms * 1e-3)
        ends[ms] = clock.record()
    for _ in range(2 * RateLoop.LONGEST_KEPT):  # short periods do not push them out
        clock.record()
    kept = clock.longest_periods()
    assert len(kept) == RateLoop.LONGEST_KEPT
    assert [d for d, _ in kept] == sorted((d for d, _ in kept), reverse=True)
    top = kept[:4]
    assert [end for _, end in top] == [ends[60], ends[40], ends[25], ends[10]]
    assert top[0][0] == clock.max_period_s and top[0][1] == clock.max_period_end_s
