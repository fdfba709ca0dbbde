"""Zenoh session set-up: endpoints per role, flags and a json5 file, multicast off."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import pytest

from tp_common.cli import add_common_args, load_run_config
from tp_common.config import ConfigError, load_config, with_zenoh_overrides
from tp_common.session import (
    HELPER_ROLE,
    RETRY_LOG_INTERVAL_S,
    Endpoints,
    SessionError,
    SessionStoppedError,
    SessionTimeoutError,
    _Wait,
    build_zenoh_config,
    endpoints_for,
)


def test_hub_listens_and_sites_connect_by_default() -> None:
    z = load_config().zenoh
    assert endpoints_for(z, "channel").listen == ("tcp/127.0.0.1:7447",)
    remote = endpoints_for(z, "remote")
    assert remote.connect == ("tcp/127.0.0.1:7447",)
    assert remote.listen == ("tcp/127.0.0.1:0",)  # loopback only, for gossip
    conf = build_zenoh_config(z, "operator")
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("mode")) == "peer"


def test_flags_override_the_config() -> None:
    import argparse

    parser = argparse.ArgumentParser()
    add_common_args(parser)
    args = parser.parse_args(
        ["--mode", "client", "--connect", "tcp/10.0.0.5:7447", "--connect", "tcp/10.0.0.6:7447",
         "--robot-id", "r7", "--namespace", "lab"]
    )  # fmt: skip
    cfg = load_run_config(args)
    assert cfg.zenoh.mode == "client" and cfg.zenoh.robot_id == "r7"
    assert endpoints_for(cfg.zenoh, "remote").connect == ("tcp/10.0.0.5:7447", "tcp/10.0.0.6:7447")
    conf = build_zenoh_config(cfg.zenoh, "remote")
    assert json.loads(conf.get_json("connect/endpoints")) == [
        "tcp/10.0.0.5:7447",
        "tcp/10.0.0.6:7447",
    ]
    with pytest.raises(ConfigError, match=r"zenoh\.robot_id"):
        with_zenoh_overrides(cfg, {"robot_id": "a/b"})


def test_zenoh_json5_file_is_the_base(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text('{ // a comment, as json5 allows\n listen: { endpoints: ["tcp/127.0.0.1:17999"] },'
                 ' scouting: { multicast: { enabled: false } } }')  # fmt: skip
    z = with_zenoh_overrides(load_config(), {"config_file": str(f)}).zenoh
    conf = build_zenoh_config(z, "remote")
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:17999"]
    z2 = with_zenoh_overrides(load_config(), {"config_file": str(f), "listen": ["tcp/127.0.0.1:1"]})
    listen = build_zenoh_config(z2.zenoh, "remote").get_json("listen/endpoints")
    assert json.loads(listen) == ["tcp/127.0.0.1:1"]  # a flag beats the file
    missing = with_zenoh_overrides(load_config(), {"config_file": str(tmp_path / "no.json5")}).zenoh
    with pytest.raises(SessionError, match="file not found"):
        build_zenoh_config(missing, "remote")


def test_a_helper_never_listens_on_its_parents_endpoint(tmp_path: Path) -> None:
    """The camera's child connects where the robot connects and listens nowhere:
    not on a fixed ``--listen`` port, nor on one the robot's json5 file names."""
    fixed = {"listen": ["tcp/127.0.0.1:17998"], "connect": ["tcp/127.0.0.1:7447"]}
    for mode in ("peer", "client"):
        z = with_zenoh_overrides(load_config(), {**fixed, "mode": mode}).zenoh
        assert endpoints_for(z, HELPER_ROLE) == Endpoints(
            listen=(), connect=("tcp/127.0.0.1:7447",)
        )
        conf = build_zenoh_config(z, HELPER_ROLE)
        assert json.loads(conf.get_json("listen/endpoints")) == []
        assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    f = tmp_path / "z.json5"
    f.write_text('{ listen: { endpoints: ["tcp/127.0.0.1:17999"] },'
                 ' connect: { endpoints: ["tcp/127.0.0.1:7447"] } }')  # fmt: skip
    z = with_zenoh_overrides(load_config(), {"config_file": str(f)}).zenoh
    conf = build_zenoh_config(z, HELPER_ROLE)
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]


class FakeTime:
    """A clock that moves only when slept on; ``stop_at``: the sleep that reports a stop."""

    def __init__(self, stop_at: int = -1) -> None:
        self.now_s = 100.0
        self.sleeps: list[float] = []
        self._stop_at = stop_at

    def clock(self) -> float:
        return self.now_s

    def sleep(self, s: float) -> bool:
        self.sleeps.append(s)
        self.now_s += s
        return len(self.sleeps) == self._stop_at


def test_a_client_retries_with_back_off_says_so_and_gives_up_at_its_timeout(
    caplog: pytest.LogCaptureFixture,
) -> None:
    t = FakeTime()
    # Not tcp/ or tls/: giving up probes nothing.
    wait = _Wait(("udp/127.0.0.1:7447",), 12.0, "operator", t.clock, t.sleep)
    caplog.set_level(logging.INFO, logger="tp_common.session")
    with pytest.raises(SessionTimeoutError) as err:
        for _ in range(100):
            wait.pause()
    assert t.sleeps[:4] == [0.25, 0.5, 1.0, 1.0]  # doubling up to RETRY_MAX_S
    assert t.now_s - 100.0 == pytest.approx(12.0)
    assert str(err.value) == (
        "no router/channel at udp/127.0.0.1:7447 after 12 s ([zenoh] connect_timeout_s): "
        "is it running?"
    )
    lines = [r.getMessage() for r in caplog.records]
    # One line per attempt, at most one every RETRY_LOG_INTERVAL_S.
    assert 2 <= len(lines) <= 12.0 / RETRY_LOG_INTERVAL_S + 1, lines
    assert lines[0] == (
        "no router/channel at udp/127.0.0.1:7447 yet, retrying for up to 12 s more (attempt 1)"
    )
    # Attempts at 0, 0.25, 0.75, 1.75, ... 5.75 s: the eighth is the first 5 s on.
    assert lines[1].endswith("6 s more (attempt 8)"), lines


def test_a_stop_ends_the_wait_and_a_helper_waits_quietly(
    caplog: pytest.LogCaptureFixture,
) -> None:
    t = FakeTime(stop_at=3)
    wait = _Wait(("udp/127.0.0.1:7447",), math.inf, HELPER_ROLE, t.clock, t.sleep)
    caplog.set_level(logging.INFO, logger="tp_common.session")
    with pytest.raises(SessionStoppedError, match="stopped while waiting for a router/channel"):
        for _ in range(100):
            wait.pause()
    assert len(t.sleeps) == 3
    assert caplog.records == []  # its parent says it for both
