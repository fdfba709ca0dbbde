"""The console's server in this process on a free loopback port, with aiohttp's
own client as the page: the token on every request, one driver at a time, the
e-stop's rules, what a page receives, and a page that reads nothing."""

from __future__ import annotations

import asyncio
import dataclasses
import io
import json
import logging
import struct
import time
from collections.abc import Iterator
from typing import Any

import aiohttp
import numpy as np
import pytest

from operator_site.loop import DisplayFrame, Event, Image, LinkStatus, TickOutput
from operator_site.sources import EStopHold, WebSource
from operator_site.web.server import EVENTS_KEPT, ConsoleServer
from tp_common.config import ConfigError, RunConfig, parse_config
from tp_common.session import free_port
from tp_common.wire import BadMessages, CmdVel

W, H = 160, 120


def _cfg(**ui: Any) -> RunConfig:
    return parse_config({"operator": {"source": "web", "ui": {"bind": "127.0.0.1:0", **ui}}})


class Estops(list[bool]):
    """The e-stop messages the console asked for (True: engage)."""

    def send(self, engage: bool) -> None:
        self.append(engage)


@pytest.fixture
def console() -> Iterator[tuple[ConsoleServer, Estops, BadMessages, EStopHold]]:
    estops = Estops()
    bad = BadMessages(logging.getLogger("test-console"))
    server = ConsoleServer(_cfg(), estops.send, bad)
    server.start()
    hold = EStopHold(WebSource(0.5, 0.5, (0.25, 0.5, 1.0), 1, 0.25))
    server.attach(hold)
    try:
        yield server, estops, bad, hold
    finally:
        server.close()


def ws_url(url: str) -> str:
    """The console's WebSocket address, with the token, from its address."""
    return url.replace("http", "ws", 1).replace("/?", "/ws?")


def _base(server: ConsoleServer) -> str:
    return server.url.split("?")[0]


def _output(rgb: bytes | None = None, events: tuple[Event, ...] = ()) -> TickOutput:
    poses = {"asekf": np.array([0.5, 0.25, 0.1]), "measured": np.array([0.4, 0.25, 0.1])}
    frame = DisplayFrame(poses, np.eye(2) * 1e-4, None, (("delays/uplink", 12.0),), "",
                         LinkStatus(True, False, 0.003))  # fmt: skip
    image = Image("camera/delayed", rgb, W, H) if rgb is not None else None
    cmd = CmdVel(7, time.time_ns(), 0.25, 0.0, "op")
    return TickOutput((cmd,), 1.0, 1, events, frame, image, None, False)


async def _receive(
    ws: aiohttp.ClientWebSocketResponse, kind: str, timeout_s: float = 5.0, **where: Any
) -> Any:
    """The next message of ``kind`` ("image" for a binary one) whose fields are
    as ``where`` says."""
    deadline = time.monotonic() + timeout_s
    while True:
        msg = await ws.receive(timeout=max(0.01, deadline - time.monotonic()))
        if msg.type == aiohttp.WSMsgType.BINARY and kind == "image":
            return msg.data
        if msg.type == aiohttp.WSMsgType.TEXT:
            m = json.loads(msg.data)
            if m["type"] == kind and all(m.get(k) == v for k, v in where.items()):
                return m
        if msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED):
            raise AssertionError(f"closed while waiting for {kind}")


def test_every_request_without_the_token_is_refused(console) -> None:
    server = console[0]
    base = _base(server)

    async def go() -> None:
        # unsafe: a jar that keeps cookies of an IP address, as browsers do.
        async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as s:
            for path in ("", "console.js", "console.css", "ws", "nothing"):
                async with s.get(base + path) as r:
                    assert r.status == 401, path
                async with s.get(base + path, params={"token": server.token + "x"}) as r:
                    assert r.status == 403, path
            with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
                await s.ws_connect(base + "ws")
            assert exc.value.status == 401
            with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
                await s.ws_connect(base + "ws", params={"token": "é" * 22})
            assert exc.value.status == 403
            # Even with the token, a WebSocket opened by another site's page.
            with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
                await s.ws_connect(base + "ws", params={"token": server.token},
                                   origin="http://evil.example")  # fmt: skip
            assert exc.value.status == 403
            async with s.get(server.url) as r:
                assert r.status == 200
                assert "Operator console" in await r.text()
                assert "default-src 'self'" in r.headers["Content-Security-Policy"]
                assert r.headers["Referrer-Policy"] == "no-referrer"
            # The page's cookie lets its files and a reload in without the query.
            async with s.get(base + "console.js") as r:
                assert r.status == 200 and r.content_type == "text/javascript"
            async with s.get(base) as r:
                assert r.status == 200

    asyncio.run(go())


