"""The console's server: HTTP and WebSocket (aiohttp) on an asyncio loop in a
thread of the operator process, and the hand-over from the control loop.

Decisions made here:

* Every request and every WebSocket must carry the run's token (a fresh
  ``secrets.token_urlsafe`` each run, printed in the console's address): in
  the query (``?token=``), or in the cookie the page gets with it, so that a
  reload works once the page has taken the token out of the address bar. No
  token: 401; a wrong one: 403; compared in constant time. A WebSocket from
  another origin is refused (403) even with the token. The token is all that
  guards the console: it listens on loopback unless told otherwise, and says
  once, at start, when it does not (docs/security.md).
* Before the token, the ``Host``: a request for a name that is not the
  console's (:func:`control.host_allowed`; DNS rebinding) is refused with 421,
  counted (``host_refused``) and warned about at most once a second.
* The control loop never waits for the console: :meth:`ConsoleServer.publish`
  only stores references to what the loop produced (immutable frames and
  image bytes) in slots that hold the newest of each, and wakes the server's
  loop at most once until it has run. The server builds each state's JSON
  (and JPEG, if asked for) once for all pages.
* Each page has its own writer and holds only the newest state and the newest
  image of each kind not yet sent: a slow page gets fewer frames, never a
  queue (its events are bounded too, :data:`EVENTS_KEPT`).
* A page's messages are checked (:func:`control.parse_message`); a refused
  one (malformed, from a watching page, over the rate limit) is dropped and
  counted in ``metrics.json`` under ``dropped_messages`` (topic ``console``),
  with a warning at most once a second. A zero drive command is never refused
  for the rate: a stop is always taken.
* The e-stop may be engaged from every page (stopping is always allowed);
  clearing it, driving, the speed and resuming a paused path are the
  driver's. A new driver, the driver leaving, an e-stop and its clear all
  stop the web source until the page has released everything
  (:class:`~operator_site.sources.WebSource`).
"""

from __future__ import annotations

import asyncio
import hmac
import io
import ipaddress
import logging
import secrets
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from typing import Any
from urllib.parse import urlsplit

from aiohttp import WebSocketError, WSCloseCode, WSMsgType, web

from operator_site.loop import DisplayFrame, Image, TickOutput
from operator_site.sources import EStopHold, WebSource
from operator_site.web.control import (
    IMAGE_KINDS,
    MAX_MESSAGE_BYTES,
    Drive,
    DriverSeat,
    EStopRequest,
    Resume,
    Speed,
    Take,
    event_message,
    hello_message,
    host_allowed,
    host_names,
    parse_message,
    role_message,
    state_message,
)
from tp_common.config import ConfigError, RunConfig
from tp_common.ratelimit import LogThrottle, TokenBucket
from tp_common.wire import BadMessages, RemoteStats, WireError

log = logging.getLogger("tp-operator")

#: The page's files, served from memory under these paths.
STATIC_FILES = {
    "/": ("index.html", "text/html"),
    "/console.js": ("console.js", "text/javascript"),
    "/console.css": ("console.css", "text/css"),
}
#: Events kept for a page that has not taken them yet.
EVENTS_KEPT = 64
#: A page's messages: sustained rate (a second) and burst. A page sends about
#: 20 a second while driving (its heartbeat) and one per key change.
MESSAGES_PER_S = 100.0
MESSAGES_BURST = 50.0
#: WebSocket pings (s): a page that does not answer within half of it is closed.
PING_INTERVAL_S = 5.0
#: How long the server may take to come up or to go down (s).
START_TIMEOUT_S = 10.0
STOP_TIMEOUT_S = 5.0
#: How long the pages are given to answer the server's close (s).
CLOSE_TIMEOUT_S = 1.0
#: At most one log line of each kind a page can cause this often (s): a token
#: holder cannot flood the operator's log (the counts say how many there were).
LOG_INTERVAL_S = 1.0
#: Headers of every response: nothing from elsewhere, no framing, no token in
#: a Referer (the rerun link leaves the page), nothing cached.
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' blob: data:; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'",
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}


