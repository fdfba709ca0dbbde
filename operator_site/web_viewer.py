"""The rerun web viewer of ``tp-operator --viewer web``: where it listens, the
check that it can, and its page served from a child process.

Decisions made here:

* The viewer is two servers: the page (HTTP, :attr:`WebViewer.web_port`) and the
  gRPC server the page reads the run from (:attr:`WebViewer.grpc_port`, a sink
  of the operator's recording, :class:`operator_site.display.Display`). Neither
  has a token: whoever reaches them sees the run. So both listen on
  :attr:`WebViewer.host`, 127.0.0.1 unless told otherwise
  (``--viewer-bind``), and another address is warned about once.
* rerun-sdk 0.41's ``serve_web_viewer`` takes no address and listens on every
  interface (0.0.0.0); only the gRPC sink (``GrpcServerSink(bind_ip, port)``)
  and the ``rerun`` binary (``--bind``) take one. So the page is served by the
  binary the SDK ships, ``rerun --serve-web --bind HOST --web-viewer-port PORT
  URL``, which given the gRPC server's URL serves the page only, in a child
  process (:class:`PageServer`).
* The ports are checked before the run starts (:meth:`WebViewer.checked`, from
  ``tp-operator``'s entry point): one taken is one line and exit status 2, with
  nothing started and no run folder made. Taken in the moment between the
  check and the run's display, the run goes on without the viewer and says so
  (a run is not given up for its viewer).
* The page's process dies with the operator, even with a SIGKILL
  (:func:`tp_common.children.die_with_parent`: the signal is kept across the
  ``exec`` into ``rerun``). This module, run as the child, puts it below the
  control loop first (nice :data:`PAGE_NICE`, not held to a pinned operator's
  CPU) and then becomes ``rerun``. Not SCHED_IDLE, as the renderer: on a busy
  machine (load 20 on two cores) the page's server then never got to listen,
  and it costs nothing while no browser asks.
"""

from __future__ import annotations

import contextlib
import importlib.util
import ipaddress
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from tp_common.children import die_with_parent
from tp_common.cpu import unpin_child

log = logging.getLogger("tp-operator")

#: How long the page's process may take to listen (s).
START_TIMEOUT_S = 10.0
#: How long it is given to end when asked (s) before it is killed.
STOP_TIMEOUT_S = 2.0
#: The page's process runs at this nice value: below the control loop.
PAGE_NICE = 10


def _wildcard(host: str) -> bool:
    return ipaddress.ip_address(host).is_unspecified


@dataclass(frozen=True)
class WebViewer:
    """Where the web viewer listens: its page and its gRPC server, on one host.

    A port of 0 is a free one, chosen by :meth:`checked`.
    """

    #: The IP address both listen on (``--viewer-bind``).
    host: str = "127.0.0.1"
    #: The page's port (``--viewer-web-port``).
    web_port: int = 9090
    #: The gRPC server's port (``--viewer-grpc-port``).
    grpc_port: int = 9876

    def __post_init__(self) -> None:
        ipaddress.ip_address(self.host)  # ValueError: not an IP address
        for port in (self.web_port, self.grpc_port):
            if not 0 <= port <= 65535:
                raise ValueError(f"port {port} is not from 0 to 65535")

    @property
    def shown_host(self) -> str:
        """The host in the viewer's addresses (this host's loopback for a wildcard)."""
        host = "127.0.0.1" if _wildcard(self.host) else self.host
        return f"[{host}]" if ":" in host else host

    @property
    def grpc_url(self) -> str:
        """The gRPC server's address, as the page connects to it."""
        return f"rerun+http://{self.shown_host}:{self.grpc_port}/proxy"

    @property
    def url(self) -> str:
        """The page's address, with the gRPC server's."""
        return f"http://{self.shown_host}:{self.web_port}/?url={self.grpc_url}"

    @property
    def origin(self) -> str:
        """The page's origin, which the gRPC server lets read the run (CORS; it lets
        in localhost's by itself): any host's at the page's port for a wildcard."""
        host = "*" if _wildcard(self.host) else self.shown_host
        return f"http://{host}:{self.web_port}"

    @property
    def loopback(self) -> bool:
        """Whether only this host can reach the viewer."""
        return ipaddress.ip_address(self.host).is_loopback

    def checked(self) -> WebViewer:
        """This viewer with each port 0 replaced by a free one, once both ports
        were found free on :attr:`host`.

        Raises
        ------
        ConfigError
            Naming the flag and the port that cannot be listened on, and why.
        """
        # Not at the top: the page's process, which runs this module, needs none of it.
        from tp_common.config import ConfigError

        if self.grpc_port and self.grpc_port == self.web_port:
            raise ConfigError("--viewer-grpc-port", self.grpc_port,
                              "must differ from --viewer-web-port")  # fmt: skip
        with contextlib.ExitStack() as held:  # both at once: two free ports differ
            ports = []
            for flag, port in (("--viewer-web-port", self.web_port),
                               ("--viewer-grpc-port", self.grpc_port)):  # fmt: skip
                try:
                    ports.append(probe(held, self.host, port))
                except OSError as exc:
                    reason = exc.strerror or str(exc)
                    raise ConfigError(
                        flag, port, f"the web viewer cannot listen on {self.host}:{port} ({reason})"
                    ) from None
        return replace(self, web_port=ports[0], grpc_port=ports[1])


