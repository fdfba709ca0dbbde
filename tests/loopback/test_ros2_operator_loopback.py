"""The operator's ROS 2 adapter (operator_site/ros2.py) on a real Zenoh session: the pose types
it fuses (PoseStamped, AMCL's PoseWithCovarianceStamped, Odometry) become the native poses the
loop fuses, header stamps as measurement times; bad messages are dropped and counted; its
/cmd_vel goes out as the configured Twist type with the attachment."""

from __future__ import annotations

import logging
import struct
import threading
import time

import numpy as np
import pytest
import zenoh

from operator_site.node import Inbox, RobotPresence
from operator_site.ros2 import RosOperator
from tp_common.config import parse_config
from tp_common.ros2 import messages as m
from tp_common.ros2.node import data_key
from tp_common.wire import BadMessages, CmdVel

T0 = 1_765_000_000_123_456_789


def _session() -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def _attachment(seq: int) -> bytes:
    return struct.pack("<qqB", seq, time.time_ns(), 16) + bytes(range(16))


def _wait(cond, timeout_s: float = 5.0) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not cond():
        time.sleep(0.01)


@pytest.mark.parametrize(
    "pose_type",
    [m.POSE_STAMPED, m.POSE_WITH_COVARIANCE_STAMPED, m.ODOMETRY],
)
def test_each_pose_type_becomes_a_native_pose(pose_type: str) -> None:
    cfg = parse_config(
        {"operator": {"interface": "ros2"}, "ros2": {"pose_type": pose_type, "pose_topic": "p"}}
    )
    bad = BadMessages(logging.getLogger("test"))
    inbox, presence = Inbox(bad), RobotPresence()
    s = _session()
    try:
        op = RosOperator(s, cfg, inbox, presence, bad)
        key = data_key(1, "/p", pose_type, cfg.ros2)
        assert op.pose_key == key
        cov = np.diag([0.01, 0.02, 0.03])
        if pose_type == m.POSE_STAMPED:
            msg: object = m.pose_stamped(T0, "map", 1.5, -2.0, 0.7)
        elif pose_type == m.POSE_WITH_COVARIANCE_STAMPED:
            msg = m.pose_with_covariance_stamped(T0, "map", 1.5, -2.0, 0.7, cov)
        else:
            msg = m.odometry(T0, "odom", "base_link", 1.5, -2.0, 0.7, 0.1, 0.0, pose_cov3x3=cov)
        payload = m.encode(msg, pose_type)
        s.put(key, payload, attachment=_attachment(7))
        s.put(key, payload)  # no attachment: dropped, as rmw_zenoh drops it
        s.put(key, payload[:10], attachment=_attachment(8))  # truncated: dropped
        zero = m.encode(m.pose_stamped(0, "map", 0, 0, 0), m.POSE_STAMPED)
        if pose_type == m.POSE_STAMPED:
            s.put(key, zero, attachment=_attachment(9))  # no stamp: cannot be fused
        _wait(lambda: bad.total >= (3 if pose_type == m.POSE_STAMPED else 2))
        poses = inbox.drain()
        assert len(poses) == 1
        p = poses[0].pose
        assert (p.seq, p.stamp_ns, p.cmd_seq) == (7, T0, -1)
        assert (p.x, p.y) == (1.5, -2.0) and p.yaw == pytest.approx(0.7)
        assert p.sender == "ros2:" + bytes(range(16)).hex()
        if pose_type == m.POSE_STAMPED:
            assert p.cov is None
        else:
            assert p.cov == pytest.approx(tuple(cov.reshape(9)))
        assert bad.total == (3 if pose_type == m.POSE_STAMPED else 2), bad.summary()
        op.close()
    finally:
        s.close()


@pytest.mark.parametrize("cmd_type", [m.TWIST, m.TWIST_STAMPED])
def test_commands_go_out_as_the_configured_twist_with_the_attachment(cmd_type: str) -> None:
    cfg = parse_config({"operator": {"interface": "ros2"}, "ros2": {"cmd_vel_type": cmd_type}})
    bad = BadMessages(logging.getLogger("test"))
    s = _session()
    got: list[tuple[bytes, bytes]] = []
    lock = threading.Lock()

    def on(sample: zenoh.Sample) -> None:
        assert sample.attachment is not None
        with lock:
            got.append((sample.payload.to_bytes(), sample.attachment.to_bytes()))

    try:
        s.declare_subscriber(data_key(1, "/cmd_vel", cmd_type, cfg.ros2), on)
        op = RosOperator(s, cfg, Inbox(bad), RobotPresence(), bad)
        op.put_cmd(CmdVel(0, T0, 0.3, -0.2, "op"))
        op.put_cmd(CmdVel(1, T0 + 20_000_000, 0.0, 0.0, "op"))
        _wait(lambda: len(got) == 2)
        (p1, a1), (_, a2) = got
        assert struct.unpack_from("<q", a1)[0] == 1 and struct.unpack_from("<q", a2)[0] == 2
        assert len(a1) == 33 and a1[16] == 0x10
        msg = m.decode(p1, cmd_type)
        assert m.twist_from_msg(msg, cmd_type) == (0.3, -0.2)
        if cmd_type == m.TWIST_STAMPED:
            assert m.stamp_ns(msg.header.stamp) == T0  # type: ignore[attr-defined]
        op.close()
    finally:
        s.close()


def test_the_robot_is_present_while_its_cmd_vel_subscription_is_in_the_graph() -> None:
    cfg = parse_config({"operator": {"interface": "ros2"}, "ros2": {"namespace": "robot1"}})
    bad = BadMessages(logging.getLogger("test"))
    presence = RobotPresence()
    s = _session()
    try:
        op = RosOperator(s, cfg, Inbox(bad), presence, bad)
        hash_ = m.type_hash(m.TWIST)
        robot = (
            "@ros2_lv/1/abc/0/3/MS/%/%robot1/tp_remote/%robot1%cmd_vel/"
            f"geometry_msgs::msg::dds_::Twist_/{hash_}/::,10:,:,:,,"
        )
        other_type = robot.replace("Twist_", "TwistStamped_").replace(
            hash_, m.type_hash(m.TWIST_STAMPED)
        )
        publisher = robot.replace("/MS/", "/MP/")
        ignored = [s.liveliness().declare_token(k) for k in (other_type, publisher)]
        token = s.liveliness().declare_token(robot)
        _wait(lambda: bool(presence.changes))
        assert presence.take_changes() == [True]
        token.undeclare()
        _wait(lambda: bool(presence.changes))
        assert presence.take_changes() == [False]  # gone: the loop stops commanding
        for t in ignored:
            t.undeclare()
        time.sleep(0.2)
        assert presence.take_changes() == []  # a publisher, or another type, is not the robot
        op.close()
    finally:
        s.close()
