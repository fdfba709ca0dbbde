"""The operator's display serves rerun's web viewer on a free loopback port: on
loopback only, with its page's process ended with the display, and a port
taken after the run's check costs the viewer, not the run."""

from __future__ import annotations

import logging
import os
import socket
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from operator_site.display import Display
from operator_site.web_viewer import WebViewer
from tp_common.config import load_config
from tp_common.session import free_port


def _entities(rrd: Path) -> set[str]:
    from rerun.chunk import RrdReader

    reader = RrdReader(rrd)
    assert reader.blueprints(), "no default blueprint"
    return {chunk.entity_path for chunk in reader.stream()}


def listening(port: int) -> set[str]:
    """The addresses a TCP socket of this host listens on at ``port``
    (``/proc/net/tcp`` and ``tcp6``: "0.0.0.0", "127.0.0.1", "::", ...)."""
    found = set()
    for name, width in (("tcp", 8), ("tcp6", 32)):
        try:
            rows = Path(f"/proc/net/{name}").read_text().splitlines()[1:]
        except FileNotFoundError:
            continue
        for row in rows:
            local, state = row.split()[1], row.split()[3]
            addr, hexport = local.split(":")
            if state != "0A" or int(hexport, 16) != port:  # 0A: LISTEN
                continue
            raw = bytes.fromhex(addr)
            # Each 32-bit word is in the host's byte order.
            words = b"".join(raw[i : i + 4][::-1] for i in range(0, width // 2, 4))
            family = socket.AF_INET if width == 8 else socket.AF_INET6
            found.add(socket.inet_ntop(family, words))
    return found


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return not Path(f"/proc/{pid}/stat").read_text().split(") ")[1].startswith("Z")


def test_display_serves_the_web_viewer_on_loopback_only(tmp_path: Path) -> None:
    """``--viewer web``: the page and its gRPC server listen on 127.0.0.1 only
    (rerun's own ``serve_web_viewer`` listens on 0.0.0.0), the page answers, the
    recording is still saved, and the page's process ends with the display."""
    cfg = load_config(None)
    viewer = WebViewer(web_port=free_port(), grpc_port=free_port())
    display = Display(tmp_path / "op.rrd", cfg.robot, cfg.remote.room, viewer)
    page = display._page
    try:
        assert page is not None
        assert display.viewer_url == (
            f"http://127.0.0.1:{viewer.web_port}/?url="
            f"rerun+http://127.0.0.1:{viewer.grpc_port}/proxy"
        )
        with urllib.request.urlopen(f"http://127.0.0.1:{viewer.web_port}/", timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read().lower()
        assert listening(viewer.web_port) == {"127.0.0.1"}
        assert listening(viewer.grpc_port) == {"127.0.0.1"}
        display.frame(0.0, {"asekf": np.zeros(3)})
    finally:
        display.close(0.0)
    assert not _alive(page.pid) and not listening(viewer.web_port)
    assert "/world/robots/asekf" in _entities(tmp_path / "op.rrd")


@pytest.mark.parametrize("which", ["web_port", "grpc_port"])
def test_a_viewer_port_taken_after_the_check_costs_the_viewer_not_the_run(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, which: str
) -> None:
    caplog.set_level(logging.WARNING, logger="tp-operator")
    cfg = load_config(None)
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        ports = {"web_port": free_port(), "grpc_port": free_port(), which: held.getsockname()[1]}
        display = Display(tmp_path / "op.rrd", cfg.robot, cfg.remote.room, WebViewer(**ports))
        display.frame(0.0, {"asekf": np.zeros(3)})
        display.close(0.0)
    assert display.viewer_url == ""
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("web viewer:")]
    assert len(lines) == 1 and "the run goes on without it" in lines[0], lines
    assert "/world/robots/asekf" in _entities(tmp_path / "op.rrd")


def _this_hosts_address() -> str | None:
    """An address of this host that is not loopback, if it has one."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.1", 9))  # no packet is sent: only the route is looked up
        except OSError:
            return None
        addr = str(s.getsockname()[0])
    return None if addr.startswith("127.") or addr == "0.0.0.0" else addr


def test_a_viewer_told_to_listen_elsewhere_listens_there_and_its_page_may_read(
    tmp_path: Path,
) -> None:
    """``--viewer-bind ADDRESS``: both servers on that address only, and the gRPC
    server lets the page, served from there, read the run (CORS: by itself it lets
    in only localhost's pages)."""
    addr = _this_hosts_address()
    if addr is None:
        pytest.skip("this host has no address but loopback")
    cfg = load_config(None)
    viewer = WebViewer(addr, free_port(addr), free_port(addr))
    display = Display(tmp_path / "op.rrd", cfg.robot, cfg.remote.room, viewer)
    try:
        assert display.viewer_url.startswith(f"http://{addr}:{viewer.web_port}/?url=")
        assert listening(viewer.web_port) == {addr} and listening(viewer.grpc_port) == {addr}
        preflight = urllib.request.Request(
            f"http://{addr}:{viewer.grpc_port}/rerun.sdk_comms.v1alpha1.MessageProxyService/"
            "ReadMessages",
            method="OPTIONS",
            headers={"Origin": viewer.origin, "Access-Control-Request-Method": "POST",
                     "Access-Control-Request-Headers": "content-type,x-grpc-web"},
        )  # fmt: skip
        with urllib.request.urlopen(preflight, timeout=10) as r:
            assert r.headers.get("Access-Control-Allow-Origin") == viewer.origin
    finally:
        display.close(0.0)
