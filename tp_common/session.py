"""Zenoh session set-up, in one place for every process.

Default topology on one host: the channel listens on ``[zenoh] endpoint``
(loopback); the remote and operator sites connect to it and listen on an
ephemeral loopback port so that Zenoh's gossip can join them directly (for the
ground truth and liveliness, which never pass through the channel). Multicast
scouting is always off unless a ``--zenoh-config`` file turns it on: two runs on
one LAN must never see each other.

Router topology (``tp-router``, see ``docs/deploy.md``): the router listens on
``[zenoh] endpoint`` and every process in client mode connects to it and listens
nowhere.

A helper process of a site (the robot's camera renderer, :data:`HELPER_ROLE`)
opens its own session, which connects where its parent connects and listens
nowhere: a second session on its parent's ``--listen`` endpoint would fail with
"address already in use".

**Start-up order.** A process that connects waits for its router or channel
(:func:`open_session`): a client retries ``zenoh.open`` with back-off, a peer
waits for Zenoh's own retries to join it to someone, each logging one line per
attempt (at most one every :data:`RETRY_LOG_INTERVAL_S`), for up to
``[zenoh] connect_timeout_s``; then it gives up with one line. The processes of
a run may so start in any order, the router last. A router never waits.

Without ``--zenoh-config`` a process starts from the shipped example config of
its mode (``config/zenoh/peer.json5``, ``client.json5`` or ``router.json5``,
:data:`BASE_CONFIGS`) with its endpoints replaced, so the transport limits
written there (accept timeout and pending accepts against idle-socket floods,
reconnection periods: ``docs/deploy.md``, "Transport limits") are set in one
place and hold for every process, with or without a file.
"""

from __future__ import annotations

import json
import logging
import math
import re
import resource
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import zenoh

from tp_common.config import ZenohConfig

log = logging.getLogger(__name__)

#: The process that listens on the configured endpoint by default.
HUB_ROLE = "channel"
#: ``tp-router``: listens on the configured endpoint when it runs.
ROUTER_ROLE = "router"
#: A helper process a site starts (the camera's renderer): it connects where
#: the site connects and listens nowhere, never on its parent's endpoint.
HELPER_ROLE = "helper"
#: The first wait between two attempts to reach the router or channel, and the
#: longest (s): as the shipped configs' reconnection periods (``config/zenoh/``),
#: so a router that comes up is joined within a second.
RETRY_FIRST_S = 0.25
RETRY_MAX_S = 1.0
#: At most one "retrying" line in this interval (s).
RETRY_LOG_INTERVAL_S = 5.0
#: The shipped Zenoh config (in ``config/zenoh/``) a process of each mode starts
#: from when no ``--zenoh-config`` is given.
BASE_CONFIGS = {"peer": "peer.json5", "client": "client.json5", "router": "router.json5"}


class SessionError(RuntimeError):
    """The Zenoh session could not be opened; ``str()`` is one clear line."""


class SessionTimeoutError(SessionError):
    """Nothing answered at the endpoints within ``[zenoh] connect_timeout_s``."""


class SessionStoppedError(SessionError):
    """The process was asked to stop while it waited for its router or channel."""


#: Set once the process is asked to stop (:func:`stop_waiting`): a wait in
#: :func:`open_session` ends at once. A signal is the whole process's, and so is this.
_stopping = threading.Event()


def stop_waiting() -> None:
    """End any wait of :func:`open_session` for a router or channel, now and
    later (from the SIGINT/SIGTERM handler of :class:`tp_common.cli.StopFlag`)."""
    _stopping.set()


@dataclass(frozen=True)
class Endpoints:
    """Where a process listens and what it connects to."""

    listen: tuple[str, ...]
    connect: tuple[str, ...]


