"""``tp-operator`` with a console it cannot serve: a bad ``[operator.ui] bind``,
a port another process holds, ``--ui none`` with the page as the source. Each
ends at once with one line naming the key and the value, and exit status 2."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import write_config

from tp_common.session import free_port

#: Nothing listens at the operator's endpoint: it goes on unconnected instead of waiting.
UNCONNECTED = "connect_timeout_s = 0"


def _operator(
    tmp_path: Path, ui_toml: str, *flags: str, zenoh_toml: str = UNCONNECTED
) -> subprocess.CompletedProcess[str]:
    cfg = write_config(
        tmp_path / "op.toml",
        f"""
[zenoh]
endpoint = "tcp/127.0.0.1:{free_port()}"
{zenoh_toml}
[operator]
source = "web"
out_dir = "{tmp_path / "runs"}"
wait_for_robot_s = 1.0
[operator.ui]
{ui_toml}
""",
    )
    return subprocess.run(
        [sys.executable, "-m", "operator_site", "--config", str(cfg), *flags],
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize(
    ("ui_toml", "flags", "line"),
    [
        ('bind = "localhost"', (), "config error: operator.ui.bind = 'localhost': must be HOST:"),
        ('bind = "127.0.0.1:80800"', (), "config error: operator.ui.bind = '127.0.0.1:80800'"),
        ("heartbeat_s = 1.0", (), "config error: operator.ui.heartbeat_s = 1.0: must be below"),
        ("", ("--ui", "none"), "config error: operator.source = 'web': drives from the console"),
    ],
)
def test_a_console_it_cannot_serve_is_one_line_and_exit_2(
    tmp_path: Path, ui_toml: str, flags: tuple[str, ...], line: str
) -> None:
    r = _operator(tmp_path, ui_toml, *flags)
    assert r.returncode == 2, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if "config error" in ln]
    assert len(errors) == 1 and errors[0].startswith(f"tp-operator: {line}"), r.stderr
    assert "Traceback" not in r.stderr and "operator console:" not in r.stdout


def test_a_port_in_use_is_one_line_and_exit_2(tmp_path: Path) -> None:
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        r = _operator(tmp_path, f'bind = "127.0.0.1:{port}"')
    assert r.returncode == 2, r.stderr
    assert f"config error: operator.ui.bind = '127.0.0.1:{port}': cannot listen (" in r.stderr
    assert "Traceback" not in r.stderr


def test_a_port_in_use_is_refused_before_the_session_opens(tmp_path: Path) -> None:
    """A client whose router is not up waits for it (``connect_timeout_s``); a console
    port that is taken is refused before that wait, not after it."""
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        t0 = time.monotonic()
        r = _operator(tmp_path, f'bind = "127.0.0.1:{port}"',
                      zenoh_toml='mode = "client"\nconnect_timeout_s = 30')  # fmt: skip
        took_s = time.monotonic() - t0
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if not ln.startswith("pybullet build time")]
    assert lines == [f"tp-operator: config error: operator.ui.bind = '127.0.0.1:{port}': "
                     "cannot listen (Address already in use)"], r.stderr  # fmt: skip
    assert took_s < 20.0 and not (tmp_path / "runs").exists()


@pytest.mark.parametrize(("bind", "warned"), [("0.0.0.0:0", True), ("127.0.0.1:0", False)])
def test_a_console_off_loopback_warns_once_at_start(
    tmp_path: Path, bind: str, warned: bool
) -> None:
    r = _operator(tmp_path, f'bind = "{bind}"')
    assert "operator console: http://" in r.stdout, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if "not on loopback" in ln]
    assert len(lines) == (1 if warned else 0), r.stderr
    if warned:
        assert "console: listening on 0.0.0.0, not on loopback: plain HTTP" in lines[0]


def test_the_console_address_is_printed_once_with_a_fresh_token(tmp_path: Path) -> None:
    """Without a robot the operator gives up after wait_for_robot_s; the console
    was up meanwhile, and each run has its own token."""
    tokens = []
    for _ in range(2):
        r = _operator(tmp_path, 'bind = "127.0.0.1:0"')
        lines = [ln for ln in r.stdout.splitlines() if ln.startswith("operator console: ")]
        assert len(lines) == 1, r.stdout
        assert lines[0].startswith("operator console: http://127.0.0.1:")
        tokens.append(lines[0].split("?token=")[1])
        assert len(tokens[-1]) >= 20
    assert tokens[0] != tokens[1]
