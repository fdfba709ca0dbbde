"""Zenoh session set-up: endpoints per role, flags and a json5 file, multicast off."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tp_common.cli import add_common_args, load_run_config
from tp_common.config import ConfigError, load_config, with_zenoh_overrides
from tp_common.session import (
    HELPER_ROLE,
    Endpoints,
    SessionError,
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