def test_one_driver_and_the_estop_rules(console, caplog: pytest.LogCaptureFixture) -> None:
    server, estops, bad, hold = console
    web = hold.inner
    assert isinstance(web, WebSource)
    caplog.set_level("INFO", logger="tp-operator")
    url = ws_url(server.url)

    async def go() -> None:
        async with aiohttp.ClientSession() as s:
            a = await s.ws_connect(url)
            assert (await _receive(a, "hello"))["source"] == "web"
            assert (await _receive(a, "role"))["driving"] is True
            b = await s.ws_connect(url)
            role_b = await _receive(b, "role")
            assert role_b["driving"] is False and role_b["driver"].startswith("page 1")
            await a.send_json({"type": "drive", "linear": 0, "angular": 0})
            await a.send_json({"type": "drive", "linear": 1, "angular": 0})
            await b.send_json({"type": "drive", "linear": -1, "angular": 0})  # refused
            await b.send_json({"type": "speed", "delta": 1})  # refused
            await asyncio.sleep(0.1)
            assert web.next(np.zeros(3)) == (0.25, 0.0)
            # Any page may stop the robot; only the driver may clear.
            await b.send_json({"type": "estop", "engage": True})
            await asyncio.sleep(0.1)
            assert estops == [True] and hold.state == "engaged"
            assert hold.next(np.zeros(3)) == (0.0, 0.0)
            await b.send_json({"type": "estop", "engage": False})
            await asyncio.sleep(0.1)
            assert estops == [True] and hold.state == "engaged"
            await a.send_json({"type": "estop", "engage": False})
            await asyncio.sleep(0.1)
            assert estops == [True, False] and hold.state == "running"
            await a.send_json({"type": "drive", "linear": 1, "angular": 0})  # still held
            await asyncio.sleep(0.1)
            assert hold.next(np.zeros(3)) == (0.0, 0.0)
            # The watcher takes control: the old driver's keys count no more.
            await b.send_json({"type": "take"})
            await _receive(b, "role", driving=True)
            await _receive(a, "role", driving=False)
            await a.send_json({"type": "drive", "linear": 0, "angular": 0})
            await a.send_json({"type": "drive", "linear": 1, "angular": 0})
            await b.send_json({"type": "drive", "linear": 0, "angular": 0})
            await b.send_json({"type": "drive", "linear": 0, "angular": 1})
            await asyncio.sleep(0.1)
            assert web.next(np.zeros(3)) == (0.0, 0.25)
            # The driver's page goes: zero at once, nobody drives.
            await b.close()
            await _receive(a, "role", driving=False, driver="nobody")
            assert web.next(np.zeros(3)) == (0.0, 0.0)
            await a.close()

    asyncio.run(go())
    counts = bad.summary()
    assert counts["console: a control from a watching page"] == 4
    assert counts["console: e-stop clear from a watching page"] == 1
    text = caplog.text
    assert "took control from page 1" in text and "e-stop ENGAGED by page 2" in text
    assert server.summary()["driver_changes"] == 3


def test_bad_messages_are_dropped_and_counted_and_the_page_goes_on(console) -> None:
    server, _, bad, hold = console
    url = ws_url(server.url)

    async def go() -> None:
        async with aiohttp.ClientSession() as s:
            a = await s.ws_connect(url)
            await _receive(a, "role")
            for text in ("{", "[]", '{"type":"drive","linear":9,"angular":0}',
                         '{"type":"drive","linear":NaN,"angular":0}'):  # fmt: skip
                await a.send_str(text)
            await a.send_bytes(b"\x00\x01")
            for _ in range(200):  # a flood: the rate limit drops most
                await a.send_json({"type": "speed", "delta": 1})
            await a.send_json({"type": "drive", "linear": 0, "angular": 0})  # a stop is taken
            await asyncio.sleep(0.2)
            server.publish(_output())
            assert (await _receive(a, "state"))["drive"]["step"] == 2
            await a.send_str("x" * 5000)  # over the size limit: the server closes
            msg = await a.receive(timeout=5)
            assert msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED)
            b = await s.ws_connect(url)  # the console still serves
            assert (await _receive(b, "role"))["driving"] is True
            await b.close()

    asyncio.run(go())
    counts = bad.summary()
    assert counts["console: not JSON"] == 1
    assert counts["console: not a JSON object"] == 1
    assert counts["console: linear is not in [-1, 1]"] == 2
    assert counts["console: binary message"] == 1
    assert counts["console: over the rate limit"] >= 100
    assert counts["console: message too long"] == 1
    assert hold.state == "running"


