"""Start-up in any order: the processes of a run wait for their router or
channel (``[zenoh] connect_timeout_s``), saying so, and give up with one line.

The deployment test runs the one-host secure sequence of ``docs/deploy.md``
as written there (its commands are read from the file, with a free port, a
temporary certificate folder and a short run file put in), the router last.
"""

from __future__ import annotations

import json
import math
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import write_config
from test_operator_process import LineWatcher
from test_router import short_run_config

from tp_common.session import free_port

DEPLOY_MD = Path(__file__).resolve().parents[2] / "docs" / "deploy.md"
#: Where the console scripts of this environment are.
BIN = Path(sys.executable).parent
#: The run's processes, in the order docs/deploy.md starts them.
DOCUMENTED_ORDER = ("tp-router", "tp-channel", "tp-operator", "tp-remote")


def _deploy_commands() -> tuple[list[str], list[list[str]]]:
    """From docs/deploy.md, "Two hosts", "With mutual TLS and access control":
    the ``tp-certs`` command and the run's commands (STATION's, then ROBOT's),
    in the order written, each as an argv."""
    two_hosts = DEPLOY_MD.read_text().split("## Two hosts")[1].split("## Three hosts")[0]
    secure = two_hosts.split("### With mutual TLS and access control")[1]
    commands = []
    for block in re.findall(r"```sh\n(.*?)```", secure, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            argv = shlex.split(line, comments=True)
            if argv:
                commands.append(argv)
    (certs,) = [c for c in commands if c[0] == "tp-certs"]
    run = [c for c in commands if c[0] in DOCUMENTED_ORDER]
    assert tuple(c[0] for c in run) == DOCUMENTED_ORDER, run
    return certs, run


def _as_here(argv: list[str], certs: Path, port: int, run_toml: Path) -> list[str]:
    """``argv`` on this host: its certificates in ``certs``, the router on ``port``."""
    out = [str(BIN / argv[0])]
    for arg in argv[1:]:
        arg = arg.replace("/etc/tp/certs", str(certs)).replace("$STATION", "127.0.0.1")
        arg = arg.replace(":7447", f":{port}")
        out.append(str(run_toml) if arg == "run.toml" else arg)
    return out


def _popen(argv: list[str], procs: list[subprocess.Popen[str]]) -> subprocess.Popen[str]:
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    procs.append(p)
    return p


def _stop(p: subprocess.Popen[str], watcher: LineWatcher, sig: int = signal.SIGINT) -> None:
    p.send_signal(sig)
    try:
        p.wait(timeout=30)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"{p.args[0]} did not stop: {watcher.text()[-2000:]}") from None
    assert p.returncode == 0, watcher.text()[-3000:]


def test_the_documented_secure_sequence_runs_as_written_with_the_router_last(
    tmp_path: Path, procs: list[subprocess.Popen[str]]
) -> None:
    """The commands as docs/deploy.md writes them; the router starts only once
    every client has found nothing there (started first, as written, it may or
    may not be listening when the others try: a race this makes certain)."""
    certs_cmd, run = _deploy_commands()
    certs = tmp_path / "certs"
    port = free_port()
    run_toml = short_run_config(tmp_path, f"tls/127.0.0.1:{port}")
    made = subprocess.run(
        _as_here(certs_cmd, certs, port, run_toml), capture_output=True, text=True, timeout=60
    )
    assert made.returncode == 0, made.stderr
    argvs = {argv[0]: _as_here(argv, certs, port, run_toml) for argv in run}
    started: dict[str, tuple[subprocess.Popen[str], LineWatcher]] = {}
    for name in (*DOCUMENTED_ORDER[1:], DOCUMENTED_ORDER[0]):
        if name == "tp-router":
            # Every client has found nothing there, and waits for it.
            for client, (p, log) in started.items():
                log.wait_for(f"no router/channel at tls/127.0.0.1:{port} yet", 0.0, 60)
                assert p.poll() is None, f"{client} gave up: {log.text()[-2000:]}"
        p = _popen(argvs[name], procs)
        started[name] = (p, LineWatcher(p.stderr))
    operator, op_log = started["tp-operator"]
    try:
        operator.wait(timeout=180)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"the operator did not finish: {op_log.text()[-3000:]}") from None
    assert operator.stdout is not None
    out = operator.stdout.read()
    assert operator.returncode == 0, op_log.text()[-3000:]
    assert "asekf" in out, out
    (run_dir,) = (tmp_path / "runs").iterdir()
    metrics = json.loads((run_dir / "metrics.json").read_text())["metrics"]
    assert math.isfinite(metrics["asekf"]["rmse_mm"]), metrics
    for name in ("tp-channel", "tp-remote"):
        _stop(*started[name])
    _stop(*started["tp-router"], sig=signal.SIGTERM)


