"""The TLS front of ``tp-router``: handshakes done where a slow one blocks nobody.

Why
---
Zenoh 1.10's TLS listener drives every handshake from its one accept loop and
sleeps 100 ms after each one that fails or times out, as if the listener itself
had failed (``TLS_ACCEPT_THROTTLE_TIME``, compiled in; eclipse-zenoh/zenoh#2685).
So anyone who reaches the port, without a certificate, locks every new session
out: 300 idle sockets kept new sessions out for 30.7 s once its 10 s handshake
timeout closed them, and 300 reopened every 30 s let no new session in at all
(issue 31). A shorter handshake timeout only brings the stall sooner, and a
limit per source address does not help against many addresses.

What
----
``tp-router`` listens on its TLS endpoints itself: a process of its own,
started by the router and ended with it (:class:`TlsFront`), runs one loop
(:class:`FrontServer`: asyncio's, over OpenSSL's non-blocking sockets). Every
connection's handshake runs on its own, with its own timeout;
one that fails, times out or is dropped costs nothing but its socket. Only a
connection whose handshake completed (with a certificate of the run's CA, under
mutual TLS) is forwarded, over a second TLS connection on loopback, to Zenoh's
own TLS listener, which therefore only ever sees handshakes that complete at
once. Both connections carry the same bytes: Zenoh's protocol passes through
unparsed.

Zenoh's access control knows a client by its certificate's common name. On the
loopback connection the front presents a certificate with the client's common
name, issued by a CA made in memory when the router starts
(:class:`InternalPki`), the only CA Zenoh's internal listener trusts. So the
ACL, the audit and ``close_link_on_expiration`` see the same identities and
expiry dates as without the front, and no configuration file changes. The
internal CA's key never leaves the process; the router already sees and could
forge everything (docs/security.md), so holding it grants nothing new.

Decisions made here:

* **At most** :attr:`FrontLimits.max_pending_per_address` handshakes pending per
  source address and :attr:`FrontLimits.max_pending` in all. Beyond that the
  *oldest* pending one is dropped, never the new one: a legitimate client
  finishes its handshake in milliseconds, so the oldest is an idle socket. A
  flood then costs a client only if the flooder opens that many connections
  within the client's own handshake.
* **Handshakes begun per source address**: at most
  :attr:`FrontLimits.handshakes_per_s_per_address` a second (bursts of
  :attr:`FrontLimits.handshake_burst_per_address`), and
  :attr:`FrontLimits.handshakes_per_s` in all; a connection over the limit is
  closed before any TLS work. A full handshake costs the front's thread about
  a millisecond, and that thread also relays every member's messages: the
  limit keeps a flood of handshakes from starving the sessions already in. It
  is charged when a connection's first bytes arrive, not when it connects, so
  idle sockets (which cost no work) use none of it and never crowd out a
  client behind the same address.
* **Handshake timeout** :attr:`FrontLimits.handshake_timeout_s` (5 s), or an
  endpoint's ``#tls_handshake_timeout_ms``: a TLS 1.3 handshake takes two round
  trips, so 5 s is ample even over a slow radio, and it bounds how long an idle
  socket holds a descriptor.
* **A client certificate without a common name** is refused: it would have no
  identity for the ACL (Zenoh would admit it with none, and the shipped ACL
  denies it everything).
* **A link ends when the client's certificate does** (or its CA's), with
  ``close_link_on_expiration``, as Zenoh's own listener would end it.
* **Flow control**: a direction reads nothing more while what it read is not
  yet written to the other side, and a client is not read before its loopback
  connection is up: the front holds at most one read (:data:`RECV_BYTES`) per
  direction, and the kernel's socket buffers the rest.
* **Zenoh's internal listener** binds 127.0.0.1 on a free port. Users of the
  router's host can reach it, and stall it as before (they are trusted like the
  host's files, docs/security.md); nobody else can.
"""

from __future__ import annotations

import asyncio
import base64
import dataclasses
import datetime
import errno
import functools
import json
import logging
import os
import signal
import socket
import ssl
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from tp_common import certs
from tp_common.bounded import LruDict
from tp_common.children import die_with_parent
from tp_common.ratelimit import KeyedBuckets

#: Where Zenoh's internal TLS listener binds (loopback only).
INTERNAL_HOST = "127.0.0.1"
#: Bytes read at once from one side of a relay (a TLS record holds at most 16 kB).
RECV_BYTES = 1 << 16
#: Connections accepted per wake-up of a listener, at most (then the others run).
ACCEPT_BATCH = 64
#: Most client identities (common name, expiry) whose loopback certificate is kept.
MAX_IDENTITIES = 256
#: Most loopback connections remembered for the audit's client addresses.
MAX_REMEMBERED = 4096
#: How long the front's process may take to start, and to end (s).
CHILD_START_S = 20.0
CHILD_STOP_S = 5.0
#: Connections the kernel queues for the front to accept (capped by net.core.somaxconn).
LISTEN_BACKLOG = 4096
#: The internal CA's validity (days): the router's lifetime, at most.
INTERNAL_DAYS = 3650
#: The endpoint options (after ``#``) the front reads on a public TLS endpoint.
ENDPOINT_OPTIONS = frozenset(
    {
        "root_ca_certificate",
        "root_ca_certificate_base64",
        "listen_certificate",
        "listen_certificate_base64",
        "listen_private_key",
        "listen_private_key_base64",
        "enable_mtls",
        "close_link_on_expiration",
        "tls_handshake_timeout_ms",
    }
)
#: Zenoh's defaults for those it has (zenoh-link-tls): mTLS off, no close on expiry.
_ZENOH_DEFAULTS = {"enable_mtls": "false", "close_link_on_expiration": "false"}
#: How often the front warns that it dropped or refused handshakes (s), at most.
WARN_PERIOD_S = 10.0
#: Why a handshake failed when its address, or everyone, began too many.
RATE_LIMITED = "rate limited"
#: Why a handshake failed when the peer left before sending a byte.
CLOSED_FIRST = "closed before a byte"