@pytest.mark.parametrize("image_format", ["raw", "jpeg"])
def test_a_page_receives_state_images_and_events(image_format: str) -> None:
    estops = Estops()
    server = ConsoleServer(_cfg(image_format=image_format), estops.send,
                           BadMessages(logging.getLogger("t")))  # fmt: skip
    server.start()
    server.attach(EStopHold(WebSource(0.5, 0.5, (0.5,), 0, 0.25)))
    url = ws_url(server.url)
    rgb = bytes(np.tile(np.arange(W, dtype=np.uint8), (H, 3, 1)).transpose(0, 2, 1).tobytes())

    async def go() -> None:
        async with aiohttp.ClientSession() as s:
            a = await s.ws_connect(url)
            await _receive(a, "role")
            server.publish(_output(rgb, (Event("feedback lost: no pose for 60 ms"),)))
            joined = await _receive(a, "event")
            assert joined["text"] == "page 1 (127.0.0.1) connected: drives"
            event = await _receive(a, "event")
            assert event == {"type": "event", "text": "feedback lost: no pose for 60 ms",
                             "level": "WARN"}  # fmt: skip
            state = await _receive(a, "state")
            assert state["poses"]["asekf"] == [0.5, 0.25, 0.1] and state["cmd"] == [0.25, 0.0]
            assert state["drive"]["source"] == "web" and state["drive"]["waiting_release"]
            blob = await _receive(a, "image")
            kind, w, h = struct.unpack("<BHH", blob[:5])
            assert (kind, w, h) == (1, W, H)
            if image_format == "raw":
                assert blob[5:] == rgb
            else:
                from PIL import Image as PILImage

                got = np.asarray(PILImage.open(io.BytesIO(blob[5:])).convert("RGB"))
                want = np.frombuffer(rgb, dtype=np.uint8).reshape(H, W, 3)
                assert np.mean(np.abs(got.astype(int) - want)) < 3.0
                assert len(blob) < len(rgb) / 4
            await a.close()

    try:
        asyncio.run(go())
    finally:
        server.close()


def test_a_page_that_reads_nothing_never_makes_a_queue(console) -> None:
    """The control loop hands 600 frames, images and events to a page that
    never reads: the publishing never waits, and the page holds at most the
    newest state, one image of each kind and the newest events."""
    server = console[0]
    url = ws_url(server.url)
    rgb = bytes(W * H * 3)

    async def go() -> None:
        async with aiohttp.ClientSession() as s:
            a = await s.ws_connect(url)
            await asyncio.sleep(0.2)
            worst = 0.0
            for i in range(600):
                t0 = time.perf_counter()
                server.publish(_output(rgb, (Event(f"event {i}"),)))
                worst = max(worst, time.perf_counter() - t0)
                await asyncio.sleep(0.001)
            await asyncio.sleep(0.5)
            (page,) = server._pages.values()
            assert len(page.images) <= 1 and len(page.texts) <= EVENTS_KEPT
            assert worst < 0.05, worst  # no waiting on the page (a slow one would take seconds)
            await a.close()

    asyncio.run(go())


def test_a_port_in_use_is_a_one_line_config_error() -> None:
    import socket

    port = free_port()
    with socket.socket() as held:
        held.bind(("127.0.0.1", port))
        held.listen()
        cfg = parse_config({"operator": {"ui": {"bind": f"127.0.0.1:{port}"}}})
        server = ConsoleServer(cfg, Estops().send, BadMessages(logging.getLogger("t")))
        with pytest.raises(ConfigError) as exc:
            server.start()
    assert str(exc.value).startswith(f"config error: operator.ui.bind = '127.0.0.1:{port}': "
                                     "cannot listen (")  # fmt: skip


def test_closing_the_console_closes_the_pages(console) -> None:
    server = console[0]
    url = ws_url(server.url)

    async def go() -> int | None:
        async with aiohttp.ClientSession() as s:
            a = await s.ws_connect(url)
            await _receive(a, "role")
            closing = asyncio.get_running_loop().run_in_executor(None, server.close)
            closed = (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED)
            while (await a.receive(timeout=5)).type not in closed:
                pass
            await closing
            return a.close_code

    assert asyncio.run(go()) == 1001
    assert dataclasses.is_dataclass(_cfg().operator.ui)