def endpoints_for(zcfg: ZenohConfig, role: str) -> Endpoints:
    """The endpoints a process of ``role`` uses under ``zcfg``.

    Explicit ``connect``/``listen`` lists (from the config or the flags) replace
    the defaults; otherwise the hub (the channel, or ``tp-router`` when there is
    one) listens on ``zcfg.endpoint`` and every other process connects to it.
    """
    if role == HELPER_ROLE:
        return Endpoints(listen=(), connect=endpoints_for(zcfg, TOOL_ROLE).connect)
    if zcfg.mode == "client":
        # A client talks only to the router it connects to: listening would only
        # take the router's port on a shared host.
        listen: tuple[str, ...] = ()
        connect: tuple[str, ...] = (zcfg.endpoint,)
    elif role in (HUB_ROLE, ROUTER_ROLE):
        listen = (zcfg.endpoint,)
        connect = ()
    else:
        listen = (_ephemeral_like(zcfg.endpoint),) if zcfg.mode == "peer" else ()
        connect = (zcfg.endpoint,)
    return Endpoints(
        listen=zcfg.listen if zcfg.listen else listen,
        connect=zcfg.connect if zcfg.connect else connect,
    )


def _ephemeral_like(endpoint: str) -> str:
    """``tcp/127.0.0.1:7447`` -> ``tcp/127.0.0.1:0``: same protocol and host, any port."""
    m = re.fullmatch(r"(\w+)/(.+):(\d+)", endpoint)
    if m is None:
        return "tcp/127.0.0.1:0"
    return f"{m.group(1)}/{m.group(2)}:0"


def build_zenoh_config(zcfg: ZenohConfig, role: str) -> zenoh.Config:
    """The :class:`zenoh.Config` for a process of ``role``."""
    if zcfg.config_file:
        path = Path(zcfg.config_file)
        if not path.is_file():
            raise SessionError(f"--zenoh-config {path}: file not found")
        try:
            conf = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise SessionError(f"--zenoh-config {path}: {_first_line(exc)}") from None
    else:
        conf = base_config(zcfg.mode)
        conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("mode", json.dumps(zcfg.mode))
    if zcfg.config_file:
        # The file is the base: only endpoints given explicitly (flags or the
        # [zenoh] connect/listen keys) replace its own.
        if zcfg.listen:
            _insert_endpoints(conf, "listen", zcfg.listen)
        if zcfg.connect:
            _insert_endpoints(conf, "connect", zcfg.connect)
        if role == HELPER_ROLE:  # not even the file's own: they are its parent's
            _insert_endpoints(conf, "listen", ())
    else:
        eps = endpoints_for(zcfg, role)
        _insert_endpoints(conf, "listen", eps.listen)
        _insert_endpoints(conf, "connect", eps.connect)
    return conf


def base_config(mode: str) -> zenoh.Config:
    """The shipped example config of ``mode`` (:data:`BASE_CONFIGS`), as loaded."""
    text = resources.files("tp_config").joinpath("zenoh", BASE_CONFIGS[mode]).read_text()
    return zenoh.Config.from_json5(text)


def _insert_endpoints(conf: zenoh.Config, which: str, endpoints: tuple[str, ...]) -> None:
    try:
        conf.insert_json5(f"{which}/endpoints", json.dumps(list(endpoints)))
    except zenoh.ZError as exc:
        raise SessionError(f"--{which} {' '.join(endpoints)}: {_first_line(exc)}") from None


def _first_line(exc: BaseException) -> str:
    """Zenoh's error as one line, without its Rust wrappers and source locations."""
    text = str(exc).strip()
    m = re.search(r'msg: "(.*?)"', text)
    if m:  # Json5Err(Message { msg: "...", location: ... })
        text = m.group(1)
    pos = re.match(r"-->\s*(\d+):(\d+)", text)
    expected = re.search(r"^\s*= (.+)$", text, re.M)
    if pos and expected:  # a json5 syntax error, drawn over several lines
        text = f"line {pos.group(1)}, column {pos.group(2)}: {expected.group(1)}"
    text = re.sub(r" at /\S+\.rs:\d+\.?", "", text)
    lines = text.strip().splitlines()
    return lines[0] if lines else type(exc).__name__


