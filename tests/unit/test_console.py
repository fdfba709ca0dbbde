"""The browser console's rules without sockets: what a page may say, who drives,
the web source's deadman rules, the e-stop hold, the configuration and what a
page is told."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from operator_site.__main__ import with_ui
from operator_site.loop import DisplayFrame, LinkStatus, TickOutput
from operator_site.sources import EStopHold, PathSource, WebSource, make_source
from operator_site.web.control import (
    MAX_MESSAGE_BYTES,
    SEAT_LOG_INTERVAL_S,
    Drive,
    DriverSeat,
    EStopRequest,
    Resume,
    Speed,
    Take,
    hello_message,
    host_allowed,
    host_names,
    parse_message,
    state_message,
)
from tp_common.config import ConfigError, RunConfig, parse_config, split_bind
from tp_common.wire import WireError

POSE = np.zeros(3)


class Clock:
    """A monotonic clock a test moves by hand (s)."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _web(clock: Clock) -> WebSource:
    return WebSource(0.5, 0.5, (0.25, 0.5, 1.0), 1, 0.25, clock=clock)


# -- the page's messages ------------------------------------------------------------------


def test_parse_message_takes_every_valid_message() -> None:
    assert parse_message('{"type":"drive","linear":1,"angular":-0.5}') == Drive(1.0, -0.5)
    assert parse_message('{"type":"speed","delta":-1}') == Speed(-1)
    assert parse_message('{"type":"estop","engage":true}') == EStopRequest(True)
    assert parse_message('{"type":"estop","engage":false}') == EStopRequest(False)
    assert parse_message('{"type":"take"}') == Take()
    assert parse_message(b'{"type":"resume"}') == Resume()


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("not json", "not JSON"),
        ("[1, 2]", "not a JSON object"),
        ('{"linear": 1}', "unknown type"),
        ('{"type": "fly"}', "unknown type"),
        ('{"type": "drive", "linear": 1}', "drive: fields must be linear, angular"),
        ('{"type": "drive", "linear": 1, "angular": 0, "x": 1}', "drive: fields"),
        ('{"type": "drive", "linear": 1.5, "angular": 0}', "linear is not in [-1, 1]"),
        ('{"type": "drive", "linear": NaN, "angular": 0}', "linear is not in [-1, 1]"),
        ('{"type": "drive", "linear": Infinity, "angular": 0}', "linear is not in [-1, 1]"),
        ('{"type": "drive", "linear": true, "angular": 0}', "linear is not a number"),
        ('{"type": "drive", "linear": "1", "angular": 0}', "linear is not a number"),
        ('{"type": "speed", "delta": 2}', "speed: delta must be 1 or -1"),
        ('{"type": "speed", "delta": true}', "speed: delta must be 1 or -1"),
        ('{"type": "estop", "engage": 1}', "estop: engage must be true or false"),
        ('{"type": "take", "page": 3}', "take: fields must be none"),
        ("[" * 100_000, "too long"),
        ("[" * (MAX_MESSAGE_BYTES - 1), "not JSON"),
    ],
)
def test_parse_message_refuses_bad_messages_with_a_reason(text: str, reason: str) -> None:
    with pytest.raises(WireError) as exc:
        parse_message(text)
    assert exc.value.reason.startswith(reason), exc.value.reason


# -- one driver at a time -----------------------------------------------------------------


