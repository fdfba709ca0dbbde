"""The robot's /cmd_vel adapter (remote_site/ros2.py) on a real Zenoh session, into the real
CommandGate: the attachment's seq and gid order commands per ROS publisher, a TwistStamped's
header stamp is what the freshness check reads, and the gate's refusals hold."""

from __future__ import annotations

import logging
import struct
import time

import pytest
import zenoh

from remote_site.ros2 import RosRobot
from remote_site.safety import CommandGate
from tp_common.config import parse_config
from tp_common.ros2 import messages as m
from tp_common.ros2.node import data_key
from tp_common.wire import BadMessages


def _session() -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def _att(seq: int, gid: bytes, stamp_ns: int | None = None) -> bytes:
    return struct.pack("<qqB", seq, time.time_ns() if stamp_ns is None else stamp_ns, 16) + gid


def test_twist_stamped_commands_are_ordered_per_publisher_and_checked_for_age() -> None:
    cfg = parse_config(
        {
            "remote": {"interface": "ros2", "camera_rate_hz": 0.0},
            "ros2": {"cmd_vel_type": m.TWIST_STAMPED},
        }
    )
    bad = BadMessages(logging.getLogger("test"))
    gate = CommandGate(cfg.robot, 0.25, bad, max_command_age_s=1.0)
    s = _session()
    try:
        robot = RosRobot(s, cfg, gate, bad)
        key = data_key(0, "/cmd_vel", m.TWIST_STAMPED, cfg.ros2)
        a, b = bytes(16), bytes(range(16))

        def put(v: float, header_ns: int, att: bytes) -> None:
            s.put(key, m.encode(m.twist_stamped(header_ns, "base_link", v, 0.0), m.TWIST_STAMPED),
                  attachment=att)  # fmt: skip

        now = time.time_ns()
        put(0.1, now, _att(1, a))  # kept
        put(0.2, now, _att(1, a))  # the same seq again from the same publisher: refused
        put(0.3, 0, _att(1, b))  # another publisher; no header stamp: the attachment's
        put(0.4, now - 2_000_000_000, _att(2, b))  # header 2 s old: stale
        put(500.0, now, _att(3, b))  # absurd
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and bad.total < 3:
            time.sleep(0.01)
        time.sleep(0.1)
        assert bad.summary() == {
            "cmd_vel: out of order": 1,
            "cmd_vel: stale": 1,
            "cmd_vel: absurd speed": 1,
        }, bad.summary()
        # The newest kept is publisher b's seq 1 at 0.3 m/s (not a's 0.1): the robot heads
        # for it through its acceleration limits (1 s of steps, all at one fresh instant).
        t = time.monotonic()
        for _ in range(500):
            out = gate.output(t, 0.002)
        assert out.linear_mps == pytest.approx(0.3) and out.cmd_seq == 1
        robot.close()
    finally:
        s.close()
