"""The browser console in a real headless Chromium against the three real
processes (the robot on the default beam plant, the default 0.1 s gamma
downlink): the token, the status, driving with the keys, the deadman rules,
the e-stop and one driver at a time, as the robot's ground truth shows them."""

from __future__ import annotations

import asyncio
import json
import math
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import aiohttp
import pytest
from console_run import (
    Run,
    close_console,
    launch_browser,
    needs_browser,
    open_console,
    run_async,
    start_run,
    stop_run_procs,
)
from test_console_loopback import ws_url

pytestmark = [needs_browser]
#: "At once", generously: a command goes out within milliseconds of the page's
#: event (benchmarks/console.py), but the tests run on a shared, busy machine.
AT_ONCE_S = 0.2


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Run]:
    r = start_run(tmp_path_factory.mktemp("console"))
    try:
        yield r
    finally:
        r.session.close()
        stop_run_procs(r.operator, r.others)


@pytest.fixture(scope="module")
def browser() -> Iterator:
    pw, b = launch_browser()
    try:
        yield b
    finally:
        b.close()
        pw.stop()


def _status(base: str) -> int:
    try:
        with urllib.request.urlopen(base, timeout=10) as r:
            return r.status
    except urllib.error.HTTPError as exc:
        return exc.code


def _distance(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    return math.hypot(a[0] - b[0], a[1] - b[1])


def test_the_page_loads_with_the_token_and_is_refused_without(run: Run, browser) -> None:
    assert run.operator.text().count("operator console: http://") == 1
    assert _status(run.base) == 401
    assert _status(run.base + "?token=" + "x" * 22) == 403
    assert _status(run.base + "console.js") == 401
    context = browser.new_context()
    page = context.new_page()
    refused = page.goto(run.base)
    assert refused is not None and refused.status == 401
    assert "token" in page.content()
    loaded = page.goto(run.url)
    assert loaded is not None and loaded.status == 200
    page.wait_for_selector("#role:has-text('you drive')")
    assert page.title() == "Operator console"
    assert "token" not in page.url  # out of the address bar and the history
    page.reload()  # the page's cookie carries it
    page.wait_for_selector("#conn:has-text('connected')")
    context.close()


def test_the_robot_keeps_its_latch_in_this_runs_own_folder(run: Run) -> None:
    """Not in the machine's shared one, where another run's robot, killed or
    ended latched, would make this one start latched (the page drives, the
    robot stands still)."""
    assert (run.tmp / "robot-state" / "estop.json").is_file()


def test_the_status_updates(run: Run, browser) -> None:
    page = open_console(browser, run.url)
    try:
        page.wait_for_selector("#robot-status:has-text('alive')")
        ages = set()
        for _ in range(10):
            ages.add(page.inner_text("#feedback"))
            time.sleep(0.1)
        assert len(ages) >= 3, ages  # it moves at the display rate
        # A busy machine may hold a pose back past the 50 ms feedback timeout now
        # and then: the page says so, as it should.
        assert any(a.startswith("newest pose arrived") for a in ages), ages
        assert all(a.startswith(("newest pose arrived", "FEEDBACK LOST")) for a in ages), ages
        downlink = float(page.inner_text("#downlink").split()[0])
        assert 60 <= downlink <= 200, downlink  # gamma(0.1 s, 0.02 s)
        # No uplink delay here (the median of a few: one command may meet a stall).
        uplinks = []
        for _ in range(5):
            uplinks.append(float(page.inner_text("#uplink").split()[0]))
            time.sleep(0.1)
        assert sorted(uplinks)[2] < 60, uplinks
        # The truth is known: the errors are shown, the AS-EKF's below the delayed pose's.
        page.wait_for_selector("#error-asekf")
        assert page.inner_text("#error-asekf").endswith("mm")
        page.wait_for_selector("#robot-estop:has-text('released')")
        # Both images are drawn (not left black) and the top view shows the robots.
        for canvas in ("camera", "predicted", "top"):
            lit = page.evaluate(
                """id => { const c = document.getElementById(id);
                const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
                let n = 0; for (let i = 0; i < d.length; i += 4) n += d[i] + d[i + 1] + d[i + 2];
                return n / (d.length / 4); }""",
                canvas,
            )
            assert lit > 10, (canvas, lit)
        assert page.is_hidden("#banner")
    finally:
        close_console(page)


def test_holding_the_up_arrow_drives_and_releasing_it_stops(run: Run, browser) -> None:
    """Up held for 2 s: the robot drives at least 0.3 m; released: zero is sent at
    once and the robot stands within the watchdog plus braking."""
    wire = run.wire
    page = open_console(browser, run.url)
    try:
        before = wire.pose()
        page.keyboard.down("ArrowUp")
        time.sleep(2.0)
        assert page.inner_text("#cmd").startswith("command: 0.25 m/s")
        released = time.time()
        page.keyboard.up("ArrowUp")
        bound = run.stopping_time_bound_s(0.25)
        took = wire.time_to_rest(released, bound)
        assert took <= bound, (took, bound)
        zeros = [c for c in wire.cmds_since(released) if c[1] == 0.0 and c[2] == 0.0]
        assert zeros and zeros[0][0] - released < AT_ONCE_S, "no zero command at once"
        moved = _distance(wire.pose(), before)
        assert moved >= 0.3, moved
    finally:
        close_console(page)


def test_closing_the_page_stops_the_robot(run: Run, browser) -> None:
    wire = run.wire
    page = open_console(browser, run.url)
    pressed = time.time()
    page.keyboard.down("ArrowDown")  # held when the page goes
    time.sleep(1.0)
    closed = time.time()
    close_console(page)
    bound = run.stopping_time_bound_s(0.25)
    took = wire.time_to_rest(closed, bound)
    assert took <= bound, (took, bound)
    assert _distance(wire.pose_at(closed), wire.pose_at(pressed)) > 0.1  # it was driving back
    zeros = [c for c in wire.cmds_since(closed) if c[1] == 0.0]
    assert zeros and zeros[0][0] - closed < 0.3
    run.operator.wait_for(r"the driver, left: nobody drives", 5)


def test_a_page_that_goes_silent_is_stopped_by_the_deadman(run: Run) -> None:
    """A page that says it holds a key and then nothing (a frozen tab, a lost
    Wi-Fi: the socket stays open): zero within the deadman's 0.25 s."""
    wire = run.wire
    url = ws_url(run.url)

    async def go() -> float:
        async with aiohttp.ClientSession() as s, s.ws_connect(url) as ws:
            # The last test's page may still be going: then this one takes control.
            while (m := json.loads((await ws.receive(timeout=10)).data))["type"] != "role":
                pass
            if not m["driving"]:
                await ws.send_json({"type": "take"})
            await ws.send_json({"type": "drive", "linear": 0, "angular": 0})
            await ws.send_json({"type": "drive", "linear": 0.4, "angular": 0})
            last = time.time()
            await asyncio.sleep(1.0)  # holding the socket open, saying nothing
            return last

    before = time.time()
    last = run_async(go)
    # It drove (0.4 of the step's 0.25 m/s), then the deadman stopped it.
    seen = [(round(c[0] - last, 3), c[1]) for c in wire.cmds_since(before)]
    log = run.operator.text()[-2000:]
    assert any(v == pytest.approx(0.1) for _, v in seen), (seen[:30], log)
    drove = next(t for t, v in seen if v == pytest.approx(0.1))
    first_zero = next(t for t, v in seen if t > drove and v == 0.0)
    timeout = run.cfg.operator.ui.deadman_timeout_s
    assert timeout - 0.05 <= first_zero <= timeout + 0.1, (first_zero, seen[:30], log)
    run.operator.wait_for("nothing from the driving page for 250 ms: stopping", 5)


def test_the_estop_latches_and_a_clear_never_resumes_motion(run: Run, browser) -> None:
    wire = run.wire
    page = open_console(browser, run.url)
    try:
        page.keyboard.down("ArrowUp")
        time.sleep(0.5)
        sent = len(wire.estops)
        engaged = time.time()
        page.click("#estop")
        page.wait_for_selector("#banner:has-text('E-STOP ENGAGED')")
        wire.wait(lambda: wire.latched is True, 3, "the robot reporting its e-stop latched")
        bound = run.stopping_time_bound_s(0.25)
        took = wire.time_to_rest(engaged, bound)
        assert took <= bound, (took, bound)
        # One ENGAGE on the e-stop key, from the operator's own sender id.
        engage = wire.estops[sent]
        assert engage.engage is True and engage.sender == wire.cmds[-1][3]
        # Keys do nothing while latched, pressed afresh or not.
        page.keyboard.up("ArrowUp")
        page.keyboard.down("ArrowUp")
        held = time.time()
        time.sleep(0.6)
        assert _distance(wire.pose(), wire.pose_at(held)) < 0.003
        assert all(c[1] == 0.0 for c in wire.cmds_since(held))
        # Cleared with the key still held: the robot stays where it is.
        page.click("#clear")
        wire.wait(lambda: wire.latched is False, 3, "the robot reporting its e-stop released")
        clear = wire.estops[-1]
        assert clear.engage is False and clear.seq > engage.seq and clear.sender == engage.sender
        page.wait_for_selector("#banner", state="hidden")
        still = time.time()
        time.sleep(0.6)
        assert _distance(wire.pose(), wire.pose_at(still)) < 0.003
        assert all(c[1] == 0.0 for c in wire.cmds_since(still))
        # A fresh press drives.
        page.keyboard.up("ArrowUp")
        page.keyboard.down("ArrowUp")
        pressed = time.time()
        time.sleep(0.8)
        page.keyboard.up("ArrowUp")
        assert _distance(wire.pose(), wire.pose_at(pressed)) > 0.05
    finally:
        close_console(page)
    run.operator.wait_for("e-stop ENGAGED by page", 1)
    run.operator.wait_for("e-stop cleared by page", 1)


#: A gamepad of the standard mapping, that the test holds (the Gamepad API's
#: objects cannot be made by a page; the page only reads them).
_FAKE_PAD = """() => {
  window.__pad = { id: "test pad", index: 0, connected: true, mapping: "standard",
    timestamp: 0, axes: [0, 0, 0, 0],
    buttons: Array.from({ length: 17 }, () => ({ pressed: false, touched: false, value: 0 })) };
  navigator.getGamepads = () => [window.__pad];
  window.dispatchEvent(new Event("gamepadconnected"));
}"""
#: Holds (true) or lets go of the test pad's left shoulder button, the deadman.
_DEADMAN = "held => { window.__pad.buttons[4] = { pressed: held, touched: held, value: +held }; }"


def test_the_on_screen_stick_and_a_gamepad_drive_and_letting_go_stops(run: Run, browser) -> None:
    wire = run.wire
    page = open_console(browser, run.url)
    try:
        first = page.locator("#stick").bounding_box()
        page.wait_for_selector("#speed:has-text('speed')")
        page.wait_for_selector("#error-asekf")
        page.wait_for_selector("#robot-estop:has-text('reported')")
        box = page.locator("#stick").bounding_box()
        assert box is not None and box == first  # the panels filling in never move it
        cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        page.mouse.move(cx, cy)
        page.mouse.down()
        t0 = time.time()
        page.mouse.move(cx, cy - 0.45 * box["height"], steps=4)  # pushed forward
        time.sleep(0.5)
        assert any(c[1] > 0.15 and abs(c[2]) < 0.05 for c in wire.cmds_since(t0))
        let_go = time.time()
        page.mouse.up()
        time.sleep(0.3)
        zeros = [c for c in wire.cmds_since(let_go) if c[1] == 0.0 and c[2] == 0.0]
        assert zeros and zeros[0][0] - let_go < AT_ONCE_S
        # A gamepad: its stick drives only while the deadman (a shoulder button) is held.
        page.evaluate(_FAKE_PAD)
        page.wait_for_selector("#pad:has-text('test pad')")
        page.evaluate("() => { window.__pad.axes[0] = -1; }")  # full right
        t1 = time.time()
        time.sleep(0.4)
        assert all(c[1] == 0.0 and c[2] == 0.0 for c in wire.cmds_since(t1))
        page.evaluate(_DEADMAN, True)
        t2 = time.time()
        time.sleep(0.5)
        assert any(c[2] == pytest.approx(0.25) for c in wire.cmds_since(t2))  # turning
        released = time.time()
        page.evaluate(_DEADMAN, False)
        time.sleep(0.3)
        zeros = [c for c in wire.cmds_since(released) if c[1] == 0.0 and c[2] == 0.0]
        assert zeros and zeros[0][0] - released < AT_ONCE_S
    finally:
        close_console(page)


def test_a_second_page_is_view_only_until_it_takes_control(run: Run, browser) -> None:
    wire = run.wire
    first = open_console(browser, run.url)
    second = open_console(browser, run.url, role="view only")
    try:
        assert second.is_visible("#take") and not first.is_visible("#take")
        assert "View only" in second.inner_text("#drive-note")
        second.keyboard.down("ArrowDown")
        pressed = time.time()
        time.sleep(0.6)
        second.keyboard.up("ArrowDown")
        assert all(c[1] == 0.0 for c in wire.cmds_since(pressed))
        assert _distance(wire.pose(), wire.pose_at(pressed)) < 0.003
        second.click("#take")
        second.wait_for_selector("#role:has-text('you drive')")
        first.wait_for_selector("#role:has-text('view only')")
        assert first.is_visible("#take")
        first.keyboard.down("ArrowUp")  # the old driver's keys count no more
        second.keyboard.down("ArrowDown")
        pressed = time.time()
        time.sleep(0.8)
        second.keyboard.up("ArrowDown")
        first.keyboard.up("ArrowUp")
        backward = [c for c in wire.cmds_since(pressed) if c[1] < 0]
        assert backward and all(c[1] <= 0 for c in wire.cmds_since(pressed))
        assert _distance(wire.pose(), wire.pose_at(pressed)) > 0.05
    finally:
        close_console(second)
        close_console(first)
    run.operator.wait_for(r"console: page \d+ \(127\.0\.0\.1\) took control from page \d+", 1)


def test_bad_messages_are_dropped_counted_and_the_operator_goes_on(run: Run, browser) -> None:
    url = ws_url(run.url)

    async def go() -> None:
        async with aiohttp.ClientSession() as s, s.ws_connect(url) as ws:
            for text in ("{", '{"type":"drive","linear":1e9,"angular":0}', '{"type":"nope"}'):
                await ws.send_str(text)
            await ws.send_bytes(b"\xff" * 10)
            await asyncio.sleep(0.3)

    run_async(go)
    run.operator.wait_for(r"dropped \d+ bad message\(s\); latest on console", 5)
    page = open_console(browser, run.url)  # it still serves, and drives
    close_console(page)
    assert run.operator.p.poll() is None


def test_the_operator_ends_cleanly_and_reports_the_console(run: Run) -> None:
    """Last in this module: SIGINT ends the operator with status 0, and its
    metrics.json counts the console's pages, drivers, e-stops and bad messages."""
    assert run.operator.stop() == 0
    run_dir = next(Path(run.tmp / "runs").iterdir())
    m = json.loads((run_dir / "metrics.json").read_text())
    console = m["console"]
    assert console["pages"] >= 8 and console["driver_changes"] >= 8
    assert console["estop_engaged"] == 1 and console["estop_cleared"] == 1
    assert console["deadman_stops"] >= 1 and console["states_sent"] > 100
    dropped = {k: v for k, v in m["dropped_messages"].items() if k.startswith("console: ")}
    assert dropped["console: not JSON"] == 1 and dropped["console: binary message"] == 1
    assert m["source"] == "web" and m["faults"]["robot_losses"] == 0