def _explain(msg: str, eps: Endpoints) -> str:
    m = re.search(r"bound to (\S+?): \[", msg)
    if "Address already in use" in msg:
        where = m.group(1) if m else ", ".join(eps.listen)
        return (
            f"cannot listen on {where}: address already in use "
            "(another run on this port? choose another with --listen/--connect "
            "or [zenoh] endpoint)"
        )
    return f"cannot open the Zenoh session: {msg.split(' at /')[0]}"


def open_session(zcfg: ZenohConfig, role: str) -> zenoh.Session:
    """Open the Zenoh session of a process of ``role``; wait for the router or
    channel it connects to for up to ``zcfg.connect_timeout_s``.

    A client whose router does not answer tries again, after 0.25 s, then
    twice as long each time up to :data:`RETRY_MAX_S`. A peer's session opens
    at once and Zenoh retries its connections itself; it is returned once it
    has joined another session. Either logs each attempt (rate-limited).

    Raises
    ------
    SessionTimeoutError
        Nothing answered within ``connect_timeout_s`` (one clear line).
    SessionStoppedError
        :func:`stop_waiting` was called meanwhile (a SIGINT or SIGTERM).
    SessionError
        With one clear line (e.g. the port is already in use).
    """
    conf = build_zenoh_config(zcfg, role)
    if json.loads(conf.get_json("listen/endpoints")):
        raise_open_file_limit()
    connect = tuple(json.loads(conf.get_json("connect/endpoints")))
    waits = (
        bool(connect)
        and role != ROUTER_ROLE
        and zcfg.mode != "router"
        and zcfg.connect_timeout_s > 0
    )
    wait = _Wait(connect, zcfg.connect_timeout_s, role)
    while True:
        try:
            session = zenoh.open(conf)
        except zenoh.ZError as exc:
            msg = _first_line(exc)
            # A client (Zenoh's exit_on_failure) fails at once when no endpoint
            # answers; any other error (a port in use, a bad file) is final.
            if not (waits and msg.startswith("Unable to connect to any of")):
                raise SessionError(_explain(msg, endpoints_for(zcfg, role))) from None
            wait.pause()
            continue
        if zcfg.mode == "client" or not waits:
            return session
        try:
            # A peer: Zenoh retries its connections in the background (the
            # shipped configs' periods); return once one has joined.
            wait.until_joined(session)
        except SessionError:
            session.close()
            raise
        return session


