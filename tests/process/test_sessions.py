"""Sessions through ``tp-router`` with the shipped transport limits
(docs/deploy.md, "Transport limits"): idle sockets do not lock a robot out, and
the robot rejoins a router that restarts.

Only the plain-TCP router is flooded here. The TLS router's handshakes are
done by its TLS front, flooded in ``test_router_flood.py`` (and measured by
``benchmarks/idle_sockets.py``).
"""

from __future__ import annotations

import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator

import pytest
import zenoh
from conftest import free_port, start
from test_router import client_session, stop_ok, wait_listening

PING, PONG = "bench/robot1/remote/out/ping", "bench/robot1/remote/in/pong"
TRUTH = "tp/robot1/truth"
ALIVE = "tp/robot1/remote/alive"


def _router(port: int) -> subprocess.Popen[str]:
    """``tp-router`` as deployed without a file (it starts from ``router.json5``)."""
    router = start("tp_common.router", "--listen", f"tcp/127.0.0.1:{port}")
    wait_listening("127.0.0.1", port, router)
    return router


@pytest.fixture
def router_port(procs: list[subprocess.Popen[str]]) -> Iterator[int]:
    port = free_port()
    procs.append(_router(port))
    yield port


def _round_trip_s(endpoint: str, deadline_s: float) -> float:
    """Seconds for a new session to join and get a ping echoed through the router
    (retrying a refused open, as a robot would); infinite after ``deadline_s``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < deadline_s:
        try:
            session = client_session(endpoint)
        except zenoh.ZError:  # the router closed the link before the handshake
            time.sleep(0.05)
            continue
        try:
            got = threading.Event()
            session.declare_subscriber(PONG, lambda _s, got=got: got.set())
            while not got.is_set() and time.monotonic() - t0 < deadline_s:
                session.put(PING, b"ping")
                got.wait(0.05)
            if got.is_set():
                return time.monotonic() - t0
        finally:
            session.close()
    return float("inf")


def test_a_new_session_joins_while_300_idle_sockets_are_held(router_port: int) -> None:
    endpoint = f"tcp/127.0.0.1:{router_port}"
    echo = client_session(endpoint)
    echo.declare_subscriber(PING, lambda _s: echo.put(PONG, b"pong"))
    idle = [socket.create_connection(("127.0.0.1", router_port), timeout=5) for _ in range(300)]
    try:
        time.sleep(0.5)  # the router has them all: each one in its handshake
        # With Zenoh's own limits (100 pending handshakes, 10 s each) the
        # router closes every new link until the idle ones time out: ~10 s.
        assert _round_trip_s(endpoint, deadline_s=15.0) < 5.0
        assert all(s.fileno() >= 0 for s in idle)
    finally:
        for s in idle:
            s.close()
        echo.close()


class TruthCount:
    """Ground-truth samples a session has received."""

    def __init__(self, session: zenoh.Session) -> None:
        self.n = 0
        self._sub = session.declare_subscriber(TRUTH, self._on)

    def _on(self, _sample: zenoh.Sample) -> None:
        self.n += 1

    def wait_more(self, n: int, timeout_s: float) -> float:
        """Seconds until ``n`` more samples arrived; fails after ``timeout_s``."""
        t0, start_n = time.monotonic(), self.n
        while self.n < start_n + n:
            assert time.monotonic() - t0 < timeout_s, f"{self.n - start_n} samples in {timeout_s} s"
            time.sleep(0.02)
        return time.monotonic() - t0


def test_the_robot_rejoins_a_router_that_restarts(procs: list[subprocess.Popen[str]]) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = _router(port)
    procs.append(router)
    remote = start("remote_site", "--mode", "client", "--connect", endpoint)
    procs.append(remote)
    probe = client_session(endpoint)
    try:
        truth = TruthCount(probe)
        truth.wait_more(50, timeout_s=60)
        router.send_signal(signal.SIGKILL)  # a crash: no goodbye to the clients
        router.wait()
        time.sleep(1.0)
        procs.append(_router(port))
        # The robot and the probe reconnect by themselves; the robot's
        # declarations (its liveliness token, its subscriptions) come back with it.
        truth.wait_more(50, timeout_s=15)
        tokens = [r.ok for r in probe.liveliness().get(ALIVE, timeout=5.0) if r.ok]
        assert [str(t.key_expr) for t in tokens] == [ALIVE]
        assert remote.poll() is None
    finally:
        probe.close()
    out, _ = stop_ok(remote)
    assert "steps" in out
