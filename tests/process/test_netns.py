"""Three hosts on one machine: the run split across network namespaces joined by veth links.

The test makes its own namespaces: one per process (``channel``, ``remote``,
``operator``) and a fourth holding a bridge that joins them, addresses in the
private test subnet ``10.231.<n>.0/24``. Each process runs in its own namespace
with ``ip netns exec``, as on its own host, in the default peer topology of
``docs/deploy.md``: the channel listens on its address, the others connect to it
and listen on theirs (the ground truth goes from the remote to the operator
directly). The namespaces are always deleted. Needs root and iproute2; skips
otherwise.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from test_router import run_operator_leg, short_run_config, stop_ok

#: The processes, one per namespace, and their host number in the test subnet.
HOSTS = {"channel": 1, "remote": 2, "operator": 3}
#: Port the channel listens on in its namespace.
CHANNEL_PORT = 7447


@dataclass(frozen=True)
class Net:
    """The namespaces of one test: name and address of each process's host."""

    namespaces: dict[str, str]
    addresses: dict[str, str]

    def exec_argv(self, role: str, module: str, *args: str) -> list[str]:
        """argv running ``python -m module args`` in the namespace of ``role``."""
        return ["ip", "netns", "exec", self.namespaces[role], sys.executable, "-m", module, *args]


def _ip(*args: str) -> None:
    out = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if out.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {out.stderr.strip()}")


def _skip_reason() -> str | None:
    if not sys.platform.startswith("linux"):
        return "network namespaces are Linux only"
    if os.geteuid() != 0:
        return "needs root to create network namespaces (ip netns add)"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2) to create network namespaces"
    return None


@pytest.fixture
def net() -> Iterator[Net]:
    """Three namespaces joined by a bridge in a fourth; all deleted afterwards."""
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    pid = os.getpid()
    subnet = f"10.231.{pid % 250 + 1}"
    bridge_ns = f"tp{pid}-bridge"
    namespaces = {role: f"tp{pid}-{role}" for role in HOSTS}
    made: list[str] = []
    try:
        try:
            _ip("netns", "add", bridge_ns)
        except RuntimeError as exc:
            pytest.skip(f"cannot create a network namespace: {exc}")
        made.append(bridge_ns)
        _ip("-n", bridge_ns, "link", "add", "br0", "type", "bridge")
        _ip("-n", bridge_ns, "link", "set", "br0", "up")
        for role, host in HOSTS.items():
            ns = namespaces[role]
            _ip("netns", "add", ns)
            made.append(ns)
            # Interface names have at most 15 characters.
            here, there = f"tpv{pid}{host}", f"tpb{pid}{host}"
            _ip("link", "add", here, "type", "veth", "peer", "name", there)
            _ip("link", "set", here, "netns", ns)
            _ip("link", "set", there, "netns", bridge_ns)
            _ip("-n", bridge_ns, "link", "set", there, "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"{subnet}.{host}/24", "dev", here)
            _ip("-n", ns, "link", "set", here, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield Net(namespaces, {role: f"{subnet}.{host}" for role, host in HOSTS.items()})
    finally:
        for ns in reversed(made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=20)


def _start(argv: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_loop_runs_across_three_network_namespaces(
    net: Net, tmp_path: Path, procs: list[subprocess.Popen[str]]
) -> None:
    channel_ep = f"tcp/{net.addresses['channel']}:{CHANNEL_PORT}"
    # [zenoh] endpoint: the channel listens there, the others connect there.
    cfg = str(short_run_config(tmp_path, channel_ep))
    channel = _start(net.exec_argv("channel", "channel", "--config", cfg))
    procs.append(channel)
    # The channel is not reachable from this (the root) namespace: wait for it from its own.
    # Peers retry their connect until the channel listens: no wait needed.
    remote = _start(
        net.exec_argv(
            "remote", "remote_site", "--config", cfg,
            "--listen", f"tcp/{net.addresses['remote']}:0",
        )
    )  # fmt: skip
    procs.append(remote)
    operator = _start(
        net.exec_argv(
            "operator", "operator_site", "--config", cfg,
            "--listen", f"tcp/{net.addresses['operator']}:0",
        )
    )  # fmt: skip
    procs.append(operator)
    run_operator_leg(operator, tmp_path, timeout_s=120)
    out_channel, _ = stop_ok(channel)
    uplink = re.search(r"uplink: received (\d+), forwarded (\d+)", out_channel)
    assert uplink is not None, out_channel
    # The operator's commands crossed to the channel's host and on to the robot's.
    assert int(uplink.group(2)) > 100, out_channel
    _, err_remote = stop_ok(remote)
    assert "commands received" in err_remote
