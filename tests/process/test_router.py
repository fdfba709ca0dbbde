"""``tp-router``: the run with every process in client mode through one Zenoh router.

Also the helpers the other multi-host tests (``test_security``, ``test_netns``)
share: a short run config, waiting for a listener, the operator's short loop.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from conftest import free_port, start, write_config
from test_loop import PoseProbe

from tp_common.session import join

#: Constant downlink delay of the short runs (s).
DELAY_S = 0.1
#: Length of the one raster leg the operator drives (m).
LEG_M = 0.5


def short_run_config(tmp_path: Path, endpoint: str) -> Path:
    """A run of one short raster leg with a constant downlink delay."""
    return write_config(
        tmp_path / "run.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
[channel.downlink.delay]
model = "constant"
mean_s = {DELAY_S}
[operator]
out_dir = "{tmp_path / "runs"}"
settle_s = 0.5
[operator.raster]
legs = 1
leg_m = {LEG_M}
""",
    )


def wait_listening(
    host: str, port: int, proc: subprocess.Popen[str], timeout_s: float = 20
) -> None:
    """Wait until something accepts TCP connections on ``host:port``; fail if ``proc`` ends."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"exited with {proc.returncode}: {proc.communicate()[1]}")
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.2)
            if s.connect_ex((host, port)) == 0:
                return
        time.sleep(0.05)
    raise AssertionError(f"nothing listens on {host}:{port} after {timeout_s} s")


def stop_ok(p: subprocess.Popen[str], sig: int = signal.SIGINT) -> tuple[str, str]:
    """Stop ``p`` with ``sig``; it must exit with status 0. Returns (stdout, stderr)."""
    p.send_signal(sig)
    try:
        out, err = p.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate()
        raise AssertionError(f"{p.args[:3]} did not stop on {sig!r}: {err}") from None
    assert p.returncode == 0, err
    return out, err


@contextlib.contextmanager
def tls_router_at(config: Path, *flags: str) -> Iterator[tuple[str, subprocess.Popen[str]]]:
    """``tp-router`` with mutual TLS (and the ACL) of the json5 ``config`` on a
    free loopback port, listening, with more ``flags``: its endpoint and process
    (killed at the end if still running)."""
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    router = start("tp_common.router", "--zenoh-config", str(config), "--listen", ep, *flags)
    try:
        wait_listening("127.0.0.1", port, router)
        yield ep, router
    finally:
        if router.poll() is None:
            router.kill()
            router.wait()


def run_operator_leg(
    operator: subprocess.Popen[str], tmp_path: Path, timeout_s: float = 90
) -> dict[str, dict[str, float]]:
    """Wait for the operator's short run; check it and return its metrics."""
    out, err = operator.communicate(timeout=timeout_s)
    assert operator.returncode == 0, err
    assert "asekf" in out and "ekf" in out
    run_dir = next((tmp_path / "runs").iterdir())
    metrics = json.loads((run_dir / "metrics.json").read_text())["metrics"]
    # The estimators saw the delayed poses, stamped, and the truth: the AS-EKF
    # compensates the delay the EKF does not (the figures themselves are test_loop's).
    for name in ("ekf", "asekf"):
        assert math.isfinite(metrics[name]["rmse_mm"]), metrics
    assert metrics["asekf"]["rmse_mm"] < 0.5 * metrics["ekf"]["rmse_mm"], metrics
    return dict(metrics)


def client_session(endpoint: str, config_file: Path | None = None) -> zenoh.Session:
    """A test session in client mode to the router at ``endpoint`` (optionally from a file)."""
    return join(endpoint, "client", str(config_file) if config_file else "")


def test_loop_runs_with_every_process_a_client_of_tp_router(
    tmp_path: Path, procs: list[subprocess.Popen[str]]
) -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    # [zenoh] endpoint is the router's too: a process that still listened there
    # in client mode would fail with "address already in use".
    cfg = str(short_run_config(tmp_path, ep))
    router = start("tp_common.router", "--listen", ep)
    procs.append(router)
    wait_listening("127.0.0.1", port, router)
    flags = ["--config", cfg, "--mode", "client", "--connect", ep]
    channel = start("channel", *flags)
    procs.append(channel)
    remote = start("remote_site", *flags)
    procs.append(remote)
    session = client_session(ep)
    try:
        probe = PoseProbe(session)
        probe.wait_for(200, timeout_s=30)
        x0 = probe.truth[-1].x
        # The delayed poses came through the channel, via the router.
        assert min(probe.ages_s[-100:]) >= DELAY_S
        operator = start("operator_site", *flags)
        procs.append(operator)
        run_operator_leg(operator, tmp_path)
        assert 0.5 * LEG_M < probe.truth[-1].x - x0 < 1.5 * LEG_M  # it drove the leg
    finally:
        session.close()
    assert "forwarded" in stop_ok(channel)[0]
    assert "steps" in stop_ok(remote)[0]
    stop_ok(router, signal.SIGTERM)


def test_router_stops_cleanly_on_sigint(procs: list[subprocess.Popen[str]]) -> None:
    port = free_port()
    router = start("tp_common.router", "--listen", f"tcp/127.0.0.1:{port}")
    procs.append(router)
    wait_listening("127.0.0.1", port, router)
    _, err = stop_ok(router)
    assert "Traceback" not in err


def test_router_port_in_use_is_one_clear_line(procs: list[subprocess.Popen[str]]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        out = subprocess.run(
            [sys.executable, "-m", "tp_common.router", "--listen", f"tcp/127.0.0.1:{port}"],
            capture_output=True,
            text=True,
            timeout=30,
        )
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert lines == [
        f"tp-router: cannot listen on tcp/127.0.0.1:{port}: address already in use "
        "(another run on this port? choose another with --listen/--connect or [zenoh] endpoint)"
    ], out.stderr


def test_router_bad_endpoint_is_one_clear_line() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "tp_common.router", "--listen", "127.0.0.1:7447"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        "tp-router: --listen 127.0.0.1:7447: Endpoints must be of the form "
        "<protocol>/<address>[?<metadata>][#<config>]: 127.0.0.1:7447"
    ]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (None, "No such file or directory"),
        ("{ mode: ", "line 1, column 9: expected array"),
        (
            '{ transport: { link: { tls: { root_ca_certificate: "/nonexistent/ca.pem" } } }, '
            'listen: { endpoints: ["tls/127.0.0.1:0"] } }',
            # tp-router's TLS front reads the TLS settings before Zenoh does.
            "cannot listen on tls/127.0.0.1:0: root_ca_certificate /nonexistent/ca.pem: "
            "No such file or directory",
        ),
    ],
)
def test_router_bad_zenoh_config_is_one_clear_line(
    tmp_path: Path, text: str | None, expected: str
) -> None:
    path = tmp_path / "zenoh.json5"
    if text is not None:
        path.write_text(text)
    out = subprocess.run(
        [sys.executable, "-m", "tp_common.router", "--zenoh-config", str(path)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tp-router: ") and expected in lines[0], lines