def _port(server: ConsoleServer) -> int:
    return int(_base(server).rstrip("/").rsplit(":", 1)[1])


def test_a_request_for_a_name_not_the_consoles_is_refused_and_counted(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """DNS rebinding: a page of another site whose name now points at 127.0.0.1
    sends its own name as the host. Refused with 421, token or not, and counted;
    the warning is not repeated for each. Addresses, localhost and the
    configured names (a TLS proxy's) reach the console."""
    caplog.set_level("WARNING", logger="tp-operator")
    cfg = _cfg(allowed_hosts=["console.example.org"])
    server = ConsoleServer(cfg, Estops().send, BadMessages(logging.getLogger("test-console")))
    server.start()
    port = _port(server)
    ws = ws_url(server.url)

    async def go() -> None:
        async with aiohttp.ClientSession() as s:
            for host in ("evil.example", f"evil.example:{port}", f"localhost.evil.example:{port}"):
                async with s.get(server.url, headers={"Host": host}) as r:
                    assert r.status == 421, host
                async with s.get(_base(server), headers={"Host": host}) as r:  # no token
                    assert r.status == 421, host
                with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
                    await s.ws_connect(ws, headers={"Host": host}, origin=f"http://{host}")
                assert exc.value.status == 421
            for host in (f"localhost:{port}", f"127.0.0.1:{port}", "console.example.org"):
                async with s.get(server.url, headers={"Host": host}) as r:
                    assert r.status == 200, host
            # Through a TLS proxy of that name: the page's WebSocket is let in.
            page = await s.ws_connect(ws, headers={"Host": "console.example.org"},
                                      origin="https://console.example.org")  # fmt: skip
            assert (await _receive(page, "hello"))["type"] == "hello"
            await page.close()

    t0 = time.monotonic()
    try:
        asyncio.run(go())
    finally:
        server.close()
    assert server.summary()["host_refused"] == 9
    lines = [r for r in caplog.records if "refused a request for host" in r.getMessage()]
    assert 1 <= len(lines) <= 1 + (time.monotonic() - t0), [r.getMessage() for r in lines]


@pytest.mark.parametrize(("bind", "warned"), [("0.0.0.0:0", True), ("127.0.0.1:0", False)])
def test_a_console_off_loopback_says_so_once_at_start(
    caplog: pytest.LogCaptureFixture, bind: str, warned: bool
) -> None:
    caplog.set_level("WARNING", logger="tp-operator")
    server = ConsoleServer(_cfg(bind=bind), Estops().send, BadMessages(logging.getLogger("t")))
    server.start()
    server.close()
    lines = [r.getMessage() for r in caplog.records if "not on loopback" in r.getMessage()]
    assert len(lines) == (1 if warned else 0), lines
    if warned:
        assert lines[0].startswith("console: listening on 0.0.0.0, not on loopback: plain HTTP")


def test_a_token_holder_cannot_flood_the_log(console, caplog: pytest.LogCaptureFixture) -> None:
    """Two pages take control from each other, and engage the e-stop, as fast as
    their rate limit lets them: every change is counted, the log gets at most a
    line of each kind a second."""
    server = console[0]
    caplog.set_level("INFO", logger="tp-operator")
    url = ws_url(server.url)

    async def go() -> None:
        async with aiohttp.ClientSession() as s:
            a = await s.ws_connect(url)
            await _receive(a, "role", driving=True)
            b = await s.ws_connect(url)
            await _receive(b, "role", driving=False)
            for _ in range(20):
                await b.send_json({"type": "take"})
                await _receive(b, "role", driving=True)
                await a.send_json({"type": "take"})
                await _receive(a, "role", driving=True)
            for _ in range(40):
                await b.send_json({"type": "estop", "engage": True})
            await asyncio.sleep(0.2)
            await a.close()
            await b.close()

    t0 = time.monotonic()
    asyncio.run(go())
    allowed = 2 + (time.monotonic() - t0)  # a line of each kind a second, and the first
    texts = [r.getMessage() for r in caplog.records]
    took = [t for t in texts if "took control" in t]
    engaged = [t for t in texts if "e-stop ENGAGED by" in t]
    summary = server.summary()
    # The first page, 40 takes, the driver leaving.
    assert summary["driver_changes"] == 42 and summary["estop_engaged"] >= 20, summary
    assert 1 <= len(took) <= allowed and 1 <= len(engaged) <= allowed, (took, engaged)