def test_the_first_page_drives_later_ones_watch_and_changes_are_logged(
    caplog: pytest.LogCaptureFixture,
) -> None:
    clock = Clock()
    seat = DriverSeat(clock=clock)
    caplog.set_level("INFO", logger="tp-operator")
    assert seat.join(1, "page 1") is True
    assert seat.join(2, "page 2") is False
    assert seat.driver == 1
    assert seat.take(1) is False  # the driver already drives
    assert seat.take(2) is True
    assert seat.driver == 2
    assert seat.leave(1) is False  # a watcher leaving changes nothing
    assert seat.leave(2) is True
    assert seat.driver is None
    clock.t += SEAT_LOG_INTERVAL_S  # a second page to drive first within 1 s is held back
    assert seat.join(3, "page 3") is True  # nobody drove: the new page does
    assert seat.take(9) is False  # not a page
    assert seat.changes == 4
    text = caplog.text
    assert "page 1 drives (the first page)" in text
    assert "page 2 took control from page 1" in text
    assert "page 2, the driver, left: nobody drives" in text
    assert "page 3 drives" in text


def test_taking_control_again_and_again_cannot_flood_the_log(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """Two pages of a token holder take control from each other 1,000 times in a
    second: every change counts, but the log gets one line of it, and the next
    line a second later says how many were held back."""
    clock = Clock()
    seat = DriverSeat(clock=clock)
    caplog.set_level("INFO", logger="tp-operator")
    seat.join(1, "page 1")
    seat.join(2, "page 2")
    caplog.clear()
    for i in range(1000):
        clock.t += 0.5e-3
        assert seat.take(2 if i % 2 == 0 else 1)
    assert seat.changes == 1001 and seat.driver == 1
    lines = [r.getMessage() for r in caplog.records if "took control" in r.getMessage()]
    assert lines == ["console: page 2 took control from page 1"]
    clock.t += SEAT_LOG_INTERVAL_S
    assert seat.take(2)
    last = caplog.records[-1].getMessage()
    assert last == "console: page 2 took control from page 1 (999 more like it held back)"
    # Other kinds of change are not held back by the flood of one kind.
    assert seat.leave(2) and "page 2, the driver, left" in caplog.records[-1].getMessage()


# -- which host a request may name ---------------------------------------------------------


def test_a_request_reaches_the_console_only_by_one_of_its_names() -> None:
    """DNS rebinding: a page of another site, its name pointed at the console's
    address, sends its own name as the host, and is refused; addresses, localhost,
    the bind address and the configured names reach it."""
    names = host_names("operator-host.lan", ("Console.Example.org",))
    for ok in ("127.0.0.1:8080", "127.0.0.1", "10.1.2.3:8080", "[::1]:8080", "[fe80::1]",
               "localhost:8080", "LOCALHOST", "localhost.:8080", "operator-host.lan:8080",
               "console.example.org", "CONSOLE.EXAMPLE.ORG.:443"):  # fmt: skip
        assert host_allowed(ok, names), ok
    for bad in ("evil.example", "evil.example:8080", "localhost.evil.example:8080",
                "127.0.0.1.evil.example", "sub.console.example.org", "", ":8080",
                "user@127.0.0.1", "127.0.0.1:8080/x", "[::1", "[zz]:80", "[1.2.3.4]",
                "::1", "a b"):  # fmt: skip
        assert not host_allowed(bad, names), bad
    assert not host_allowed("operator-host.lan", host_names("127.0.0.1", ()))


# -- the web source -----------------------------------------------------------------------


def test_web_source_drives_while_held_at_the_speed_step() -> None:
    clock = Clock()
    src = _web(clock)
    src.drive(1.0, 0.0)
    assert src.next(POSE) == (0.0, 0.0)  # nothing said it held nothing yet
    src.drive(0.0, 0.0)
    src.drive(1.0, -1.0)
    assert src.next(POSE) == (0.25, -0.25)  # step 1: half the limits
    src.step_speed(1)
    assert src.next(POSE) == (0.5, -0.5)
    src.step_speed(1)  # already the top step
    assert src.speeds == (0.5, 0.5) and src.step == 2
    for _ in range(5):
        src.step_speed(-1)
    assert src.step == 0 and src.next(POSE) == (0.125, -0.125)
    src.drive(0.5, 0.0)  # a stick half way
    assert src.next(POSE) == (0.0625, 0.0)
    src.drive(0.0, 0.0)  # released: zero at once
    assert src.next(POSE) == (0.0, 0.0)


def test_web_source_deadman_zeroes_a_silent_page_and_waits_for_a_release(
    caplog: pytest.LogCaptureFixture,
) -> None:
    clock = Clock()
    src = _web(clock)
    src.drive(0.0, 0.0)
    src.drive(1.0, 0.0)
    clock.t += 0.2  # within the deadman's timeout
    assert src.next(POSE) == (0.25, 0.0)
    clock.t += 0.06  # 0.26 s of silence
    assert src.next(POSE) == (0.0, 0.0)
    assert src.deadman_stops == 1
    assert "nothing from the driving page for 250 ms" in caplog.text
    src.drive(1.0, 0.0)  # the page is back, the key still held: no motion by itself
    assert src.next(POSE) == (0.0, 0.0) and src.waiting_for_release
    src.drive(0.0, 0.0)
    src.drive(1.0, 0.0)  # a fresh press
    assert src.next(POSE) == (0.25, 0.0) and not src.waiting_for_release
    clock.t += 10.0
    src.drive(0.0, 0.0)
    clock.t += 10.0  # a page holding nothing need not say so again
    assert src.next(POSE) == (0.0, 0.0) and src.deadman_stops == 1


def test_web_source_stop_needs_a_fresh_press() -> None:
    clock = Clock()
    src = _web(clock)
    src.drive(0.0, 0.0)
    src.drive(0.0, 1.0)
    src.stop()  # e.g. an e-stop while a key is held
    assert src.next(POSE) == (0.0, 0.0)
    src.drive(0.0, 1.0)  # the heartbeat of the held key
    assert src.next(POSE) == (0.0, 0.0)
    src.drive(0.0, 0.0)
    src.stop()  # a stop while nothing is held: the next press drives at once
    src.drive(0.0, 1.0)
    assert src.next(POSE) == (0.0, 0.25)
    src.stop(new_driver=True)  # what a new driver's page holds is not known
    src.drive(0.0, 1.0)
    assert src.next(POSE) == (0.0, 0.0)
    src.drive(0.0, 0.0)
    src.drive(0.0, 1.0)
    assert src.next(POSE) == (0.0, 0.25)


def test_estop_hold_pauses_a_path_and_a_clear_never_resumes_it_by_itself() -> None:
    cfg = parse_config({})
    path = make_source(cfg.operator, cfg.robot, cfg.operator.command_dt_s)
    assert isinstance(path, PathSource)
    hold = EStopHold(path)
    reference = make_source(cfg.operator, cfg.robot, cfg.operator.command_dt_s)
    expected = [reference.next(POSE) for _ in range(400)]
    got = [hold.next(POSE) for _ in range(200)]
    hold.engage()
    assert all(hold.next(POSE) == (0.0, 0.0) for _ in range(100))
    hold.clear()
    assert hold.state == "cleared" and hold.next(POSE) == (0.0, 0.0)
    hold.resume()
    got += [hold.next(POSE) for _ in range(200)]
    # The path goes on where it was paused, nothing of it skipped.
    assert got == expected
    assert any(v > 0 for v, _ in got)
    assert hold.name == "raster" and not hold.done


def test_estop_hold_of_a_web_source_runs_again_after_clear_but_waits_for_a_press() -> None:
    clock = Clock()
    src = _web(clock)
    hold = EStopHold(src)
    src.drive(0.0, 0.0)
    src.drive(1.0, 0.0)
    hold.engage()
    src.stop()
    assert hold.next(POSE) == (0.0, 0.0)
    hold.clear()
    src.stop()
    assert hold.state == "running"
    src.drive(1.0, 0.0)  # still held from before the e-stop
    assert hold.next(POSE) == (0.0, 0.0)
    src.drive(0.0, 0.0)
    src.drive(1.0, 0.0)
    assert hold.next(POSE) == (0.25, 0.0)


# -- the configuration --------------------------------------------------------------------


def test_split_bind() -> None:
    assert split_bind("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert split_bind("[::1]:0") == ("::1", 0)
    assert split_bind("localhost:65535") == ("localhost", 65535)
    for bad in ("8080", ":8080", "127.0.0.1:", "127.0.0.1:http", "h:70000", "a b:1", "[]:1"):
        with pytest.raises(ValueError):
            split_bind(bad)


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"bind": "localhost"}, "operator.ui.bind"),
        ({"bind": "127.0.0.1:99999"}, "operator.ui.bind"),
        ({"image_format": "png"}, "operator.ui.image_format"),
        ({"jpeg_quality": 0}, "operator.ui.jpeg_quality"),
        ({"deadman_timeout_s": 0.0}, "operator.ui.deadman_timeout_s"),
        ({"heartbeat_s": 0.3}, "operator.ui.heartbeat_s"),
        ({"speed_steps": []}, "operator.ui.speed_steps"),
        ({"speed_steps": [0.5, 0.25]}, "operator.ui.speed_steps"),
        ({"speed_steps": [0.5, 1.5]}, "operator.ui.speed_steps"),
        ({"start_step": 4}, "operator.ui.start_step"),
        ({"max_pages": 0}, "operator.ui.max_pages"),
        ({"enabled": "yes"}, "operator.ui.enabled"),
        ({"allowed_hosts": "console.example.org"}, "operator.ui.allowed_hosts"),
        ({"allowed_hosts": ["https://console.example.org"]}, "operator.ui.allowed_hosts"),
        ({"allowed_hosts": ["console.example.org:443"]}, "operator.ui.allowed_hosts"),
        ({"allowed_hosts": [""]}, "operator.ui.allowed_hosts"),
        ({"colour": "red"}, "operator.ui.colour"),
    ],
)
def test_bad_console_config_names_key_and_value(table: dict, key: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_config({"operator": {"ui": table}})
    msg = str(exc.value)
    assert msg.startswith(f"config error: {key} = ") and "\n" not in msg, msg


def test_the_console_is_on_when_asked_for_or_when_the_page_drives() -> None:
    assert not parse_config({}).operator.console
    assert parse_config({"operator": {"ui": {"enabled": True}}}).operator.console
    web = parse_config({"operator": {"source": "web"}})
    assert web.operator.console
    assert with_ui(parse_config({}), "web").operator.console
    enabled = parse_config({"operator": {"ui": {"enabled": True}}})
    assert not with_ui(enabled, "none").operator.console
    assert with_ui(web, None) is web
    with pytest.raises(ConfigError, match=r"operator\.source = 'web': drives from the console"):
        with_ui(web, "none")


# -- what a page is told ------------------------------------------------------------------


def _frame(cfg: RunConfig) -> DisplayFrame:
    poses = {"asekf": np.array([1.0, 2.0, 0.5]), "measured": np.array([0.9, 2.0, 0.5])}
    scalars = (("errors/asekf", 1.25), ("loss/downlink", math.nan), ("delays/uplink", 100.0))
    link = LinkStatus(alive=True, feedback_lost=False, feedback_age_s=0.004)
    cov = np.array([[1e-4, 1e-6], [1e-6, 2e-4]])
    return DisplayFrame(poses, cov, np.array([[1.0, 1.0]]), scalars, "", link)


def test_state_message_is_strict_json_with_nan_as_null(cfg: RunConfig) -> None:
    text = state_message(_frame(cfg), 1.5, (0.25, 0.0), {"drive": {"source": "web"}})
    m = json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))
    assert m["type"] == "state" and m["t"] == 1.5
    assert m["poses"]["asekf"] == [1.0, 2.0, 0.5]
    assert m["plots"]["loss/downlink"] is None
    assert m["plots"]["errors/asekf"] == 1.25
    assert m["link"] == {"alive": True, "feedback_lost": False, "feedback_age_ms": 4.0}
    assert m["cov"] == [1e-4, 1e-6, 2e-4] and m["people"] == [[1.0, 1.0]]
    assert m["drive"] == {"source": "web"} and m["cmd"] == [0.25, 0.0]
    assert len(text) < 1500  # small: 30 a second to every page


