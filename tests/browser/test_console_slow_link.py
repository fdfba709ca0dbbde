"""The console at 0.5 s each way (constant delays up and down), in a real
headless Chromium against the real processes: the page shows the delays, and
the keys still drive and stop the robot."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import pytest
from console_run import (
    Run,
    close_console,
    launch_browser,
    needs_browser,
    open_console,
    start_run,
    stop_run_procs,
)

pytestmark = [needs_browser]
DELAY_S = 0.5


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Run]:
    r = start_run(
        tmp_path_factory.mktemp("slow"),
        f"""
[channel.uplink.delay]
model = "constant"
mean_s = {DELAY_S}
[channel.downlink.delay]
model = "constant"
mean_s = {DELAY_S}
""",
    )
    try:
        yield r
    finally:
        r.session.close()
        assert stop_run_procs(r.operator, r.others) == 0


def test_the_console_shows_and_drives_through_half_a_second_each_way(run: Run) -> None:
    pw, browser = launch_browser()
    wire = run.wire
    try:
        page = open_console(browser, run.url)
        page.wait_for_selector("#robot-status:has-text('alive')")
        # The delays shown (medians of a few: a busy machine adds its stalls to one).
        downlinks = []
        for _ in range(5):
            downlinks.append(float(page.inner_text("#downlink").split()[0]))
            time.sleep(0.1)
        assert 490 <= sorted(downlinks)[2] <= 560, downlinks
        before = wire.pose()
        page.keyboard.down("ArrowUp")
        time.sleep(2.0)
        # The uplink is measured from the robot's echoes of the commands it applied.
        uplinks = []
        for _ in range(5):
            uplinks.append(float(page.inner_text("#uplink").split()[0]))
            time.sleep(0.1)
        assert 490 <= sorted(uplinks)[2] <= 580, uplinks
        # The newest pose the page draws is half a second old.
        assert float(page.inner_text("#pose-age").split()[0]) >= 490
        released = time.time()
        page.keyboard.up("ArrowUp")
        bound = run.stopping_time_bound_s(0.25, uplink_s=DELAY_S)
        took = wire.time_to_rest(released, bound)
        assert took <= bound, (took, bound)
        assert took >= DELAY_S - 0.05  # the zero command too waited for the uplink
        moved = math.hypot(wire.pose()[0] - before[0], wire.pose()[1] - before[1])
        assert moved >= 0.3, moved
        close_console(page)
    finally:
        browser.close()
        pw.stop()
