"""Sockets that never finish a TLS handshake cost ``tp-router`` nothing (issue 31).

Zenoh's own TLS listener stalls 100 ms after each handshake that fails or times
out, so 300 idle sockets, opened by anyone who reaches the port and without a
certificate, kept every new session out for about 30 s once they closed or timed
out. The router's TLS front (``tp_common/tlsfront.py``) does the handshakes
itself; these tests open the sockets against the real ``tp-router`` with the
ACL and time a new session of a certificate holder, to a put/subscribe round
trip through the router.
"""

from __future__ import annotations

import contextlib
import json
import socket
import ssl
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from conftest import wait_until
from test_router import stop_ok, tls_router_at
from test_security import certs

__all__ = ["certs"]  # the module's fixture, from test_security

#: The issue's bound for a new session while (or after) the sockets are held (s).
JOIN_BOUND_S = 2.0
#: Idle sockets per flood, as in the issue.
FLOOD = 300
#: The new session is the robot (``remote`` may put ``remote/out/**``) and the
#: echo the channel (which alone may put ``remote/in/**``), as the ACL has it.
PING, PONG = "flood/robot1/remote/out/ping", "flood/robot1/remote/in/pong"


def _session(ep: str, config: Path) -> zenoh.Session:
    conf = zenoh.Config.from_file(str(config))
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    return zenoh.open(conf)


@pytest.fixture
def router(certs: Path) -> Iterator[tuple[str, subprocess.Popen[str], zenoh.Session]]:
    """The TLS router with the ACL, and an echo session joined before any flood."""
    with tls_router_at(certs / "router.json5") as (ep, proc):
        echo = _session(ep, certs / "channel.json5")
        echo.declare_subscriber(PING, lambda s: echo.put(PONG, s.payload.to_bytes()))
        try:
            yield ep, proc, echo
        finally:
            echo.close()
        stop_ok(proc)


def _echoed(s: zenoh.Session, until_s: float) -> bool:
    """Whether ``s`` gets a ping of its own echoed before ``time.monotonic()`` is ``until_s``."""
    got = threading.Event()
    token = str(time.monotonic_ns()).encode()

    def on_pong(sample: zenoh.Sample) -> None:
        if sample.payload.to_bytes() == token:
            got.set()

    s.declare_subscriber(PONG, on_pong)
    # Repeated: the first pings may go out before the router knows the subscriber.
    while not got.is_set() and time.monotonic() < until_s:
        s.put(PING, token)
        got.wait(0.05)
    return got.is_set()


def time_to_join(ep: str, config: Path, deadline_s: float) -> float:
    """Seconds from the first ``zenoh.open`` of a new session to its first ping
    echoed through the router (opens retried); ``inf`` past ``deadline_s``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < deadline_s:
        try:
            s = _session(ep, config)
        except zenoh.ZError:
            time.sleep(0.02)
            continue
        try:
            if _echoed(s, t0 + deadline_s):
                return time.monotonic() - t0
        finally:
            s.close()
    return float("inf")


def _idle(port: int, n: int) -> list[socket.socket]:
    """``n`` TCP connections to ``port`` that never send a byte."""
    out = []
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        out.append(s)
    return out


def _close(sockets: list[socket.socket]) -> None:
    for s in sockets:
        s.close()


def test_idle_tls_sockets_do_not_lock_a_certificate_holder_out(
    certs: Path, router: tuple[str, subprocess.Popen[str], zenoh.Session]
) -> None:
    ep, proc, _ = router
    port = int(ep.rsplit(":", 1)[1])
    joining = certs / "remote.json5"
    took: dict[str, float] = {"baseline": time_to_join(ep, joining, 30)}
    flood = _idle(port, FLOOD)
    time.sleep(0.5)
    took["held"] = time_to_join(ep, joining, 30)
    _close(flood)
    # Zenoh's listener would now spend 300 x 100 ms on the abandoned handshakes.
    took["all closed at once"] = time_to_join(ep, joining, 45)
    flood = _idle(port, FLOOD)
    # Past Zenoh's 10 s handshake timeout, which would have dropped them all at once.
    time.sleep(10.5)
    took["held past 10 s"] = time_to_join(ep, joining, 45)
    _close(flood)
    assert all(t <= JOIN_BOUND_S for t in took.values()), took
    assert proc.poll() is None


def _client_hello(ca: Path) -> bytes:
    """The first flight of a real TLS client that trusts the router's CA."""
    ctx = ssl.create_default_context(cafile=str(ca))
    incoming, outgoing = ssl.MemoryBIO(), ssl.MemoryBIO()
    tls = ctx.wrap_bio(incoming, outgoing, server_hostname="localhost")
    with contextlib.suppress(ssl.SSLWantReadError):
        tls.do_handshake()
    return outgoing.read()


def test_failed_handshakes_without_a_certificate_cost_nothing(
    certs: Path, router: tuple[str, subprocess.Popen[str], zenoh.Session]
) -> None:
    ep, proc, _ = router
    port = int(ep.rsplit(":", 1)[1])
    # At once, as the idle sockets: connections that begin a TLS handshake and
    # leave, and connections that speak no TLS at all. Each is a failed handshake.
    hello = _client_hello(certs / "ca.pem")
    flood = _idle(port, FLOOD)
    for i, s in enumerate(flood):
        s.sendall(hello if i % 2 else b"GET / HTTP/1.0\r\n\r\n")
    _close(flood)
    took = time_to_join(ep, certs / "remote.json5", 45)
    # A client without a certificate finishes no handshake with the router.
    ctx = ssl.create_default_context(cafile=str(certs / "ca.pem"))
    with socket.create_connection(("127.0.0.1", port), timeout=10) as raw:
        try:
            with ctx.wrap_socket(raw, server_hostname="localhost") as tls:
                refused = tls.recv(1) == b""
        except (ssl.SSLError, ConnectionError):
            refused = True
    assert refused, "the router must refuse a client without a certificate"
    assert took <= JOIN_BOUND_S, f"a new session took {took:.1f} s after {FLOOD} failed handshakes"
    assert proc.poll() is None


def _children(pid: int) -> list[int]:
    return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return True
    return state == "Z"


def test_the_tls_front_ends_with_the_router_however_it_ends(certs: Path) -> None:
    with tls_router_at(certs / "router.json5") as (ep, proc):
        port = int(ep.rsplit(":", 1)[1])
        wait_until(lambda: _children(proc.pid), 20, "the TLS front's process")
        (front,) = _children(proc.pid)
        proc.kill()  # no clean-up runs
        proc.wait()
        wait_until(lambda: _gone(front), 15, "the TLS front to end with the router")
    # Its port is free for the next router: nothing of the first holds it.
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
