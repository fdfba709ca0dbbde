"""The channel in ROS 2 mode: the robot's domain forwarded into the operator's with the
downlink's delay, /cmd_vel back with the uplink's, payloads and attachments unchanged, the
truth kept out, the graph mirrored. The client is plain Zenoh (no project code)."""

from __future__ import annotations

import json
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from conftest import start, write_config

POSE = "pose/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_" + "1" * 64
TRUTH = "ground_truth/pose/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_" + "1" * 64
CMD = "cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_" + "2" * 64
DOWN_S, UP_S = 0.15, 0.05


def _client(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


@pytest.mark.parametrize("ns", ["", "robot1"])
def test_the_channel_forwards_between_two_ros2_domains(
    ns: str, tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    pre = f"{ns}/" if ns else ""
    pose, truth, cmd = pre + POSE, pre + TRUTH, pre + CMD
    cfg = write_config(
        tmp_path / "run.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
[channel]
interface = "ros2"
[channel.downlink.delay]
model = "constant"
mean_s = {DOWN_S}
[channel.uplink.delay]
model = "constant"
mean_s = {UP_S}
[ros2]
namespace = "{ns}"
""",
    )
    channel = start("channel", "--config", str(cfg))
    procs.append(channel)
    time.sleep(1.5)
    s = _client(endpoint)
    got: dict[str, list[tuple[float, bytes, bytes | None]]] = {"1": [], "0": [], "truth": []}
    tokens: set[str] = set()
    lock = threading.Lock()

    def on(name: str):  # type: ignore[no-untyped-def]
        def cb(sample: zenoh.Sample) -> None:
            att = sample.attachment.to_bytes() if sample.attachment is not None else None
            with lock:
                got[name].append((time.monotonic(), sample.payload.to_bytes(), att))

        return cb

    def on_token(sample: zenoh.Sample) -> None:
        with lock:
            tokens.add(str(sample.key_expr))

    try:
        s.declare_subscriber(f"1/{pose}", on("1"))
        s.declare_subscriber(f"1/{truth}", on("truth"))
        s.declare_subscriber(f"0/{cmd}", on("0"))
        s.liveliness().declare_subscriber("@ros2_lv/1/**", on_token, history=True)
        robot_token = s.liveliness().declare_token(
            "@ros2_lv/0/abcd/0/1/MP/%/%/tp_remote/%pose/geometry_msgs::msg::dds_::PoseStamped_/"
            f"RIHS01_{'1' * 64}/::,10:,:,:,,"
        )
        time.sleep(1.0)
        sent: dict[bytes, float] = {}
        for i in range(20):
            payload = b"\x00\x01\x00\x00" + struct.pack("<q", i)
            att = struct.pack("<qqB", i + 1, time.time_ns(), 16) + bytes(range(16))
            sent[payload] = time.monotonic()
            s.put(f"0/{pose}", payload, attachment=att)
            s.put(f"0/{truth}", payload, attachment=att)
            s.put(f"1/{cmd}", payload, attachment=att)
            time.sleep(0.02)
        time.sleep(0.6)
        with lock:
            down, up, truths = list(got["1"]), list(got["0"]), list(got["truth"])
            mirrored = set(tokens)
        assert len(down) == 20 and len(up) == 20, (len(down), len(up))
        for arrived, payload, att in down:
            assert DOWN_S - 0.005 <= arrived - sent[payload] <= DOWN_S + 0.05
            i = struct.unpack_from("<q", payload, 4)[0]
            assert att is not None and struct.unpack_from("<q", att)[0] == i + 1  # unchanged
            assert att[16:] == b"\x10" + bytes(range(16))
        for arrived, payload, att in up:
            assert UP_S - 0.005 <= arrived - sent[payload] <= UP_S + 0.05
            assert att is not None and len(att) == 33
        assert truths == []  # the truth never passes through the channel
        assert any(t.startswith("@ros2_lv/1/abcd/0/1/MP/%/%/tp_remote/%pose/") for t in mirrored)
        robot_token.undeclare()
    finally:
        s.close()
    channel.send_signal(signal.SIGINT)
    out, err = channel.communicate(timeout=30)
    assert channel.returncode == 0, err
    assert "downlink: received 20, forwarded 20" in out, out


def test_the_same_domain_on_both_sides_is_a_clear_error(tmp_path: Path, endpoint: str) -> None:
    cfg = write_config(
        tmp_path / "run.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
[channel]
interface = "ros2"
[ros2]
operator_domain_id = 0
""",
    )
    out = subprocess.run(
        [sys.executable, "-m", "channel", "--config", str(cfg)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert "ros2.operator_domain_id = 0: must differ from [ros2] domain_id" in out.stderr
    assert "Traceback" not in out.stderr
