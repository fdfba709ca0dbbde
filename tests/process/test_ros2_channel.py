"""The channel in ROS 2 mode: the robot's domain forwarded into the operator's with the
downlink's delay, /cmd_vel back with the uplink's, payloads and attachments unchanged, the
truth kept out, the graph mirrored. The client is plain Zenoh (no project code)."""

from __future__ import annotations

import json
import re
import signal
import statistics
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
        # The channel is up once a probe comes through (its start takes seconds on a busy
        # machine); the probes are counted, then forgotten.
        deadline = time.monotonic() + 30
        probes = 0
        while time.monotonic() < deadline:
            s.put(f"0/{pose}", b"probe", attachment=bytes(33))
            probes += 1
            time.sleep(0.2)
            with lock:
                if got["1"]:
                    break
        time.sleep(0.5)
        with lock:
            assert got["1"], "the channel never forwarded"
            got["1"].clear()
        sent: dict[bytes, float] = {}
        for i in range(20):
            payload = b"\x00\x01\x00\x00" + struct.pack("<q", i)
            att = struct.pack("<qqB", i + 1, time.time_ns(), 16) + bytes(range(16))
            sent[payload] = time.monotonic()
            s.put(f"0/{pose}", payload, attachment=att)
            s.put(f"0/{truth}", payload, attachment=att)
            s.put(f"1/{cmd}", payload, attachment=att)
            time.sleep(0.02)
        deadline = time.monotonic() + 10
        mirror = "@ros2_lv/1/abcd/0/1/MP/%/%/tp_remote/%pose/"
        while time.monotonic() < deadline:
            time.sleep(0.1)
            with lock:
                done = len(got["1"]) == len(got["0"]) == 20
                if done and any(t.startswith(mirror) for t in tokens):
                    break
        time.sleep(0.3)  # nothing more comes (a truth, a copy)
        with lock:
            down, up, truths = list(got["1"]), list(got["0"]), list(got["truth"])
            mirrored = set(tokens)
        assert len(down) == 20 and len(up) == 20, (len(down), len(up))
        # Never early; on time but for a busy machine's scheduling (the median).
        down_s = [arrived - sent[payload] for arrived, payload, _ in down]
        up_s = [arrived - sent[payload] for arrived, payload, _ in up]
        assert min(down_s) >= DOWN_S - 0.002 and min(up_s) >= UP_S - 0.002, (down_s, up_s)
        assert statistics.median(down_s) <= DOWN_S + 0.02, down_s
        assert statistics.median(up_s) <= UP_S + 0.02, up_s
        for _, payload, att in down:
            i = struct.unpack_from("<q", payload, 4)[0]
            assert att is not None and struct.unpack_from("<q", att)[0] == i + 1  # unchanged
            assert att[16:] == b"\x10" + bytes(range(16))
        assert all(att is not None and len(att) == 33 for _, _, att in up)
        assert truths == []  # the truth never passes through the channel
        assert any(t.startswith(mirror) for t in mirrored), mirrored
        robot_token.undeclare()
    finally:
        s.close()
    channel.send_signal(signal.SIGINT)
    out, err = channel.communicate(timeout=30)
    assert channel.returncode == 0, err
    # Every message it received went out (probes sent before it subscribed never reached it).
    m = re.search(r"downlink: received (\d+), forwarded (\d+)", out)
    assert m is not None and m.group(1) == m.group(2), out
    assert 21 <= int(m.group(1)) <= 20 + probes, (probes, out)
    assert "uplink: received 20, forwarded 20" in out, out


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
