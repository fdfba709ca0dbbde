"""tp_common/ros2/node.py on a real Zenoh session: a node's tokens are in the graph while it
lives, its publishers attach rmw_zenoh's attachment (or the legacy one), its subscriptions
drop what a rmw_zenoh subscription drops, and what is too long, unread."""

from __future__ import annotations

import logging
import struct
import threading
import time

import zenoh

from tp_common.config import Ros2Config
from tp_common.ros2 import messages as m
from tp_common.ros2 import rmw
from tp_common.ros2.node import RosNode, RosSample
from tp_common.wire import BadMessages


def _session() -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def _tokens(s: zenoh.Session) -> set[str]:
    return {str(r.ok.key_expr) for r in s.liveliness().get("@ros2_lv/**", timeout=2.0) if r.ok}


def test_tokens_attachments_and_drops() -> None:
    s = _session()
    bad = BadMessages(logging.getLogger("test"))
    got: list[RosSample] = []
    lock = threading.Lock()

    def on(sample: RosSample) -> None:
        with lock:
            got.append(sample)

    try:
        node = RosNode(s, Ros2Config(namespace="robot1"), "tp_test", 7)
        zid = str(s.info.zid())
        pub = node.publisher("chatter", m.TWIST)
        node.subscription("chatter", m.TWIST, on, bad, max_bytes=100)
        tokens = _tokens(s)
        assert f"@ros2_lv/7/{zid}/0/0/NN/%/%robot1/tp_test" in tokens
        twist_hash = m.type_hash(m.TWIST)
        assert (
            f"@ros2_lv/7/{zid}/0/1/MP/%/%robot1/tp_test/%robot1%chatter/"
            f"geometry_msgs::msg::dds_::Twist_/{twist_hash}/::,10:,:,:,,"
        ) in tokens
        assert any("/0/2/MS/%/%robot1/tp_test/%robot1%chatter/" in t for t in tokens)
        assert pub.key == f"7/robot1/chatter/geometry_msgs::msg::dds_::Twist_/{twist_hash}"

        payload = m.encode(m.twist(0.1, 0.2), m.TWIST)
        before = time.time_ns()
        pub.put(payload)
        pub.put(payload)
        s.put(pub.key, payload)  # no attachment
        s.put(pub.key, payload, attachment=b"\x01" * 32)  # not an attachment
        s.put(pub.key, b"\x00" * 101, attachment=bytes(33))  # too long: unread
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and (len(got) < 2 or bad.total < 3):
            time.sleep(0.01)
        with lock:
            assert [g.attachment.seq for g in got] == [1, 2]
            assert all(g.attachment.gid == pub.gid and g.payload == payload for g in got)
            assert got[0].attachment.source_timestamp_ns >= before
        summary = bad.summary()
        assert summary == {
            "robot1/chatter: no attachment": 1,
            "robot1/chatter: bad attachment: 32 bytes, not 33": 1,
            "robot1/chatter: over 100 bytes": 1,
        }, summary
        node.close()
        assert not any("tp_test" in t for t in _tokens(s))  # the node left the graph
    finally:
        s.close()


def test_the_legacy_attachment_for_older_robots() -> None:
    s = _session()
    raw: list[bytes] = []
    try:
        node = RosNode(s, Ros2Config(legacy_attachment=True, type_hashes=False), "old", 0)
        pub = node.publisher("cmd_vel", m.TWIST)
        assert pub.key == "0/cmd_vel/geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported"
        s.declare_subscriber(pub.key, lambda smp: raw.append(smp.attachment.to_bytes()))
        pub.put(m.encode(m.twist(0.0, 0.0), m.TWIST))
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not raw:
            time.sleep(0.01)
        assert raw[0].startswith(b"\x0fsequence_number" + struct.pack("<q", 1))
        assert rmw.decode_attachment(raw[0]).gid == pub.gid
        node.close()
    finally:
        s.close()