def _load_static() -> dict[str, tuple[bytes, str]]:
    """The page's files by path, read from the package."""
    root = resources.files("operator_site.web").joinpath("static")
    return {path: (root.joinpath(name).read_bytes(), ctype)
            for path, (name, ctype) in STATIC_FILES.items()}  # fmt: skip


def _frame_error(exc: BaseException | None) -> str:
    """Why a page's WebSocket frame was refused, for the counts."""
    if isinstance(exc, WebSocketError) and exc.code == WSCloseCode.MESSAGE_TOO_BIG:
        return "message too long"
    return "bad WebSocket frame"


def _loopback(host: str) -> bool:
    """Whether the address ``host`` a socket is bound to is a loopback one."""
    try:
        return ipaddress.ip_address(host.split("%")[0]).is_loopback
    except ValueError:
        return False


def _resolve(future: asyncio.Future[None]) -> None:
    if not future.done():
        future.set_result(None)


@dataclass
class _Page:
    """One connected page: its socket and what it has not been sent yet."""

    id: int
    name: str
    ws: web.WebSocketResponse
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    texts: deque[str] = field(default_factory=lambda: deque(maxlen=EVENTS_KEPT))
    role: str | None = None
    state: str | None = None
    images: dict[int, bytes] = field(default_factory=dict)
    bucket: TokenBucket = field(default_factory=lambda: TokenBucket(MESSAGES_PER_S, MESSAGES_BURST))