class FrontError(RuntimeError):
    """The front cannot start (bad TLS settings, an endpoint in use); one clear line."""


@dataclass(frozen=True)
class FrontLimits:
    """What a pending handshake may cost.

    Attributes
    ----------
    handshake_timeout_s : longest a TLS handshake may take (s).
    max_pending : handshakes in progress at once, all clients together.
    max_pending_per_address : handshakes in progress at once from one address.
    handshakes_per_s_per_address, handshake_burst_per_address : handshakes begun
        from one address (a second, at once).
    handshakes_per_s : handshakes begun a second, all addresses together.
    """

    handshake_timeout_s: float = 5.0
    max_pending: int = 4096
    max_pending_per_address: int = 64
    handshakes_per_s_per_address: float = 20.0
    handshake_burst_per_address: float = 40.0
    handshakes_per_s: float = 200.0


@dataclass(frozen=True)
class TlsEndpoint:
    """A public ``tls/HOST:PORT[#options]`` endpoint, split."""

    text: str
    host: str
    port: int
    options: dict[str, str]

    @classmethod
    def parse(cls, endpoint: str) -> TlsEndpoint:
        """Split ``endpoint``.

        Raises
        ------
        FrontError
            Not ``tls/HOST:PORT``, a bad port, or an option the front does not read.
        """
        rest = endpoint[len("tls/") :] if endpoint.startswith("tls/") else None
        address, _, opts = (rest or "").partition("#")
        address = address.partition("?")[0]
        host, _, port = address.rpartition(":")
        if rest is None or not host or not port.isdigit() or int(port) > 65535:
            raise FrontError(f"--listen {endpoint}: not of the form tls/HOST:PORT")
        options = dict((kv.partition("=")[0], kv.partition("=")[2]) for kv in opts.split(";") if kv)
        unknown = sorted(set(options) - ENDPOINT_OPTIONS)
        if unknown:
            raise FrontError(
                f"--listen {endpoint}: option {unknown[0]} is not read by tp-router's TLS "
                "front (use --direct-tls for Zenoh's own listener)"
            )
        return cls(endpoint, host.strip("[]"), int(port), options)


@dataclass(frozen=True)
class ServerTls:
    """The TLS settings of one public listener, as Zenoh would read them."""

    ca_pem: bytes | None
    cert_pem: bytes
    key_pem: bytes
    mtls: bool
    close_on_expiry: bool
    handshake_timeout_s: float

    @classmethod
    def resolve(
        cls, ep: TlsEndpoint, link_tls: dict[str, object], limits: FrontLimits
    ) -> ServerTls:
        """The settings of ``ep``: its own options over ``link_tls`` (the config's
        ``transport/link/tls``), as Zenoh merges them.

        Raises
        ------
        FrontError
            A file is missing or unreadable, or a required one is not given.
        """
        merged = {k: str(v).lower() if isinstance(v, bool) else str(v)
                  for k, v in link_tls.items() if v is not None}  # fmt: skip
        merged.update(ep.options)
        where = f"cannot listen on {ep.text}"

        def pem(name: str, required: bool) -> bytes | None:
            # As Zenoh does: the inline (base64) form first, then the file.
            if (b64 := merged.get(f"{name}_base64")) is not None:
                try:
                    return base64.b64decode(b64, validate=True)
                except ValueError:
                    raise FrontError(f"{where}: {name}_base64 is not base64") from None
            if (path := merged.get(name)) is not None:
                try:
                    return Path(path).read_bytes()
                except OSError as exc:
                    raise FrontError(f"{where}: {name} {path}: {exc.strerror}") from None
            if required:
                raise FrontError(f"{where}: no {name} in the TLS settings")
            return None

        def flag(name: str) -> bool:
            value = merged.get(name, _ZENOH_DEFAULTS[name])
            if value not in ("true", "false"):
                raise FrontError(f"{where}: {name} must be true or false, not {value!r}")
            return value == "true"

        timeout_s = limits.handshake_timeout_s
        if (ms := merged.get("tls_handshake_timeout_ms")) is not None:
            if not ms.isdigit() or int(ms) == 0:
                raise FrontError(f"{where}: tls_handshake_timeout_ms must be a positive integer")
            timeout_s = int(ms) / 1000
        mtls = flag("enable_mtls")
        ca = pem("root_ca_certificate", required=mtls)
        cert = pem("listen_certificate", required=True)
        key = pem("listen_private_key", required=True)
        assert cert is not None and key is not None
        return cls(ca, cert, key, mtls, flag("close_link_on_expiration"), timeout_s)


def _load_chain(ctx: ssl.SSLContext, cert_pem: bytes, key_pem: bytes) -> None:
    """``ctx.load_cert_chain`` from bytes: OpenSSL reads only files, so they go to
    a private temporary directory for as long as it reads them."""
    with tempfile.TemporaryDirectory(prefix="tp-router-") as tmp:
        paths = []
        for name, data in (("cert.pem", cert_pem), ("key.pem", key_pem)):
            path = os.path.join(tmp, name)
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            paths.append(path)
        ctx.load_cert_chain(paths[0], paths[1])