def probe(held: contextlib.ExitStack, host: str, port: int) -> int:
    """Listen on ``host``:``port`` (a name or an address; port 0: a free one) as a
    server would, ``SO_REUSEADDR`` set (a connection of an earlier run still
    closing does not count), and keep the socket in ``held``; the port.

    Raises
    ------
    OSError
        When it cannot (taken, not an address of this host, a privileged port).
    """
    try:
        family, kind, proto, _, addr = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[0]
    except socket.gaierror as exc:
        raise OSError(exc.errno, exc.strerror) from None
    s = held.enter_context(socket.socket(family, kind, proto))
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(addr)
    s.listen()
    return int(s.getsockname()[1])


def rerun_binary() -> Path:
    """The ``rerun`` binary the SDK ships (package ``rerun_cli``)."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or spec.origin is None:
        raise FileNotFoundError("the rerun_cli package (rerun-sdk) is not installed")
    return Path(spec.origin).with_name("rerun")


class PageServer:
    """The web viewer's page, served by ``rerun`` in a child process of this thread
    (the operator's main thread: ``PR_SET_PDEATHSIG`` watches the thread that
    started it)."""

    def __init__(self, viewer: WebViewer, proc: subprocess.Popen[bytes]) -> None:
        self.viewer = viewer
        self._proc = proc

    @classmethod
    def start(cls, viewer: WebViewer, timeout_s: float = START_TIMEOUT_S) -> PageServer | None:
        """Serve the page; ``None`` (with a warning) if it did not listen within
        ``timeout_s``: the run goes on without it."""
        argv = [str(rerun_binary()), "--serve-web", "--bind", viewer.host,
                "--web-viewer-port", str(viewer.web_port), viewer.grpc_url]  # fmt: skip
        proc = subprocess.Popen(
            [sys.executable, "-m", __name__, *argv],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            # It keeps nothing worth a clean end: killed at once.
            preexec_fn=die_with_parent(signal.SIGKILL),
        )
        server = cls(viewer, proc)
        host = "127.0.0.1" if _wildcard(viewer.host) else viewer.host
        deadline = time.monotonic() + timeout_s
        while proc.poll() is None and time.monotonic() < deadline:
            try:
                socket.create_connection((host, viewer.web_port), timeout=0.5).close()
                return server
            except OSError:
                time.sleep(0.02)
        why = f"ended ({proc.returncode})" if proc.poll() is not None else "did not start"
        log.warning("web viewer: its page server %s on %s:%d; the run goes on without it",
                    why, viewer.host, viewer.web_port)  # fmt: skip
        server.close()
        return None

    @property
    def pid(self) -> int:
        """The page's process."""
        return self._proc.pid

    def close(self) -> None:
        """Stop serving the page."""
        proc = self._proc
        if proc.poll() is None:
            proc.terminate()
        try:
            proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _become(argv: Sequence[str]) -> None:
    """In the child: step below the control loop, then exec ``argv``."""
    # A Ctrl-C in a terminal reaches the whole process group: the operator decides
    # when the page stops.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    unpin_child()
    os.nice(PAGE_NICE)
    os.execv(argv[0], list(argv))


if __name__ == "__main__":
    _become(sys.argv[1:])


__all__ = ["PageServer", "WebViewer", "probe", "rerun_binary"]
