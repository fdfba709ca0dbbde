"""Zenoh session set-up, in one place for every process.

Default topology on one host: the channel listens on ``[zenoh] endpoint``
(loopback); the remote and operator sites connect to it and listen on an
ephemeral loopback port so that Zenoh's gossip can join them directly (for the
ground truth and liveliness, which never pass through the channel). Multicast
scouting is always off unless a ``--zenoh-config`` file turns it on: two runs on
one LAN must never see each other.

Router topology (``tp-router``, see ``docs/deploy.md``): the router listens on
``[zenoh] endpoint`` and every process in client mode connects to it and listens
nowhere.

Without ``--zenoh-config`` a process starts from the shipped example config of
its mode (``config/zenoh/peer.json5``, ``client.json5`` or ``router.json5``,
:data:`BASE_CONFIGS`) with its endpoints replaced, so the transport limits
written there (accept timeout and pending accepts against idle-socket floods,
reconnection periods: ``docs/deploy.md``, "Transport limits") are set in one
place and hold for every process, with or without a file.
"""

from __future__ import annotations

import json
import re
import resource
import socket
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import zenoh

from tp_common.config import ZenohConfig

#: The process that listens on the configured endpoint by default.
HUB_ROLE = "channel"
#: ``tp-router``: listens on the configured endpoint when it runs.
ROUTER_ROLE = "router"
#: The shipped Zenoh config (in ``config/zenoh/``) a process of each mode starts
#: from when no ``--zenoh-config`` is given.
BASE_CONFIGS = {"peer": "peer.json5", "client": "client.json5", "router": "router.json5"}


class SessionError(RuntimeError):
    """The Zenoh session could not be opened; ``str()`` is one clear line."""


@dataclass(frozen=True)
class Endpoints:
    """Where a process listens and what it connects to."""

    listen: tuple[str, ...]
    connect: tuple[str, ...]


def endpoints_for(zcfg: ZenohConfig, role: str) -> Endpoints:
    """The endpoints a process of ``role`` uses under ``zcfg``.

    Explicit ``connect``/``listen`` lists (from the config or the flags) replace
    the defaults; otherwise the hub (the channel, or ``tp-router`` when there is
    one) listens on ``zcfg.endpoint`` and every other process connects to it.
    """
    if zcfg.mode == "client":
        # A client talks only to the router it connects to: listening would only
        # take the router's port on a shared host.
        listen: tuple[str, ...] = ()
        connect: tuple[str, ...] = (zcfg.endpoint,)
    elif role in (HUB_ROLE, ROUTER_ROLE):
        listen = (zcfg.endpoint,)
        connect = ()
    else:
        listen = (_ephemeral_like(zcfg.endpoint),) if zcfg.mode == "peer" else ()
        connect = (zcfg.endpoint,)
    return Endpoints(
        listen=zcfg.listen if zcfg.listen else listen,
        connect=zcfg.connect if zcfg.connect else connect,
    )


def _ephemeral_like(endpoint: str) -> str:
    """``tcp/127.0.0.1:7447`` -> ``tcp/127.0.0.1:0``: same protocol and host, any port."""
    m = re.fullmatch(r"(\w+)/(.+):(\d+)", endpoint)
    if m is None:
        return "tcp/127.0.0.1:0"
    return f"{m.group(1)}/{m.group(2)}:0"


def build_zenoh_config(zcfg: ZenohConfig, role: str) -> zenoh.Config:
    """The :class:`zenoh.Config` for a process of ``role``."""
    if zcfg.config_file:
        path = Path(zcfg.config_file)
        if not path.is_file():
            raise SessionError(f"--zenoh-config {path}: file not found")
        try:
            conf = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise SessionError(f"--zenoh-config {path}: {_first_line(exc)}") from None
    else:
        conf = base_config(zcfg.mode)
        conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("mode", json.dumps(zcfg.mode))
    if zcfg.config_file:
        # The file is the base: only endpoints given explicitly (flags or the
        # [zenoh] connect/listen keys) replace its own.
        if zcfg.listen:
            _insert_endpoints(conf, "listen", zcfg.listen)
        if zcfg.connect:
            _insert_endpoints(conf, "connect", zcfg.connect)
    else:
        eps = endpoints_for(zcfg, role)
        _insert_endpoints(conf, "listen", eps.listen)
        _insert_endpoints(conf, "connect", eps.connect)
    return conf