class _Wait:
    """The pauses between attempts to reach ``connect``, for up to ``timeout_s`` (s).

    ``clock`` gives monotonic seconds; ``sleep(s)`` waits ``s`` seconds and says
    whether the process was asked to stop meanwhile.
    """

    #: How often a peer looks whether Zenoh has joined it to someone (s).
    POLL_S = 0.05

    def __init__(
        self,
        connect: tuple[str, ...],
        timeout_s: float,
        role: str,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], bool] = _stopping.wait,
    ) -> None:
        self._connect = connect
        self._where = ", ".join(connect)
        self._timeout_s = timeout_s
        self._clock, self._wait = clock, sleep
        self._deadline = clock() + timeout_s
        self._backoff_s = RETRY_FIRST_S
        self._attempts = 0
        # A helper's parent waits for the same endpoints, and says so for both.
        self._level = logging.DEBUG if role == HELPER_ROLE else logging.INFO
        self._next_log_s = 0.0

    def pause(self) -> None:
        """After a failed attempt: log it, wait the next back-off.

        Raises
        ------
        SessionTimeoutError, SessionStoppedError
        """
        self._sleep(self._attempt())

    def until_joined(self, session: zenoh.Session) -> None:
        """Until ``session`` has joined another (a peer or a router): poll it,
        logging at the back-off's pace (Zenoh retries at about the same).

        Raises
        ------
        SessionTimeoutError, SessionStoppedError
        """
        next_attempt = self._clock()
        while not (session.info.peers_zid() or session.info.routers_zid()):
            if self._clock() >= next_attempt:
                next_attempt = self._clock() + self._attempt()
            self._sleep(self.POLL_S)

    def _attempt(self) -> float:
        """Count and log an attempt; the back-off before the next one (s)."""
        self._attempts += 1
        now = self._clock()
        if now >= self._next_log_s:  # the attempt number says how many were not logged
            self._next_log_s = now + RETRY_LOG_INTERVAL_S
            left = self._deadline - now
            more = "" if math.isinf(left) else f" for up to {max(0.0, left):.0f} s more"
            log.log(
                self._level, "no router/channel at %s yet, retrying%s (attempt %d)",
                self._where, more, self._attempts,
            )  # fmt: skip
        backoff = self._backoff_s
        self._backoff_s = min(RETRY_MAX_S, 2.0 * backoff)
        return backoff

    def _sleep(self, pause_s: float) -> None:
        remaining = self._deadline - self._clock()
        if remaining <= 0:
            raise SessionTimeoutError(self._gave_up())
        if self._wait(min(pause_s, remaining)):
            raise SessionStoppedError(
                f"stopped while waiting for a router/channel at {self._where}"
            )

    def _gave_up(self) -> str:
        waited = f"{self._timeout_s:g} s ([zenoh] connect_timeout_s)"
        up = [ep for ep in self._connect if _accepts_tcp(ep)]
        if up:
            return (
                f"cannot open the Zenoh session: {', '.join(up)} accepts connections but "
                f"not this session after {waited}: a certificate or access rule it "
                'refuses, or too busy to admit it (docs/deploy.md, "When it does not connect")'
            )
        return f"no router/channel at {self._where} after {waited}: is it running?"


def _accepts_tcp(endpoint: str) -> bool:
    """Whether something accepts TCP connections at a ``tcp/`` or ``tls/`` endpoint.

    Only once, when a wait gives up: to a TLS listener an abandoned connection
    costs 100 ms of its accept loop (docs/deploy.md, "Transport limits").
    """
    m = re.fullmatch(r"(?:tcp|tls)/\[?([^\]]+?)\]?:(\d+)", endpoint.split("#")[0].split("?")[0])
    if m is None:
        return False
    try:
        with socket.create_connection((m.group(1), int(m.group(2))), timeout=0.5):
            return True
    except OSError:
        return False


#: The role of a session that is none of the run's processes (a tool, a test, a
#: benchmark): it connects to the hub like the sites do.
TOOL_ROLE = "tool"


def join(
    endpoint: str, mode: str = "peer", config_file: str = "", connect_timeout_s: float = 0.0
) -> zenoh.Session:
    """A session of a tool, test or benchmark that joins the run at ``endpoint``
    (the channel's, or the router's in client mode), built as the run's own
    processes build theirs: the shipped config of ``mode`` (or ``config_file``,
    e.g. a TLS identity's), multicast scouting off. By default it does not wait
    (:func:`open_session`): a client fails at once when the router does not
    answer, a peer opens unconnected.

    Raises
    ------
    SessionError
        With one clear line.
    """
    zcfg = ZenohConfig(
        mode=mode,
        endpoint=endpoint,
        connect=(endpoint,),
        listen=(),
        config_file=config_file,
        namespace="tp",
        robot_id="robot1",
        connect_timeout_s=connect_timeout_s,
    )
    return open_session(zcfg, TOOL_ROLE)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that is free right now (for tests and benchmarks)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def raise_open_file_limit() -> int:
    """Raise this process's soft limit of open files to the hard one; the new soft limit.

    A process that listens holds a descriptor for every connection still in
    Zenoh's handshake (up to ``accept_pending`` of them, for ``accept_timeout``);
    out of descriptors, Zenoh's accept loop sleeps 100 ms per failed accept and
    admits nobody (docs/deploy.md, "Transport limits"). The hard limit is the
    administrator's to set.
    """
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != hard:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
            soft = hard
        except (ValueError, OSError):  # e.g. an infinite hard limit above the kernel's
            pass
    return soft