class ConsoleServer:
    """The browser console of one operator run.

    Parameters
    ----------
    cfg : the run (``[operator.ui]``, the room, the robot, the camera).
    estop : publishes an e-stop message (``True``: engage; ``False``: clear).
    bad : where refused page messages are counted.
    """

    def __init__(self, cfg: RunConfig, estop: Callable[[bool], None], bad: BadMessages) -> None:
        self.cfg = cfg
        self._ui = cfg.operator.ui
        self._estop = estop
        self._bad = bad
        self.token = secrets.token_urlsafe(16)
        self.url = ""
        self.viewer_url = ""
        self._static = _load_static()
        self._cookie = "tp_console"
        self._hosts = host_names(self._ui.host, self._ui.allowed_hosts)
        self._lines = LogThrottle(log, LOG_INTERVAL_S)
        self._seat = DriverSeat()
        self._pages: dict[int, _Page] = {}
        self._next_page = 1
        self._hold: EStopHold | None = None
        self._web: WebSource | None = None
        self._engaged = False
        # The slots the control loop fills (newest only) and what was sent of them.
        self._frame: tuple[DisplayFrame, float, tuple[float, float]] | None = None
        self._images: dict[str, Image] = {}
        self._events: deque[tuple[str, str]] = deque(maxlen=EVENTS_KEPT)
        self._kicked = False
        self._sent_frame: object = None
        self._sent_images: dict[str, Image] = {}
        self._cmd = (0.0, 0.0)
        self._robot: tuple[RemoteStats, float] | None = None
        self.counts = {"pages": 0, "estop_engaged": 0, "estop_cleared": 0, "states_sent": 0,
                       "host_refused": 0}  # fmt: skip
        self._aio: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Future[None] | None = None
        self._started = threading.Event()
        self._error: OSError | None = None
        self._thread = threading.Thread(target=self._main, name="console", daemon=True)

    # -- what the operator's main thread calls ---------------------------------------

    def start(self) -> str:
        """Listen and serve; the console's address with its token.

        Raises
        ------
        ConfigError
            When ``[operator.ui] bind`` cannot be listened on.
        """
        self._thread.start()
        if not self._started.wait(START_TIMEOUT_S):
            raise ConfigError("operator.ui.bind", self._ui.bind, "the server did not start")
        if self._error is not None:
            reason = self._error.strerror or str(self._error)
            raise ConfigError("operator.ui.bind", self._ui.bind, f"cannot listen ({reason})")
        return self.url

    def attach(self, source: EStopHold) -> None:
        """The command source the console holds with its e-stop (and drives, if it
        is a web source); an e-stop engaged before is applied to it at once."""
        self._web = source.inner if isinstance(source.inner, WebSource) else None
        if self._engaged:
            source.engage()
        self._hold = source

    def publish(self, out: TickOutput) -> None:
        """Hand what a wake-up of the control loop drew to the pages (never blocks)."""
        if out.commands:
            c = out.commands[-1]
            self._cmd = (c.linear, c.angular)
        if not self._pages:
            return
        new = False
        if out.frame is not None:
            self._frame = (out.frame, out.t_s, self._cmd)
            new = True
        if out.image is not None:
            self._images[out.image.entity] = out.image
            new = True
        for e in out.events:
            self._events.append((e.text, e.level))
            new = True
        aio = self._aio
        if new and not self._kicked and aio is not None and not aio.is_closed():
            self._kicked = True
            try:
                aio.call_soon_threadsafe(self._fanout)
            except RuntimeError:  # the server's loop closed meanwhile: nobody to tell
                pass

    def note_robot(self, stats: RemoteStats) -> None:
        """The robot's stats arrived (a Zenoh thread): its e-stop, its watchdog."""
        self._robot = (stats, time.monotonic())

    def summary(self) -> dict[str, int]:
        """The console's counts for metrics.json."""
        web_source = self._web
        return {
            **self.counts,
            "driver_changes": self._seat.changes,
            "deadman_stops": web_source.deadman_stops if web_source is not None else 0,
        }

    def close(self) -> None:
        """Close every page and stop the server."""
        aio, stop = self._aio, self._stop
        if aio is not None and stop is not None and not aio.is_closed():
            aio.call_soon_threadsafe(_resolve, stop)
        self._thread.join(STOP_TIMEOUT_S)

    # -- the server's thread --------------------------------------------------------

    def _main(self) -> None:
        aio = asyncio.new_event_loop()
        asyncio.set_event_loop(aio)
        try:
            aio.run_until_complete(self._serve(aio))
        except OSError as exc:
            self._error = exc
            self._started.set()
        finally:
            aio.close()

    async def _serve(self, aio: asyncio.AbstractEventLoop) -> None:
        app = web.Application(
            middlewares=[self._host, self._auth], client_max_size=MAX_MESSAGE_BYTES
        )
        app.router.add_get("/ws", self._socket)
        for path in STATIC_FILES:
            app.router.add_get(path, self._file)
        app.on_response_prepare.append(self._headers)
        runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await runner.setup()
        try:
            await web.TCPSite(runner, self._ui.host, self._ui.port).start()
            host, port = runner.addresses[0][:2]
            exposed = [a[0] for a in runner.addresses if not _loopback(a[0])]
            if exposed:
                log.warning(
                    "console: listening on %s, not on loopback: plain HTTP, the token "
                    "crosses that network in clear; keep it on loopback and use an SSH "
                    "tunnel or a TLS proxy (docs/security.md)", ", ".join(exposed),
                )  # fmt: skip
            shown = f"[{host}]" if ":" in host else host
            self.url = f"http://{shown}:{port}/?token={self.token}"
            # Browsers keep cookies per host, not per port: one name per console.
            self._cookie = f"tp_console_{port}"
            self._stop = aio.create_future()
            self._aio = aio
            self._started.set()
            await self._stop
            closing = [p.ws.close(code=WSCloseCode.GOING_AWAY, message=b"the operator stopped")
                       for p in self._pages.values()]  # fmt: skip
            if closing:  # each waits for its page's answer, a while at most
                await asyncio.wait([asyncio.ensure_future(c) for c in closing],
                                   timeout=CLOSE_TIMEOUT_S)  # fmt: skip
        finally:
            await runner.cleanup()

    @web.middleware
    async def _host(self, request: web.Request, handler: Any) -> web.StreamResponse:
        host = request.host
        if not host_allowed(host, self._hosts):
            self.counts["host_refused"] += 1
            self._lines.log(
                logging.WARNING, "host", time.monotonic(),
                "console: refused a request for host %r from %s: not a name of this console "
                "([operator.ui] allowed_hosts)", host[:100], request.remote,
            )  # fmt: skip
            raise web.HTTPMisdirectedRequest(text="not a name of this console\n")
        return await handler(request)

    @web.middleware
    async def _auth(self, request: web.Request, handler: Any) -> web.StreamResponse:
        given = request.query.get("token") or request.cookies.get(self._cookie)
        if not given:
            raise web.HTTPUnauthorized(text="the console's token is missing\n")
        if not hmac.compare_digest(given.encode(), self.token.encode()):
            raise web.HTTPForbidden(text="wrong token\n")
        return await handler(request)

    async def _headers(self, _request: web.Request, response: web.StreamResponse) -> None:
        response.headers.update(SECURITY_HEADERS)

    async def _file(self, request: web.Request) -> web.Response:
        body, ctype = self._static[request.path]
        response = web.Response(body=body, content_type=ctype)
        if request.path == "/":
            response.set_cookie(self._cookie, self.token, httponly=True, samesite="Strict")
        return response

    async def _socket(self, request: web.Request) -> web.StreamResponse:
        origin = request.headers.get("Origin")
        if origin is not None and urlsplit(origin).netloc != request.host:
            raise web.HTTPForbidden(text="WebSocket from another origin\n")
        if len(self._pages) >= self.cfg.operator.ui.max_pages:
            raise web.HTTPServiceUnavailable(text="too many console pages open\n")
        # Pings find a page whose link died without closing (its seat is freed).
        ws = web.WebSocketResponse(
            max_msg_size=MAX_MESSAGE_BYTES, compress=False, heartbeat=PING_INTERVAL_S
        )
        await ws.prepare(request)
        page = _Page(self._next_page, f"page {self._next_page} ({request.remote})", ws)
        self._next_page += 1
        self._pages[page.id] = page
        self.counts["pages"] += 1
        drives = self._seat.join(page.id, page.name)
        if drives:
            self._stop_web(new_driver=True)
        await ws.send_str(hello_message(self.cfg, page.name))
        self._roles()
        self._event(f"{page.name} connected: {'drives' if drives else 'watches'}")
        writer = asyncio.ensure_future(self._write(page))
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    self._on_text(page, msg.data)
                elif msg.type == WSMsgType.BINARY:
                    self._bad.drop("console", "binary message")
                elif msg.type == WSMsgType.ERROR:  # e.g. too long: aiohttp closes the socket
                    self._bad.drop("console", _frame_error(ws.exception()))
        finally:
            writer.cancel()
            del self._pages[page.id]
            left = f"{page.name} left"
            if self._seat.leave(page.id):
                self._stop_web(new_driver=True)
                left += ": nobody drives"
            self._roles()
            self._event(left)
        return ws

    async def _write(self, page: _Page) -> None:
        """Send a page what it has not been sent, newest first dropped last."""
        ws = page.ws
        try:
            while not ws.closed:
                await page.wake.wait()
                page.wake.clear()
                if page.role is not None:
                    text, page.role = page.role, None
                    await ws.send_str(text)
                while page.texts:
                    await ws.send_str(page.texts.popleft())
                if page.state is not None:
                    text, page.state = page.state, None
                    await ws.send_str(text)
                while page.images:
                    await ws.send_bytes(page.images.pop(next(iter(page.images))))
        except (ConnectionError, RuntimeError):
            pass  # the page went away; its reader ends the connection

    # -- the server's side of the hand-over -------------------------------------------

    def _fanout(self) -> None:
        """Give every page the newest state, images and events (the server's thread)."""
        self._kicked = False
        pages = list(self._pages.values())
        state = None
        slot = self._frame
        if slot is not None and slot is not self._sent_frame:
            self._sent_frame = slot
            frame, t_s, cmd = slot
            extra = {
                "drive": self._drive_state(),
                "robot": self._robot_state(),
                "viewer_url": self.viewer_url,
            }
            state = state_message(frame, t_s, cmd, extra)
            self.counts["states_sent"] += 1
        images = {}
        for entity, im in list(self._images.items()):
            if self._sent_images.get(entity) is not im:
                self._sent_images[entity] = im
                images[IMAGE_KINDS[entity]] = self._encode(im)
        events = []
        while self._events:
            events.append(event_message(*self._events.popleft()))
        for page in pages:
            if state is not None:
                page.state = state
            page.images.update(images)
            page.texts.extend(events)
            page.wake.set()

    def _encode(self, im: Image) -> bytes:
        """An image as a binary frame: kind (1 byte), width and height (2 bytes
        each, little-endian), then raw RGB rows or a JPEG file."""
        head = struct.pack("<BHH", IMAGE_KINDS[im.entity], im.width, im.height)
        if self._ui.image_format == "raw":
            return head + im.rgb
        from PIL import Image as PILImage  # only when JPEG is asked for

        buf = io.BytesIO()
        PILImage.frombytes("RGB", (im.width, im.height), im.rgb).save(
            buf, "JPEG", quality=self._ui.jpeg_quality
        )
        return head + buf.getvalue()

    def _drive_state(self) -> dict[str, Any]:
        hold, web_source = self._hold, self._web
        out: dict[str, Any] = {
            "source": hold.name if hold is not None else "",
            "hold": hold.state if hold is not None else ("engaged" if self._engaged else "running"),
            "driver": self._seat.name(self._seat.driver),
        }
        if web_source is not None:
            v, w = web_source.speeds
            out.update(step=web_source.step, linear_mps=v, angular_radps=w,
                       waiting_release=web_source.waiting_for_release)  # fmt: skip
        return out

    def _robot_state(self) -> dict[str, Any] | None:
        got = self._robot
        if got is None:
            return None
        stats, at = got
        return {
            "estop_latched": stats.estop_latched,
            "watchdog_trips": stats.watchdog_trips,
            "age_s": round(time.monotonic() - at, 2),
        }

    def _roles(self) -> None:
        n = len(self._pages)
        for page in self._pages.values():
            page.role = role_message(page.id, self._seat, n)
            page.wake.set()

    def _event(self, text: str, level: str = "INFO") -> None:
        """A console event for every page's log (the server's thread)."""
        msg = event_message(text, level)
        for page in self._pages.values():
            page.texts.append(msg)
            page.wake.set()

    def _stop_web(self, *, new_driver: bool = False) -> None:
        if self._web is not None:
            self._web.stop(new_driver=new_driver)

    def _on_text(self, page: _Page, data: str) -> None:
        try:
            msg = parse_message(data)
        except WireError as exc:
            self._bad.drop("console", exc.reason)
            return
        stop = isinstance(msg, Drive) and msg.linear == 0.0 and msg.angular == 0.0
        if not page.bucket.take(time.monotonic()) and not stop:
            self._bad.drop("console", "over the rate limit")
            return
        driving = self._seat.driver == page.id
        if isinstance(msg, EStopRequest):
            if msg.engage or driving:
                self._set_estop(page, msg.engage)
            else:
                self._bad.drop("console", "e-stop clear from a watching page")
        elif isinstance(msg, Take):
            if self._seat.take(page.id):
                self._stop_web(new_driver=True)
                self._roles()
                self._event(f"{page.name} took control")
        elif not driving:
            self._bad.drop("console", "a control from a watching page")
        elif isinstance(msg, Drive | Speed):
            if self._web is None:
                self._bad.drop("console", "driving, but the source is not the console")
            elif isinstance(msg, Drive):
                self._web.drive(msg.linear, msg.angular)
            else:
                self._web.step_speed(msg.delta)
        elif isinstance(msg, Resume) and self._hold is not None:
            self._hold.resume()
            self._lines.log(logging.INFO, "resume", time.monotonic(),
                            "console: %s resumed the %s source", page.name,
                            self._hold.name)  # fmt: skip

    def _set_estop(self, page: _Page, engage: bool) -> None:
        """Engage or clear the e-stop for ``page``: the message out, the source
        held or released (and stopped either way), the count, the logs."""
        self._estop(engage)
        self._engaged = engage
        if self._hold is not None and engage:
            self._hold.engage()
        elif self._hold is not None:
            self._hold.clear()
        self._stop_web()
        self.counts["estop_engaged" if engage else "estop_cleared"] += 1
        what = "ENGAGED" if engage else "cleared"
        self._lines.log(logging.WARNING, f"e-stop {what}", time.monotonic(),
                        "console: e-stop %s by %s", what, page.name)  # fmt: skip
        after = "" if engage else ": press a key to drive again"
        self._event(f"e-stop {what} by {page.name}{after}", "WARN" if engage else "INFO")


__all__ = ["ConsoleServer"]
