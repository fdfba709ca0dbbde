"""tp-router's TLS front on loopback, in-process: real TLS (OpenSSL) on both sides.

The front (``tp_common/tlsfront.py``) stands between a client and a stand-in for
Zenoh's internal listener: a TLS server that trusts only the front's internal CA,
as Zenoh's is configured to, and echoes what it reads.
"""

from __future__ import annotations

import base64
import datetime
import logging
import socket
import ssl
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from conftest import wait_until
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec

from tp_common import certs
from tp_common.tlsfront import FrontError, FrontLimits, ServerTls, TlsEndpoint, TlsFront

LOG = logging.getLogger("test-tlsfront")


class Upstream:
    """A TLS echo server that Zenoh's internal listener stands for: it trusts the
    front's internal CA alone and records the certificates it is shown."""

    def __init__(self, front: TlsFront, tmp: Path) -> None:
        opts = dict(
            kv.split("=", 1) for kv in front.internal_endpoint(0).split("#", 1)[1].split(";")
        )
        pem = {k: base64.b64decode(v) for k, v in opts.items() if k.endswith("_base64")}
        (tmp / "up.pem").write_bytes(pem["listen_certificate_base64"])
        (tmp / "up-key.pem").write_bytes(pem["listen_private_key_base64"])
        self.ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        self.ctx.load_cert_chain(tmp / "up.pem", tmp / "up-key.pem")
        self.ctx.load_verify_locations(cadata=pem["root_ca_certificate_base64"].decode())
        self.ctx.verify_mode = ssl.CERT_REQUIRED
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = int(self.listener.getsockname()[1])
        self.peers: list[x509.Certificate] = []
        self.front_ends: list[str] = []
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                raw, addr = self.listener.accept()
            except OSError:
                return
            threading.Thread(target=self._echo, args=(raw, addr), daemon=True).start()

    def _echo(self, raw: socket.socket, addr: tuple[str, int]) -> None:
        try:
            with self.ctx.wrap_socket(raw, server_side=True) as tls:
                der = tls.getpeercert(binary_form=True)
                assert der is not None
                self.peers.append(x509.load_der_x509_certificate(der))
                self.front_ends.append(f"tls/{addr[0]}:{addr[1]}")
                while data := tls.recv(65536):
                    tls.sendall(data)
        except (OSError, ssl.SSLError):
            pass


MakeFront = Callable[..., tuple[TlsFront, "Upstream", int]]


@pytest.fixture
def make_front(ca_dir: Path, tmp_path: Path) -> Iterator[MakeFront]:
    """A factory of fronts on a free loopback port (with ``limits``), each started
    with an echo upstream; all stopped at the end."""
    made: list[TlsFront] = []

    def make(limits: FrontLimits | None = None) -> tuple[TlsFront, Upstream, int]:
        link = {
            "root_ca_certificate": str(ca_dir / "ca.pem"),
            "listen_certificate": str(ca_dir / "router.pem"),
            "listen_private_key": str(ca_dir / "router-key.pem"),
            "enable_mtls": True,
            "close_link_on_expiration": True,
        }
        # In a thread (its counts live): the same loop the router runs in a process of its own.
        front = TlsFront(["tls/127.0.0.1:0"], link, limits or FrontLimits(), LOG, own_process=False)
        made.append(front)
        up = Upstream(front, tmp_path)
        front.start(up.port)
        return front, up, int(front.bound[0].rsplit(":", 1)[1])

    yield make
    for front in made:
        front.stop()


def _client_ctx(ca_dir: Path, cert: Path | None, key: Path | None) -> ssl.SSLContext:
    ctx = ssl.create_default_context(cafile=str(ca_dir / "ca.pem"))
    if cert is not None and key is not None:
        ctx.load_cert_chain(cert, key)
    return ctx


def _connect(port: int, ctx: ssl.SSLContext) -> ssl.SSLSocket:
    raw = socket.create_connection(("127.0.0.1", port), timeout=10)
    return ctx.wrap_socket(raw, server_hostname="localhost")