def base_config(mode: str) -> zenoh.Config:
    """The shipped example config of ``mode`` (:data:`BASE_CONFIGS`), as loaded."""
    text = resources.files("tp_config").joinpath("zenoh", BASE_CONFIGS[mode]).read_text()
    return zenoh.Config.from_json5(text)


def _insert_endpoints(conf: zenoh.Config, which: str, endpoints: tuple[str, ...]) -> None:
    try:
        conf.insert_json5(f"{which}/endpoints", json.dumps(list(endpoints)))
    except zenoh.ZError as exc:
        raise SessionError(f"--{which} {' '.join(endpoints)}: {_first_line(exc)}") from None


def _first_line(exc: BaseException) -> str:
    """Zenoh's error as one line, without its Rust wrappers and source locations."""
    text = str(exc).strip()
    m = re.search(r'msg: "(.*?)"', text)
    if m:  # Json5Err(Message { msg: "...", location: ... })
        text = m.group(1)
    pos = re.match(r"-->\s*(\d+):(\d+)", text)
    expected = re.search(r"^\s*= (.+)$", text, re.M)
    if pos and expected:  # a json5 syntax error, drawn over several lines
        text = f"line {pos.group(1)}, column {pos.group(2)}: {expected.group(1)}"
    text = re.sub(r" at /\S+\.rs:\d+\.?", "", text)
    lines = text.strip().splitlines()
    return lines[0] if lines else type(exc).__name__


def _explain(msg: str, eps: Endpoints) -> str:
    m = re.search(r"bound to (\S+?): \[", msg)
    if "Address already in use" in msg:
        where = m.group(1) if m else ", ".join(eps.listen)
        return (
            f"cannot listen on {where}: address already in use "
            "(another run on this port? choose another with --listen/--connect "
            "or [zenoh] endpoint)"
        )
    return f"cannot open the Zenoh session: {msg.split(' at /')[0]}"


def open_session(zcfg: ZenohConfig, role: str) -> zenoh.Session:
    """Open the Zenoh session of a process of ``role``.

    Raises
    ------
    SessionError
        With one clear line (e.g. the port is already in use).
    """
    conf = build_zenoh_config(zcfg, role)
    if json.loads(conf.get_json("listen/endpoints")):
        raise_open_file_limit()
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise SessionError(_explain(_first_line(exc), endpoints_for(zcfg, role))) from None


#: The role of a session that is none of the run's processes (a tool, a test, a
#: benchmark): it connects to the hub like the sites do.
TOOL_ROLE = "tool"


def join(endpoint: str, mode: str = "peer", config_file: str = "") -> zenoh.Session:
    """A session of a tool, test or benchmark that joins the run at ``endpoint``
    (the channel's, or the router's in client mode), built as the run's own
    processes build theirs: the shipped config of ``mode`` (or ``config_file``,
    e.g. a TLS identity's), multicast scouting off.

    Raises
    ------
    SessionError
        With one clear line.
    """
    zcfg = ZenohConfig(
        mode=mode,
        endpoint=endpoint,
        connect=(endpoint,),
        listen=(),
        config_file=config_file,
        namespace="tp",
        robot_id="robot1",
    )
    return open_session(zcfg, TOOL_ROLE)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that is free right now (for tests and benchmarks)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def raise_open_file_limit() -> int:
    """Raise this process's soft limit of open files to the hard one; the new soft limit.

    A process that listens holds a descriptor for every connection still in
    Zenoh's handshake (up to ``accept_pending`` of them, for ``accept_timeout``);
    out of descriptors, Zenoh's accept loop sleeps 100 ms per failed accept and
    admits nobody (docs/deploy.md, "Transport limits"). The hard limit is the
    administrator's to set.
    """
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != hard:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
            soft = hard
        except (ValueError, OSError):  # e.g. an infinite hard limit above the kernel's
            pass
    return soft