def server_context(tls: ServerTls) -> ssl.SSLContext:
    """The OpenSSL server context of a public listener.

    Raises
    ------
    FrontError
        The certificate, key or CA cannot be loaded.
    """
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    # Zenoh's own listener speaks TLS 1.3 only under mutual TLS, 1.2 or 1.3 otherwise.
    ctx.minimum_version = ssl.TLSVersion.TLSv1_3 if tls.mtls else ssl.TLSVersion.TLSv1_2
    ctx.num_tickets = 0  # Zenoh clients never resume a session
    try:
        _load_chain(ctx, tls.cert_pem, tls.key_pem)
        if tls.mtls:
            assert tls.ca_pem is not None
            ctx.verify_mode = ssl.CERT_REQUIRED
            ctx.load_verify_locations(cadata=tls.ca_pem.decode("ascii", "replace"))
    except (ssl.SSLError, ValueError) as exc:
        raise FrontError(f"the TLS certificate, key or CA cannot be loaded: {exc}") from None
    return ctx


def _ca_expiry(ca_pem: bytes | None) -> datetime.datetime | None:
    """When the first of the CAs in ``ca_pem`` expires (None if none)."""
    if not ca_pem:
        return None
    try:
        return min(c.not_valid_after_utc for c in x509.load_pem_x509_certificates(ca_pem))
    except ValueError:
        return None


class InternalPki:
    """The CA of the loopback hop, made in memory: Zenoh's internal listener trusts
    it alone, and it issues that listener's certificate and one client certificate
    per identity the front forwards (its common name and its expiry)."""

    def __init__(self, ca_pem: bytes | None = None, ca_key_pem: bytes | None = None) -> None:
        """A new CA, or (in the front's process) the router's, from its PEM."""
        if ca_pem is None or ca_key_pem is None:
            self._ca, self._ca_key = certs.make_ca(INTERNAL_DAYS, "tp-router internal CA")
        else:
            self._ca = x509.load_pem_x509_certificate(ca_pem)
            key = serialization.load_pem_private_key(ca_key_pem, password=None)
            assert isinstance(key, ec.EllipticCurvePrivateKey)
            self._ca_key = key
        self._clients: LruDict[tuple[str, datetime.datetime | None], ssl.SSLContext] = LruDict(
            MAX_IDENTITIES
        )
        self._lock = threading.Lock()

    def ca_pems(self) -> tuple[bytes, bytes]:
        """The CA's certificate and key, as PEM (for the front's process only)."""
        return certs.cert_pem(self._ca), certs.key_pem(self._ca_key)

    def listener_options(self, mtls: bool, close_on_expiry: bool) -> str:
        """The options (after ``#``) of Zenoh's internal TLS endpoint, with a new
        certificate for it."""

        def b64(data: bytes) -> str:
            return base64.b64encode(data).decode("ascii")

        cert, key = certs.issue(
            "tp-router internal", (INTERNAL_HOST,), self._ca, self._ca_key, INTERNAL_DAYS
        )
        return ";".join(
            (
                f"root_ca_certificate_base64={b64(certs.cert_pem(self._ca))}",
                f"listen_certificate_base64={b64(certs.cert_pem(cert))}",
                f"listen_private_key_base64={b64(certs.key_pem(key))}",
                f"enable_mtls={str(mtls).lower()}",
                f"close_link_on_expiration={str(close_on_expiry).lower()}",
                # Only the front connects, and at once.
                "tls_handshake_timeout_ms=2000",
            )
        )

    def client_context(
        self, common_name: str | None, not_after: datetime.datetime | None
    ) -> ssl.SSLContext:
        """The context the front connects to Zenoh with on behalf of a client known
        as ``common_name`` (None: no client certificate) until ``not_after``.

        Raises
        ------
        ValueError
            ``common_name`` cannot be a certificate's (e.g. longer than 64 characters).
        """
        key = (common_name or "", not_after)
        with self._lock:
            ctx = self._clients.get(key)
        if ctx is not None:
            return ctx
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
        ctx.minimum_version = ssl.TLSVersion.TLSv1_3
        ctx.load_verify_locations(cadata=certs.cert_pem(self._ca).decode("ascii"))
        if common_name is not None:
            cert, ckey = certs.issue(
                common_name, (INTERNAL_HOST,), self._ca, self._ca_key, INTERNAL_DAYS, not_after
            )
            _load_chain(ctx, certs.cert_pem(cert), certs.key_pem(ckey))
        with self._lock:
            self._clients.put(key, ctx)
        return ctx


@dataclass
class FrontCounts:
    """What the front did, since it started (read from any thread; for logs and tests)."""

    accepted: int = 0
    forwarded: int = 0
    #: Handshakes that failed (no or a bad certificate, not TLS, the client left).
    failed: int = 0
    timed_out: int = 0
    #: Pending handshakes dropped as the oldest over a limit.
    dropped: int = 0
    #: Handshakes refused, before any TLS work, over the rate of handshakes.
    limited: int = 0
    #: Handshakes that completed but could not be forwarded (Zenoh's listener).
    upstream_failed: int = 0
    closed_on_expiry: int = 0
    pending: int = 0
    #: CPU time of the front's thread (s), as it stopped.
    cpu_s: float = 0.0
    by_reason: dict[str, int] = field(default_factory=dict)