def _echo(tls: ssl.SSLSocket, data: bytes) -> bytes:
    tls.sendall(data)
    got = b""
    while len(got) < len(data):
        chunk = tls.recv(65536)
        if not chunk:
            break
        got += chunk
    return got


def test_forwards_both_ways_with_the_clients_identity(make_front: MakeFront, ca_dir: Path) -> None:
    front, up, port = make_front()
    ctx = _client_ctx(ca_dir, ca_dir / "operator.pem", ca_dir / "operator-key.pem")
    with _connect(port, ctx) as tls:
        assert _echo(tls, b"x" * 100_000) == b"x" * 100_000  # many records, both ways
        assert _echo(tls, b"hello") == b"hello"
        own = x509.load_pem_x509_certificate((ca_dir / "operator.pem").read_bytes())
        shown = up.peers[0]
        # Zenoh sees the client's common name, and its expiry, from the internal CA.
        cn = shown.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value
        assert cn == "operator"
        assert shown.not_valid_after_utc <= own.not_valid_after_utc
        assert shown.issuer != own.issuer
        # The audit names the client's own address, not the front's.
        assert front.client_of(up.front_ends[0]) == "tls/{}:{}".format(*tls.getsockname())
    wait_until(lambda: front.counts.forwarded == 1, 5, "the forward counted")


def test_a_client_without_a_certificate_is_never_forwarded(
    make_front: MakeFront, ca_dir: Path
) -> None:
    front, up, port = make_front()
    with socket.create_connection(("127.0.0.1", port), timeout=10) as raw:
        try:
            with _client_ctx(ca_dir, None, None).wrap_socket(raw, server_hostname="localhost") as t:
                t.sendall(b"hello")
                assert t.recv(10) == b""
        except (ssl.SSLError, ConnectionError):
            pass  # the front's alert: a certificate is required
    wait_until(lambda: front.counts.failed == 1, 5, "the failed handshake counted")
    assert front.counts.forwarded == 0 and up.peers == []


def test_the_oldest_pending_handshake_goes_first(make_front: MakeFront, ca_dir: Path) -> None:
    front, _, port = make_front(FrontLimits(max_pending_per_address=4, max_pending=6))
    idle = [socket.create_connection(("127.0.0.1", port), timeout=10) for _ in range(10)]
    try:
        wait_until(lambda: front.counts.accepted == 10, 5, "the idle sockets accepted")
        assert front.counts.pending == 4 and front.counts.dropped == 6
        # The oldest were closed by the front; the newest are still pending.
        idle[0].settimeout(5)
        assert idle[0].recv(1) == b""
        # A client behind them still gets in, at once.
        ctx = _client_ctx(ca_dir, ca_dir / "remote.pem", ca_dir / "remote-key.pem")
        with _connect(port, ctx) as tls:
            assert _echo(tls, b"ping") == b"ping"
    finally:
        for s in idle:
            s.close()


def test_handshakes_over_the_rate_are_refused_before_any_tls_work(
    make_front: MakeFront, ca_dir: Path
) -> None:
    front, _, port = make_front(
        FrontLimits(handshakes_per_s_per_address=0.5, handshake_burst_per_address=2)
    )
    # Idle sockets begin no handshake, held or closed: they spend none of the
    # address's rate.
    idle = [socket.create_connection(("127.0.0.1", port), timeout=10) for _ in range(10)]
    for s in idle[5:]:
        s.close()
    ctx = _client_ctx(ca_dir, ca_dir / "remote.pem", ca_dir / "remote-key.pem")
    try:
        wait_until(lambda: front.counts.failed == 5, 5, "the closed sockets counted")
        assert front.counts.by_reason == {"closed before a byte": 5}
        for _ in range(2):
            with _connect(port, ctx) as tls:
                assert _echo(tls, b"ping") == b"ping"
        # The third within the burst's refill is closed at its first bytes.
        with socket.create_connection(("127.0.0.1", port), timeout=10) as raw:
            try:
                with ctx.wrap_socket(raw, server_hostname="localhost") as tls:
                    refused = tls.recv(1) == b""
            except (ssl.SSLError, ConnectionError):
                refused = True
        assert refused
        wait_until(lambda: front.counts.limited == 1, 5, "the refusal counted")
        assert front.counts.forwarded == 2 and front.counts.failed == 5
    finally:
        for s in idle:
            s.close()