def _operator_config(tmp_path: Path, endpoint: str, timeout_s: float) -> Path:
    return write_config(
        tmp_path / "op.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
connect_timeout_s = {timeout_s}
[operator]
out_dir = "{tmp_path / "runs"}"
""",
    )


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_an_operator_alone_says_what_it_waits_for_then_gives_up_in_one_line(
    tmp_path: Path, mode: str
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = _operator_config(tmp_path, endpoint, 2.0)
    r = subprocess.run(
        [str(BIN / "tp-operator"), "--config", str(cfg), "--mode", mode],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert any(f"no router/channel at {endpoint} yet, retrying" in ln for ln in lines), lines
    assert lines[-1] == (
        f"tp-operator: no router/channel at {endpoint} after 2 s "
        "([zenoh] connect_timeout_s): is it running?"
    ), lines
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "runs").exists()  # nothing started, nothing left behind


def test_a_stop_while_waiting_for_the_router_ends_at_once(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = _operator_config(tmp_path, endpoint, 120.0)
    p = subprocess.Popen(
        [str(BIN / "tp-operator"), "--config", str(cfg), "--mode", "client"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        log = LineWatcher(p.stderr)
        log.wait_for(f"no router/channel at {endpoint} yet, retrying", 0.0, 60)
        t_stop = time.monotonic()
        p.send_signal(signal.SIGINT)
        p.wait(timeout=10)
        assert time.monotonic() - t_stop < 5.0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, log.text()
    assert log.text().strip().splitlines()[-1] == (
        f"tp-operator: stopped while waiting for a router/channel at {endpoint}"
    )


def test_a_router_that_refuses_the_session_is_named_as_such(
    tmp_path: Path, procs: list[subprocess.Popen[str]]
) -> None:
    """A router that accepts the connection but not the session (here: a client
    certificate of another CA) is not "no router": the last line says which."""
    from tp_common import certs as tp_certs

    assert tp_certs.main([str(tmp_path / "ca")]) == 0
    assert tp_certs.main([str(tmp_path / "rogue")]) == 0
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    router = _popen(
        [str(BIN / "tp-router"), "--zenoh-config", str(tmp_path / "ca" / "router.json5"),
         "--listen", endpoint],
        procs,
    )  # fmt: skip
    router_log = LineWatcher(router.stderr)
    router_log.wait_for("routing on", 0.0, 60)
    cfg = _operator_config(tmp_path, endpoint, 2.0)
    r = subprocess.run(
        [str(BIN / "tp-operator"), "--config", str(cfg), "--mode", "client",
         "--zenoh-config", str(tmp_path / "rogue" / "operator.json5"), "--connect", endpoint],
        capture_output=True,
        text=True,
        timeout=60,
    )  # fmt: skip
    assert r.returncode == 1, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith(
        f"tp-operator: cannot open the Zenoh session: {endpoint} accepts connections but "
        "not this session after 2 s"
    ), last
    _stop(router, router_log, signal.SIGTERM)