class _Conn:
    """A non-blocking socket on the front's loop, with one-shot callbacks for when it
    is readable or writable (several may wait: both directions of a relay use each
    socket), and what is still to be sent to it."""

    def __init__(self, loop: asyncio.AbstractEventLoop, sock: socket.socket) -> None:
        self.loop = loop
        self.sock = sock
        self.fd = sock.fileno()
        self.closed = False
        #: Bytes read from the other side, not yet written to this one.
        self.outgoing = b""
        #: The other side gave its end: close once ``outgoing`` is written.
        self.eof = False
        self._on_read: list[Callable[[], None]] = []
        self._on_write: list[Callable[[], None]] = []
        self._reader = self._writer = False

    def wait_read(self, callback: Callable[[], None]) -> None:
        if callback not in self._on_read:
            self._on_read.append(callback)
        if not self._reader and not self.closed:
            self.loop.add_reader(self.fd, self._readable)
            self._reader = True

    def wait_write(self, callback: Callable[[], None]) -> None:
        if callback not in self._on_write:
            self._on_write.append(callback)
        if not self._writer and not self.closed:
            self.loop.add_writer(self.fd, self._writable)
            self._writer = True

    def _readable(self) -> None:
        callbacks, self._on_read = self._on_read, []
        for callback in callbacks:
            callback()
        # Kept registered while someone waits again (the common case: one
        # epoll_ctl per connection, not two per message).
        if not self._on_read and self._reader and not self.closed:
            self.loop.remove_reader(self.fd)
            self._reader = False

    def _writable(self) -> None:
        callbacks, self._on_write = self._on_write, []
        for callback in callbacks:
            callback()
        if not self._on_write and self._writer and not self.closed:
            self.loop.remove_writer(self.fd)
            self._writer = False

    def forget(self) -> None:
        """Stop watching the socket (before it is closed, or handed on)."""
        if self._reader:
            self.loop.remove_reader(self.fd)
        if self._writer:
            self.loop.remove_writer(self.fd)
        self._reader = self._writer = False
        self._on_read.clear()
        self._on_write.clear()

    def close(self) -> None:
        if self.closed:
            return
        self.forget()
        self.closed = True
        self.sock.close()


class _Handshake:
    """A TLS handshake on a non-blocking :class:`ssl.SSLSocket`, driven by its
    socket's readiness, given up after ``timeout_s``."""

    def __init__(
        self,
        conn: _Conn,
        timeout_s: float,
        on_done: Callable[[_Handshake], None],
        on_fail: Callable[[_Handshake, str], None],
        admit: Callable[[], bool] | None = None,
    ) -> None:
        self.conn = conn
        self._timeout_s = timeout_s
        self._on_done, self._on_fail = on_done, on_fail
        self._admit = admit
        self.finished = False
        self._timer: asyncio.TimerHandle | None = None

    def start(self) -> None:
        """Begin; ``on_done`` or ``on_fail`` is called once, maybe from here.
        With ``admit``, nothing is done before the peer's first bytes arrive, and
        then only if ``admit()`` says so (else the handshake fails, "rate limited")."""
        self._timer = self.conn.loop.call_later(self._timeout_s, self._fail, "timed out")
        if self._admit is None:
            self._step()
        else:
            self.conn.wait_read(self._first)

    def _first(self) -> None:
        if self.finished:
            return
        assert self._admit is not None
        try:
            # The bytes themselves stay for OpenSSL; an idle socket that closes
            # ends here, spending none of the rate.
            first = socket.socket.recv(self.conn.sock, 1, socket.MSG_PEEK)
        except BlockingIOError:
            self.conn.wait_read(self._first)
            return
        except OSError:
            first = b""
        if not first:
            self._fail(CLOSED_FIRST)
        elif not self._admit():
            self._fail(RATE_LIMITED)
        else:
            self._step()

    def _step(self) -> None:
        if self.finished:
            return
        sock = self.conn.sock
        assert isinstance(sock, ssl.SSLSocket)
        try:
            sock.do_handshake()
        except ssl.SSLWantReadError:
            self.conn.wait_read(self._step)
        except ssl.SSLWantWriteError:
            self.conn.wait_write(self._step)
        except ssl.SSLError as exc:
            self._fail(exc.reason or type(exc).__name__)
        except (OSError, ValueError) as exc:
            self._fail(type(exc).__name__)
        else:
            self._end()
            self._on_done(self)

    def _end(self) -> None:
        self.finished = True
        if self._timer is not None:
            self._timer.cancel()
        self.conn.forget()

    def _fail(self, reason: str) -> None:
        if self.finished:
            return
        self._end()
        self.conn.close()
        self._on_fail(self, reason)

    def cancel(self) -> None:
        """Give the handshake up and close its socket (no callback)."""
        if not self.finished:
            self._end()
            self.conn.close()


class _Relay:
    """A client's TLS connection and its loopback one to Zenoh, each direction
    pumped on readiness: OpenSSL reads and writes (C, no copy in Python beyond the
    one buffer); a direction reads nothing more while what it read is unwritten."""

    def __init__(self, client: _Conn, upstream: _Conn, on_close: Callable[[_Relay], None]) -> None:
        self.client, self.upstream = client, upstream
        self._on_close = on_close
        self.closed = False
        self.expiry: asyncio.TimerHandle | None = None
        self._up = functools.partial(self._pump, client, upstream)
        self._down = functools.partial(self._pump, upstream, client)

    def start(self) -> None:
        self._up()
        self._down()

    def _pump(self, src: _Conn, dst: _Conn) -> None:
        again = self._up if src is self.client else self._down
        src_sock, dst_sock = src.sock, dst.sock
        assert isinstance(src_sock, ssl.SSLSocket) and isinstance(dst_sock, ssl.SSLSocket)
        while not self.closed:
            if dst.outgoing:
                try:
                    n = dst_sock.send(dst.outgoing)
                except ssl.SSLWantWriteError:
                    dst.wait_write(again)
                    return
                except ssl.SSLWantReadError:
                    dst.wait_read(again)
                    return
                except OSError:  # ssl.SSLError included: the connection is broken
                    self.close()
                    return
                dst.outgoing = dst.outgoing[n:]
                if not dst.outgoing and not src.eof and not src_sock.pending():
                    # Nothing decrypted is left: wait for the socket rather than
                    # read it empty (a system call and an exception per message).
                    # The loop's polling is level-triggered: unread bytes wake it.
                    src.wait_read(again)
                    return
                continue
            if src.eof:
                self.close()  # everything it sent is written
                return
            try:
                data = src_sock.recv(RECV_BYTES)
            except ssl.SSLWantReadError:
                src.wait_read(again)
                return
            except ssl.SSLWantWriteError:
                src.wait_write(again)
                return
            except OSError:  # an end without TLS's close_notify, a reset, ...
                data = b""
            if not data:
                src.eof = True
            dst.outgoing = data

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self.expiry is not None:
            self.expiry.cancel()
        self.client.close()
        self.upstream.close()
        self._on_close(self)