def test_an_idle_socket_is_closed_at_the_handshake_timeout(make_front: MakeFront) -> None:
    front, _, port = make_front(FrontLimits(handshake_timeout_s=0.3))
    with socket.create_connection(("127.0.0.1", port), timeout=10) as idle:
        t0 = time.monotonic()
        assert idle.recv(1) == b""
        assert time.monotonic() - t0 < 5
    wait_until(lambda: front.counts.timed_out == 1, 5, "the timeout counted")


def test_a_link_ends_when_the_clients_certificate_does(make_front: MakeFront, ca_dir: Path) -> None:
    ca = x509.load_pem_x509_certificate((ca_dir / "ca.pem").read_bytes())
    ca_key = serialization.load_pem_private_key((ca_dir / "ca-key.pem").read_bytes(), None)
    assert isinstance(ca_key, ec.EllipticCurvePrivateKey)
    soon = datetime.datetime.now(datetime.UTC) + datetime.timedelta(seconds=3)
    cert, key = certs.issue("operator", ("localhost",), ca, ca_key, 1, not_after=soon)
    (ca_dir / "short.pem").write_bytes(certs.cert_pem(cert))
    (ca_dir / "short-key.pem").write_bytes(certs.key_pem(key))
    front, _, port = make_front()
    ctx = _client_ctx(ca_dir, ca_dir / "short.pem", ca_dir / "short-key.pem")
    with _connect(port, ctx) as tls:
        assert _echo(tls, b"ping") == b"ping"
        tls.settimeout(10)
        try:
            assert tls.recv(1) == b""
        except (ssl.SSLError, ConnectionError):
            pass
        assert datetime.datetime.now(datetime.UTC) >= soon - datetime.timedelta(seconds=1)
    assert front.counts.closed_on_expiry == 1


@pytest.mark.parametrize(
    ("endpoint", "message"),
    [
        ("tcp/127.0.0.1:7447", "not of the form tls/HOST:PORT"),
        ("tls/127.0.0.1:99999", "not of the form tls/HOST:PORT"),
        ("tls/127.0.0.1:7447#so_sndbuf=1", "option so_sndbuf is not read"),
    ],
)
def test_an_endpoint_it_cannot_serve_is_one_clear_line(endpoint: str, message: str) -> None:
    with pytest.raises(FrontError, match=message):
        TlsEndpoint.parse(endpoint)


def test_settings_are_read_as_zenoh_reads_them(ca_dir: Path) -> None:
    ep = TlsEndpoint.parse(
        "tls/[::1]:7447#tls_handshake_timeout_ms=1500;listen_certificate_base64="
        + base64.b64encode((ca_dir / "router.pem").read_bytes()).decode()
    )
    assert ep.host == "::1" and ep.port == 7447
    link = {
        "listen_certificate": "/nonexistent.pem",  # the endpoint's inline one wins
        "listen_private_key": str(ca_dir / "router-key.pem"),
        "root_ca_certificate": str(ca_dir / "ca.pem"),
        "enable_mtls": True,
    }
    tls = ServerTls.resolve(ep, link, FrontLimits())
    assert tls.cert_pem == (ca_dir / "router.pem").read_bytes()
    assert tls.mtls and not tls.close_on_expiry and tls.handshake_timeout_s == 1.5
    with pytest.raises(FrontError, match="no root_ca_certificate"):
        ServerTls.resolve(ep, {**link, "root_ca_certificate": None}, FrontLimits())
