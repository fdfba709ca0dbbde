"""``tp-operator --viewer web`` as a user runs it: a port it cannot listen on is
one line and exit status 2 before anything starts, with no run folder left
behind; a viewer that runs listens on loopback only and dies with the operator,
even a SIGKILLed one."""

from __future__ import annotations

import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest
from conftest import start, write_config
from test_operator_loopback import _this_hosts_address, listening

from tp_common.session import free_port


def _config(
    tmp_path: Path, endpoint: str, extra: str = "", wait_s: float = 30.0, alone: bool = False
) -> Path:
    """A run's config; ``alone``: nothing listens at ``endpoint``, do not wait for it."""
    return write_config(
        tmp_path / "run.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
connect_timeout_s = {0 if alone else 60}
[operator]
out_dir = "{tmp_path / "runs"}"
wait_for_robot_s = {wait_s}
[operator.raster]
legs = 40
{extra}
""",
    )


def _operator(cfg: Path, *flags: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "operator_site", "--config", str(cfg), *flags],
        capture_output=True,
        text=True,
        timeout=60,
    )


def _errors(r: subprocess.CompletedProcess[str]) -> list[str]:
    """What ``r`` wrote to stderr, without pybullet's banner (printed when it loads)."""
    return [ln for ln in r.stderr.splitlines() if not ln.startswith("pybullet build time")]


def _hold(port: int) -> socket.socket | None:
    """A socket listening on 127.0.0.1:``port``; None if something else holds it."""
    s = socket.socket()
    try:
        s.bind(("127.0.0.1", port))
    except OSError:
        s.close()
        return None
    s.listen()
    return s


def test_the_default_viewer_port_taken_is_one_line_and_exit_2_with_nothing_left(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    """The issue's case: the robot runs, ``--viewer web``, and port 9090 is taken.
    It was a 30-line traceback once the robot answered, exit status 1 and a stray
    run folder; now it is refused before the session opens."""
    cfg = _config(tmp_path, endpoint)
    procs.append(start("channel", "--config", str(cfg)))
    procs.append(start("remote_site", "--config", str(cfg)))
    held = _hold(9090)  # None: something else has it, which is the same case
    try:
        t0 = time.monotonic()
        r = _operator(cfg, "--viewer", "web")
        took_s = time.monotonic() - t0
    finally:
        if held is not None:
            held.close()
    assert r.returncode == 2, r.stderr
    assert _errors(r) == [
        "tp-operator: config error: --viewer-web-port = 9090: the web viewer cannot listen on "
        "127.0.0.1:9090 (Address already in use)"
    ], r.stderr
    assert r.stdout == "" and not (tmp_path / "runs").exists()
    assert took_s < 15.0  # refused at once: it never waited for the robot's pose


@pytest.mark.parametrize(
    ("flags", "line"),
    [
        (("--viewer", "spawn", "--viewer-web-port", "1234"),
         "config error: --viewer-web-port = 1234: is for --viewer web"),
        (("--viewer", "web", "--viewer-bind", "localhost"),
         "config error: --viewer-bind = 'localhost': must be an IP address"),
        (("--viewer", "web", "--viewer-grpc-port", "70000"),
         "config error: --viewer-grpc-port = 70000: must be from 0 to 65535"),
        (("--viewer", "web", "--viewer-web-port", "0", "--viewer-grpc-port", "HELD"),
         "config error: --viewer-grpc-port = HELD: the web viewer cannot listen on "
         "127.0.0.1:HELD (Address already in use)"),
        (("--viewer", "web", "--viewer-bind", "203.0.113.7"),
         "config error: --viewer-web-port = 9090: the web viewer cannot listen on 203.0.113.7:"),
        (("--viewer", "web", "--ui", "web", "--viewer-web-port", "CONSOLE"),
         "config error: --viewer-web-port = CONSOLE: is the console's port"),
    ],
)  # fmt: skip
def test_a_viewer_it_cannot_serve_is_one_line_and_exit_2(
    tmp_path: Path, flags: tuple[str, ...], line: str
) -> None:
    console = free_port()
    cfg = _config(tmp_path, f"tcp/127.0.0.1:{free_port()}",
                  f'[operator.ui]\nbind = "127.0.0.1:{console}"')  # fmt: skip
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = str(held.getsockname()[1])
        swap = {"HELD": port, "CONSOLE": str(console)}
        r = _operator(cfg, *(swap.get(f, f) for f in flags))
    assert r.returncode == 2, r.stderr
    lines = _errors(r)
    want = f"tp-operator: {line.replace('HELD', port).replace('CONSOLE', str(console))}"
    assert len(lines) == 1 and lines[0].startswith(want), r.stderr
    assert r.stdout == "" and not (tmp_path / "runs").exists()


def _lines(proc: subprocess.Popen[str]) -> queue.Queue[str]:
    """The lines ``proc`` prints, as they come."""
    out: queue.Queue[str] = queue.Queue()

    def read() -> None:
        assert proc.stdout is not None
        for ln in proc.stdout:
            out.put(ln.rstrip("\n"))

    threading.Thread(target=read, daemon=True).start()
    return out


def _wait_line(lines: queue.Queue[str], prefix: str, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while True:
        ln = lines.get(timeout=max(0.01, deadline - time.monotonic()))
        if ln.startswith(prefix):
            return ln


def test_the_web_viewer_listens_on_loopback_and_dies_with_the_operator(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    """Its page and its gRPC server listen on 127.0.0.1 only (the page was on
    0.0.0.0), the page answers; the operator SIGKILLed, the page's process goes
    with it and its port is free again."""
    cfg = _config(tmp_path, endpoint)
    procs.append(start("channel", "--config", str(cfg)))
    procs.append(start("remote_site", "--config", str(cfg)))
    web, grpc = free_port(), free_port()
    operator = start("operator_site", "--config", str(cfg), "--viewer", "web",
                     "--viewer-web-port", str(web), "--viewer-grpc-port", str(grpc))  # fmt: skip
    procs.append(operator)
    line = _wait_line(_lines(operator), "tp-operator: web viewer at ", 60.0)
    assert line.endswith(f"http://127.0.0.1:{web}/?url=rerun+http://127.0.0.1:{grpc}/proxy")
    with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as r:
        assert r.status == 200
    assert listening(web) == {"127.0.0.1"} and listening(grpc) == {"127.0.0.1"}
    operator.send_signal(signal.SIGKILL)
    operator.wait(10)
    deadline = time.monotonic() + 10.0
    while listening(web) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not listening(web), "the page's process outlived the operator"


def test_a_viewer_told_to_listen_off_loopback_warns_once(tmp_path: Path) -> None:
    addr = _this_hosts_address()
    if addr is None:
        pytest.skip("this host has no address but loopback")
    cfg = _config(tmp_path, f"tcp/127.0.0.1:{free_port()}", wait_s=1.0, alone=True)
    r = _operator(cfg, "--viewer", "web", "--viewer-bind", addr, "--viewer-web-port", "0",
                  "--viewer-grpc-port", "0")  # fmt: skip
    lines = [ln for ln in _errors(r) if "not on loopback" in ln]
    assert len(lines) == 1 and f"web viewer: listening on {addr} (ports " in lines[0], r.stderr
    assert "it has no token, whoever reaches it sees the run" in lines[0]