def _locator(addr: tuple[object, ...]) -> str:
    """``tls/HOST:PORT`` of a socket address, as Zenoh writes a link's ends."""
    host, port = str(addr[0]), int(str(addr[1]))
    return f"tls/[{host}]:{port}" if ":" in host else f"tls/{host}:{port}"


@dataclass(frozen=True)
class _Listener:
    """A public endpoint: its socket and TLS settings."""

    sock: socket.socket
    context: ssl.SSLContext
    tls: ServerTls
    ca_expiry: datetime.datetime | None


class FrontServer:
    """The front's loop: accepts on ``listeners`` (listening already), does the
    handshakes and relays to Zenoh's listener on ``INTERNAL_HOST:upstream_port``.

    :meth:`run` serves in the calling thread until :meth:`stop`; :meth:`start`
    serves in a thread of its own. Everything but :meth:`stop` runs in the
    loop's thread.

    Parameters
    ----------
    listeners : the public endpoints, their sockets and TLS settings.
    pki : issues the loopback hop's client certificates.
    limits : what a pending handshake may cost.
    upstream_port : Zenoh's internal TLS listener.
    log : where the front's lines go.
    on_forward : told (the loopback connection's front end, the client's
        address), both ``tls/HOST:PORT``, before a client's first byte is relayed.
    """

    def __init__(
        self,
        listeners: Sequence[_Listener],
        pki: InternalPki,
        limits: FrontLimits,
        upstream_port: int,
        log: logging.Logger,
        on_forward: Callable[[str, str], None],
    ) -> None:
        self.limits = limits
        self.pki = pki
        self._log = log
        self._listeners = list(listeners)
        self._upstream_port = upstream_port
        self._on_forward = on_forward
        self.counts = FrontCounts()
        self._loop = asyncio.new_event_loop()
        self._loop.set_exception_handler(self._on_loop_error)
        self._thread: threading.Thread | None = None
        # Pending handshakes, oldest first, in all and by source address.
        self._pending: dict[_Handshake, str] = {}
        self._pending_by_addr: dict[str, dict[_Handshake, None]] = {}
        self._upstreams: set[_Handshake] = set()
        self._relays: set[_Relay] = set()
        self._buckets = KeyedBuckets(
            limits.handshakes_per_s_per_address,
            limits.handshake_burst_per_address,
            limits.handshakes_per_s,
        )
        self._unwarned = {"dropped": 0, RATE_LIMITED: 0}
        self._last_warn_s = -WARN_PERIOD_S

    def run(self) -> None:
        """Serve in this thread until :meth:`stop`."""
        for listener in self._listeners:
            self._loop.add_reader(listener.sock.fileno(), self._accept, listener)
        try:
            self._loop.run_forever()
        finally:
            self._loop.close()

    def start(self) -> None:
        """Serve in a thread of its own."""
        self._thread = threading.Thread(target=self.run, name="tls-front", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop listening and close every connection (from any thread)."""
        loop = self._loop

        def shutdown() -> None:
            self.counts.cpu_s = time.thread_time()
            for listener in self._listeners:
                loop.remove_reader(listener.sock.fileno())
            for hs in [*self._pending, *self._upstreams]:
                hs.cancel()
            for relay in list(self._relays):
                relay.close()
            loop.stop()

        if not loop.is_closed():
            loop.call_soon_threadsafe(shutdown)
        if self._thread is not None:
            self._thread.join(5.0)

    # --- in the front's thread -------------------------------------------------

    def _on_loop_error(self, loop: asyncio.AbstractEventLoop, context: dict[str, object]) -> None:
        # A callback's error ends that connection's service, never the front's; say so.
        self._log.error("TLS front: %s", context.get("message"), exc_info=context.get("exception"))  # type: ignore[arg-type]

    def _accept(self, listener: _Listener) -> None:
        assert self._loop is not None
        for _ in range(ACCEPT_BATCH):
            try:
                sock, addr = listener.sock.accept()
            except BlockingIOError:
                return
            except OSError as exc:
                # Out of descriptors, say: the others are still served.
                self._log.warning("TLS front: accept: %s", exc)
                return
            self.counts.accepted += 1
            try:
                sock.setblocking(False)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                tls_sock = listener.context.wrap_socket(
                    sock, server_side=True, do_handshake_on_connect=False
                )
            except OSError:
                sock.close()
                self._fail("accept")
                continue
            hs = _Handshake(
                _Conn(self._loop, tls_sock),
                listener.tls.handshake_timeout_s,
                functools.partial(self._handshaken, listener=listener, addr=addr),
                self._failed,
                functools.partial(self._may_begin, str(addr[0])),
            )
            self._admit(hs, str(addr[0]))
            hs.start()

    def _admit(self, hs: _Handshake, address: str) -> None:
        """Count ``hs`` as pending; drop the oldest pending one over a limit."""
        mine = self._pending_by_addr.setdefault(address, {})
        if len(mine) >= self.limits.max_pending_per_address:
            self._drop(next(iter(mine)))
        if len(self._pending) >= self.limits.max_pending:
            self._drop(next(iter(self._pending)))
        self._pending[hs] = address
        self._pending_by_addr.setdefault(address, {})[hs] = None
        self.counts.pending = len(self._pending)

    def _done(self, hs: _Handshake) -> None:
        address = self._pending.pop(hs, None)
        if address is not None:
            mine = self._pending_by_addr.get(address)
            if mine is not None:
                mine.pop(hs, None)
                if not mine:
                    del self._pending_by_addr[address]
        self.counts.pending = len(self._pending)

    def _may_begin(self, address: str) -> bool:
        return self._buckets.take(address, time.monotonic())

    def _drop(self, hs: _Handshake) -> None:
        self._done(hs)
        hs.cancel()
        self.counts.dropped += 1
        self._warn("dropped")

    def _warn(self, what: str) -> None:
        """Count one refusal of kind ``what``; say how many at most every
        :data:`WARN_PERIOD_S` (a flood is worth knowing of, not a line each)."""
        self._unwarned[what] += 1
        now = time.monotonic()
        if now - self._last_warn_s < WARN_PERIOD_S:
            return
        lim = self.limits
        self._log.warning(
            "TLS front: %d pending handshakes dropped (over %d from one address or %d in "
            "all; the oldest go first), %d refused (over %g a second from one address or "
            "%g in all) since the last such line",
            self._unwarned["dropped"],
            lim.max_pending_per_address,
            lim.max_pending,
            self._unwarned[RATE_LIMITED],
            lim.handshakes_per_s_per_address,
            lim.handshakes_per_s,
        )
        self._unwarned = dict.fromkeys(self._unwarned, 0)
        self._last_warn_s = now

    def _fail(self, reason: str) -> None:
        self.counts.failed += 1
        self.counts.by_reason[reason] = self.counts.by_reason.get(reason, 0) + 1

    def _failed(self, hs: _Handshake, reason: str) -> None:
        self._done(hs)
        if reason == "timed out":
            self.counts.timed_out += 1
        elif reason == RATE_LIMITED:
            self.counts.limited += 1
            self._warn(RATE_LIMITED)
        else:
            self._fail(reason)

    def _handshaken(self, hs: _Handshake, *, listener: _Listener, addr: tuple[object, ...]) -> None:
        """A client finished its handshake: connect to Zenoh on its behalf."""
        self._done(hs)
        client = hs.conn
        assert self._loop is not None and isinstance(client.sock, ssl.SSLSocket)
        name, not_after = _peer_identity(client.sock)
        if listener.tls.mtls and name is None:
            client.close()
            self._fail("no common name")
            return
        if not_after is not None and listener.ca_expiry is not None:
            not_after = min(not_after, listener.ca_expiry)
        if not listener.tls.close_on_expiry:
            not_after = None
        try:
            ctx = self.pki.client_context(name, not_after)
            raw = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            raw.setblocking(False)
            raw.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            up_sock = ctx.wrap_socket(
                raw, server_hostname=INTERNAL_HOST, do_handshake_on_connect=False
            )
            err = up_sock.connect_ex((INTERNAL_HOST, self._upstream_port))
        except (OSError, ValueError) as exc:
            self._log.debug("TLS front: cannot forward %s: %s", _locator(addr), exc)
            client.close()
            self.counts.upstream_failed += 1
            return
        if err not in (0, errno.EINPROGRESS):
            up_sock.close()
            client.close()
            self.counts.upstream_failed += 1
            return
        upstream = _Conn(self._loop, up_sock)

        def connected() -> None:
            err = up_sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
            if err:
                upstream.close()
                client.close()
                self.counts.upstream_failed += 1
                return
            uhs = _Handshake(
                upstream,
                listener.tls.handshake_timeout_s,
                functools.partial(self._forward, client=client, addr=addr, not_after=not_after),
                functools.partial(self._upstream_failed, client=client),
            )
            self._upstreams.add(uhs)
            uhs.start()

        # Closing the client meanwhile ends nothing here: the relay finds it closed.
        upstream.wait_write(connected)

    def _upstream_failed(self, uhs: _Handshake, reason: str, *, client: _Conn) -> None:
        self._upstreams.discard(uhs)
        client.close()
        self.counts.upstream_failed += 1
        self._log.debug("TLS front: Zenoh's listener refused a forwarded connection: %s", reason)

    def _forward(
        self,
        uhs: _Handshake,
        *,
        client: _Conn,
        addr: tuple[object, ...],
        not_after: datetime.datetime | None,
    ) -> None:
        assert self._loop is not None
        self._upstreams.discard(uhs)
        upstream = uhs.conn
        if client.closed:
            upstream.close()
            return
        self._on_forward(_locator(upstream.sock.getsockname()), _locator(addr))
        relay = _Relay(client, upstream, self._relays.discard)
        self._relays.add(relay)
        self.counts.forwarded += 1
        if not_after is not None:
            delay_s = (not_after - datetime.datetime.now(datetime.UTC)).total_seconds()
            relay.expiry = self._loop.call_later(max(0.0, delay_s), self._expire, relay)
        relay.start()

    def _expire(self, relay: _Relay) -> None:
        self.counts.closed_on_expiry += 1
        relay.close()


def _b64(data: bytes | None) -> str | None:
    return None if data is None else base64.b64encode(data).decode("ascii")


def _unb64(text: str | None) -> bytes | None:
    return None if text is None else base64.b64decode(text)


class TlsFront:
    """The router's TLS front: its settings, its public endpoints and its process.

    ``__init__`` reads the TLS settings and binds the public endpoints (so a bad
    setting or an endpoint in use is an error before Zenoh starts);
    :meth:`internal_endpoint` is what Zenoh must listen on; :meth:`start` listens
    and serves, forwarding to Zenoh's listener on ``INTERNAL_HOST:upstream_port``;
    :meth:`stop` closes everything.

    The loop (:class:`FrontServer`) runs in a process of its own (``python -m
    tp_common.tlsfront``, handed the listening sockets, ended with the router
    however it ends): in the router's process it would share Python's lock with
    the audit's reader of Zenoh's log, and each message would wait for it (2.5
    hand-overs of the lock per message relayed, measured). ``own_process=False``
    runs it in a thread instead (the loopback tests do).

    Parameters
    ----------
    endpoints : the public ``tls/`` endpoints.
    link_tls : the Zenoh config's ``transport/link/tls`` (as JSON data).
    limits : what a pending handshake may cost.
    log : where the front's lines go.

    Raises
    ------
    FrontError
        Bad TLS settings, mixed mutual and one-sided TLS, or an endpoint in use.
    """

    def __init__(
        self,
        endpoints: Sequence[str],
        link_tls: dict[str, object],
        limits: FrontLimits,
        log: logging.Logger,
        *,
        own_process: bool = True,
    ) -> None:
        self.limits = limits
        self._log = log
        self._own_process = own_process
        self.pki = InternalPki()
        parsed = [TlsEndpoint.parse(e) for e in endpoints]
        settings = [ServerTls.resolve(e, link_tls, limits) for e in parsed]
        if len({(t.mtls, t.close_on_expiry) for t in settings}) > 1:
            # One internal listener serves them all, with one setting.
            raise FrontError("the TLS endpoints differ in enable_mtls or close_link_on_expiration")
        self._tls = settings
        contexts = [server_context(t) for t in settings]  # checked here, made again there
        sockets: list[socket.socket] = []
        try:
            for ep in parsed:
                sockets.append(_bind(ep))
        except FrontError:
            for sock in sockets:
                sock.close()
            raise
        self._listeners = [
            _Listener(sock, ctx, t, _ca_expiry(t.ca_pem))
            for sock, ctx, t in zip(sockets, contexts, settings, strict=True)
        ]
        #: The public endpoints as bound (a port 0 replaced by the one given).
        self.bound = [_locator(sock.getsockname()) for sock in sockets]
        self._clients: LruDict[str, str] = LruDict(MAX_REMEMBERED)
        self._clients_lock = threading.Lock()
        self._server: FrontServer | None = None
        self._child: subprocess.Popen[bytes] | None = None
        self._reader: threading.Thread | None = None
        self._ready = threading.Event()
        self._final: FrontCounts | None = None

    @property
    def counts(self) -> FrontCounts:
        """What the front did: live in a thread, as it stopped in its own process."""
        if self._server is not None:
            return self._server.counts
        return self._final or FrontCounts()

    def internal_endpoint(self, port: int) -> str:
        """Zenoh's internal TLS listen endpoint on ``port``."""
        opts = self.pki.listener_options(self._tls[0].mtls, self._tls[0].close_on_expiry)
        return f"tls/{INTERNAL_HOST}:{port}#{opts}"

    def client_of(self, locator: str) -> str | None:
        """The client's address (``tls/HOST:PORT``) behind the loopback connection
        whose front end is ``locator`` (a Zenoh link's ``dst``), if it is one of ours."""
        with self._clients_lock:
            return self._clients.get(locator)

    def _remember(self, front_end: str, client: str) -> None:
        with self._clients_lock:
            self._clients.put(front_end, client)

    def start(self, upstream_port: int) -> None:
        """Listen on the public endpoints and serve them, forwarding to Zenoh on
        ``upstream_port``. Call it from a thread that lives as long as the front
        (the main thread): the front's process ends with that thread.

        Raises
        ------
        FrontError
            An endpoint was taken since it was bound, or the front's process
            did not start.
        """
        for listener, ep in zip(self._listeners, self.bound, strict=True):
            try:
                listener.sock.listen(LISTEN_BACKLOG)
            except OSError as exc:
                raise FrontError(f"cannot listen on {ep}: {exc.strerror}") from None
        if not self._own_process:
            self._server = FrontServer(
                self._listeners, self.pki, self.limits, upstream_port, self._log, self._remember
            )
            self._server.start()
            return
        ca_pem, ca_key_pem = self.pki.ca_pems()
        spec = {
            "upstream_port": upstream_port,
            "limits": dataclasses.asdict(self.limits),
            "ca_pem": _b64(ca_pem),
            "ca_key_pem": _b64(ca_key_pem),
            "log_level": self._log.getEffectiveLevel(),
            "listeners": [
                {
                    "fd": listener.sock.fileno(),
                    "ca_pem": _b64(t.ca_pem),
                    "cert_pem": _b64(t.cert_pem),
                    "key_pem": _b64(t.key_pem),
                    "mtls": t.mtls,
                    "close_on_expiry": t.close_on_expiry,
                    "handshake_timeout_s": t.handshake_timeout_s,
                }
                for listener, t in zip(self._listeners, self._tls, strict=True)
            ],
        }
        fds = [listener.sock.fileno() for listener in self._listeners]
        for fd in fds:
            os.set_inheritable(fd, True)
        self._child = subprocess.Popen(
            [sys.executable, "-m", "tp_common.tlsfront"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            pass_fds=fds,
            preexec_fn=die_with_parent(),  # between fork and exec: prctl and getppid only
        )
        assert self._child.stdin is not None
        self._child.stdin.write(json.dumps(spec).encode() + b"\n")
        self._child.stdin.flush()
        self._reader = threading.Thread(target=self._read_child, name="tls-front-out", daemon=True)
        self._reader.start()
        if not self._ready.wait(CHILD_START_S) or self._child.poll() is not None:
            self.stop()
            raise FrontError("the TLS front's process did not start (its error is above)")

    def _read_child(self) -> None:
        child = self._child
        assert child is not None and child.stdout is not None
        for raw in child.stdout:
            kind, _, rest = raw.decode("utf-8", "replace").rstrip("\n").partition(" ")
            if kind == "forward":
                front_end, _, client = rest.partition(" ")
                self._remember(front_end, client)
            elif kind == "ready":
                self._ready.set()
            elif kind == "counts":
                data = json.loads(rest)
                self._final = FrontCounts(**data)

    def stop(self) -> None:
        """Stop serving and close every connection."""
        if self._server is not None:
            self._server.stop()
        child = self._child
        if child is not None:
            assert child.stdin is not None
            try:
                child.stdin.close()  # the front's process ends at the end of its input
            except OSError:
                pass
            try:
                child.wait(CHILD_STOP_S)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
            if self._reader is not None:
                self._reader.join(CHILD_STOP_S)
        for listener in self._listeners:
            listener.sock.close()


def _child_main() -> int:
    """``python -m tp_common.tlsfront``: the front's process, started by
    :meth:`TlsFront.start` (its specification on the first line of stdin, the
    listening sockets inherited). It writes ``ready``, then ``forward FRONT_END
    CLIENT`` for each client forwarded, and ``counts JSON`` as it ends, which it
    does at the end of its stdin or on SIGTERM (SIGINT is the router's)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    spec = json.loads(sys.stdin.buffer.readline())
    logging.basicConfig(
        level=int(spec["log_level"]),
        format="%(asctime)s tp-router %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )
    log = logging.getLogger("tp-router")
    limits = FrontLimits(**spec["limits"])
    pki = InternalPki(_unb64(spec["ca_pem"]), _unb64(spec["ca_key_pem"]))
    listeners = []
    for item in spec["listeners"]:
        tls = ServerTls(
            _unb64(item["ca_pem"]),
            _unb64(item["cert_pem"]) or b"",
            _unb64(item["key_pem"]) or b"",
            bool(item["mtls"]),
            bool(item["close_on_expiry"]),
            float(item["handshake_timeout_s"]),
        )
        sock = socket.socket(fileno=int(item["fd"]))
        sock.setblocking(False)
        listeners.append(_Listener(sock, server_context(tls), tls, _ca_expiry(tls.ca_pem)))
    out_lock = threading.Lock()

    def say(line: str) -> None:
        with out_lock:
            sys.stdout.write(line + "\n")
            sys.stdout.flush()

    server = FrontServer(
        listeners,
        pki,
        limits,
        int(spec["upstream_port"]),
        log,
        lambda front_end, client: say(f"forward {front_end} {client}"),
    )

    def wait_for_the_end() -> None:
        sys.stdin.buffer.read()  # returns at the router's close, or its end
        server.stop()

    threading.Thread(target=wait_for_the_end, name="tls-front-input", daemon=True).start()
    signal.signal(signal.SIGTERM, lambda _sig, _frame: server.stop())
    say("ready")
    started_cpu_s = time.process_time()
    server.run()
    counts = dataclasses.asdict(server.counts)
    counts["cpu_s"] = time.process_time() - started_cpu_s  # serving only, not starting
    say("counts " + json.dumps(counts))
    return 0


def _peer_identity(sock: ssl.SSLSocket) -> tuple[str | None, datetime.datetime | None]:
    """The common name and the expiry of the client's certificate (None, None if none)."""
    der = sock.getpeercert(binary_form=True)
    if not der:
        return None, None
    cert = x509.load_der_x509_certificate(der)
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    # As Zenoh does: the first common name is the identity.
    name = names[0].value if names else None
    return (name if isinstance(name, str) else None), cert.not_valid_after_utc


def _bind(ep: TlsEndpoint) -> socket.socket:
    """A non-blocking socket bound to ``ep``'s address (its first, as Zenoh binds),
    not listening yet: a client that connects before the router is up is refused,
    as it would be by Zenoh, rather than left waiting."""
    try:
        infos = socket.getaddrinfo(ep.host, ep.port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise FrontError(f"cannot listen on {ep.text}: {exc.strerror}") from None
    family, _, _, _, sockaddr = infos[0]
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(sockaddr)
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise FrontError(
                f"cannot listen on {ep.text}: address already in use (another run on this "
                "port? choose another with --listen/--connect or [zenoh] endpoint)"
            ) from None
        raise FrontError(f"cannot listen on {ep.text}: {exc.strerror}") from None
    sock.setblocking(False)
    return sock


def tls_listen_endpoints(endpoints: Sequence[str]) -> tuple[list[str], list[str]]:
    """``endpoints`` split into (TLS ones, the others)."""
    tls = [e for e in endpoints if e.startswith("tls/")]
    return tls, [e for e in endpoints if not e.startswith("tls/")]


__all__ = [
    "FrontCounts",
    "FrontError",
    "FrontLimits",
    "InternalPki",
    "ServerTls",
    "TlsEndpoint",
    "TlsFront",
    "tls_listen_endpoints",
]


if __name__ == "__main__":
    sys.exit(_child_main())