def test_hello_message_describes_the_room_robot_and_controls(cfg: RunConfig) -> None:
    m = json.loads(hello_message(cfg, "page 1"))
    assert m["page"] == "page 1"
    assert m["robot"]["max_linear_mps"] == cfg.robot.max_linear_mps
    assert len(m["room"]["boxes"]) == len(cfg.remote.room.boxes)
    assert m["speed_steps"] == list(cfg.operator.ui.speed_steps)
    assert m["heartbeat_s"] < m["deadman_timeout_s"]
    cfg2 = dataclasses.replace(cfg, remote=dataclasses.replace(cfg.remote, camera_width_px=80))
    assert json.loads(hello_message(cfg2, "p"))["camera"]["width_px"] == 80


# -- a key pressed goes out at once -------------------------------------------------------


def test_a_change_of_the_web_source_is_sent_at_once_off_the_command_clock() -> None:
    """A key pressed between command ticks goes out in the next tick, not at the
    next command tick; the clock's cadence is unchanged, and the estimators,
    driven by the commands as the robot applies them, still track the robot."""
    from test_operator_loop import EVERY, Harness, _config

    from operator_site.loop import TickInput

    h = Harness(_config(source="web"))
    web = h.loop.source
    assert isinstance(web, WebSource)
    web.drive(0.0, 0.0)
    h.run(103)  # ticks 0 to 102: zero at every command tick
    assert [c.linear for c in h.sent()] == [0.0] * 11
    web.drive(1.0, 0.0)  # pressed after tick 102

    def wake(command_now: bool) -> TickOutput:
        out = h.loop.advance(TickInput(command_now=command_now), h.now_ns)
        for c in out.commands:
            h.robot.send(c)
        h.outputs.append(out)
        return out

    out = wake(True)  # tick 103, no command tick
    assert out.prompt and [c.linear for c in out.commands] == [0.25]
    again = wake(True)  # the same instant: no new tick yet; kept for the next one
    assert not again.commands
    h.tick()  # tick 103 again for the robot's clock (nothing new for the loop)
    out = h.tick()  # tick 104: the pending change goes out
    assert out.prompt and [c.linear for c in out.commands] == [0.25]
    outs = h.run(3 * EVERY)
    assert not any(o.prompt for o in outs)
    sent_at = [i for i, o in enumerate(outs) if o.commands]
    assert np.all(np.diff(sent_at) == EVERY)  # the command clock is where it was
    # A change when a command tick is due anyway goes with that tick.
    while (h.loop.ticks % EVERY) != 0:
        h.tick()
    web.drive(0.0, 0.0)
    out = wake(True)
    assert not out.prompt and [c.linear for c in out.commands] == [0.0]
    h.run(300)
    asekf = h.loop.estimators["asekf"]
    assert np.hypot(*(asekf.x[:2] - h.truth[-1][:2])) < 0.005


def test_the_web_source_says_when_its_command_changes() -> None:
    clock = Clock()
    src = _web(clock)
    woken = []
    src.on_change = lambda: woken.append(1)
    src.drive(0.0, 0.0)
    assert not src.changed.is_set()  # zero was zero
    src.drive(1.0, 0.0)
    assert src.changed.is_set() and len(woken) == 1
    src.changed.clear()
    src.drive(1.0, 0.0)  # the heartbeat: nothing new
    assert not src.changed.is_set()
    src.step_speed(1)  # a faster step while held
    assert src.changed.is_set()
    src.changed.clear()
    src.stop()
    assert src.changed.is_set() and len(woken) == 2
