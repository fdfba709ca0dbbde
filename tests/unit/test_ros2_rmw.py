"""Conformance of the rmw_zenoh mapping (tp_common/ros2/rmw.py) with the exact strings and bytes
of issue 15 and of rmw_zenoh's docs/design.md: keys, attachments, tokens, QoS."""

from __future__ import annotations

import struct

import pytest
from rosbags.typesys import Stores, get_typestore

from tp_common.ros2 import rmw

TWIST_HASH = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
ODOM_HASH = "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"


def test_the_hashes_of_the_issue_are_rosbags_rihs01() -> None:
    ts = get_typestore(Stores.ROS2_JAZZY)
    assert ts.hash_rihs01("geometry_msgs/msg/Twist") == TWIST_HASH
    assert ts.hash_rihs01("nav_msgs/msg/Odometry") == ODOM_HASH
    assert ts.hash_rihs01("std_msgs/msg/String") == STRING_HASH


def test_data_keys_of_the_issue() -> None:
    assert (
        rmw.data_key(0, "/cmd_vel", "geometry_msgs::msg::dds_::Twist_", TWIST_HASH)
        == f"0/cmd_vel/geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}"
    )
    assert (
        rmw.data_key(0, "/odom", "nav_msgs::msg::dds_::Odometry_", ODOM_HASH)
        == f"0/odom/nav_msgs::msg::dds_::Odometry_/{ODOM_HASH}"
    )


def test_a_namespace_adds_key_segments_and_is_not_mangled() -> None:
    topic = rmw.fully_qualified("robot1", "/cmd_vel")
    assert topic == "/robot1/cmd_vel"
    assert rmw.data_key(0, topic, "geometry_msgs::msg::dds_::Twist_", TWIST_HASH).startswith(
        "0/robot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/"
    )
    assert rmw.fully_qualified("", "cmd_vel") == "/cmd_vel"
    assert rmw.fully_qualified("/a/b/", "ground_truth/pose") == "/a/b/ground_truth/pose"


@pytest.mark.parametrize("ns,name", [("", ""), ("a//b", "x"), ("", "9lives"), ("", "a b")])
def test_bad_names_are_refused(ns: str, name: str) -> None:
    with pytest.raises(ValueError):
        rmw.fully_qualified(ns, name)


def test_bad_hash_and_domain_are_refused() -> None:
    with pytest.raises(ValueError):
        rmw.data_key(0, "/cmd_vel", "geometry_msgs::msg::dds_::Twist_", "RIHS01_abc")
    with pytest.raises(ValueError):
        rmw.data_key(-1, "/cmd_vel", "geometry_msgs::msg::dds_::Twist_", TWIST_HASH)
    # Humble's placeholder is a valid hash field.
    assert rmw.data_key(0, "/x", "t", rmw.HUMBLE_TYPE_HASH).endswith("/TypeHashNotSupported")


def test_attachment_is_33_bytes_little_endian() -> None:
    gid = bytes(range(16))
    raw = rmw.encode_attachment(rmw.Attachment(1, 1_763_000_000_123_456_789, gid))
    assert len(raw) == rmw.ATTACHMENT_BYTES == 33
    assert raw[:8] == (1).to_bytes(8, "little", signed=True)
    assert raw[8:16] == (1_763_000_000_123_456_789).to_bytes(8, "little", signed=True)
    assert raw[16] == 0x10
    assert raw[17:] == gid
    assert rmw.decode_attachment(raw) == rmw.Attachment(1, 1_763_000_000_123_456_789, gid)


def test_attachment_as_zenoh_ext_serializer_writes_it() -> None:
    """zenoh-python's own serializer of (int64, int64, 16 bytes) gives the same bytes."""
    from zenoh.ext import Int64, z_serialize

    gid = bytes(range(100, 116))
    ours = rmw.encode_attachment(rmw.Attachment(7, 42, gid))
    theirs = z_serialize(Int64(7)).to_bytes() + z_serialize(Int64(42)).to_bytes()
    theirs += z_serialize(gid).to_bytes()
    assert ours == theirs


@pytest.mark.parametrize(
    "raw",
    [b"", bytes(32), bytes(34), bytes(16) + b"\x0f" + bytes(16), b"\x01" * 77],
)
def test_bad_attachments_are_refused(raw: bytes) -> None:
    with pytest.raises(rmw.AttachmentError):
        rmw.decode_attachment(raw)


def test_legacy_keyed_attachment_round_trips() -> None:
    a = rmw.Attachment(5, 123, b"\xab" * 16)
    raw = rmw.encode_legacy_attachment(a)
    assert raw.startswith(b"\x0fsequence_number" + struct.pack("<q", 5) + b"\x10source_timestamp")
    assert raw.endswith(b"\x0asource_gid\x10" + b"\xab" * 16)
    assert rmw.decode_attachment(raw) == a


def test_qos_string_of_the_issue_and_design_md() -> None:
    assert rmw.qos_string(rmw.Qos(depth=10)) == "::,10:,:,:,,"
    assert rmw.qos_string(rmw.DEFAULT_QOS) == "::,10:,:,:,,"
    assert rmw.qos_string(rmw.Qos(depth=7)) == "::,7:,:,:,,"
    assert rmw.qos_string(rmw.Qos()) == "::,:,:,:,,"
    best_effort = rmw.Qos(reliability=rmw.BEST_EFFORT, depth=1)
    assert rmw.qos_string(best_effort) == "2::,1:,:,:,,"
    latched = rmw.Qos(durability=rmw.TRANSIENT_LOCAL, depth=1)
    assert rmw.qos_string(latched) == ":1:,1:,:,:,,"
    assert rmw.qos_string(rmw.Qos(deadline=(0, 100_000_000))) == "::,:0,100000000:,:,,"


def test_mangling() -> None:
    assert rmw.mangle("") == "%"
    assert rmw.mangle("/") == "%"
    assert rmw.mangle("/cmd_vel") == "%cmd_vel"
    assert rmw.mangle("/robot1/cmd_vel") == "%robot1%cmd_vel"


def test_node_token_of_design_md() -> None:
    node = rmw.NodeInfo(0, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "listener")
    assert node.node_token() == "@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"


def test_endpoint_token_of_design_md() -> None:
    talker = rmw.NodeInfo(0, "8b20917502ee955ac4476e0266340d5c", 0, "talker")
    token = talker.endpoint_token(
        10, rmw.PUBLISHER, "/chatter", "std_msgs::msg::dds_::String_", STRING_HASH, rmw.Qos(depth=7)
    )
    assert token == (
        "@ros2_lv/0/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
        f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,"
    )


def test_tokens_with_a_namespace_and_an_enclave() -> None:
    node = rmw.NodeInfo(3, "abc", 2, "tp_remote", namespace="/robot1", enclave="/secure/x")
    assert node.node_token() == "@ros2_lv/3/abc/2/2/NN/%secure%x/%robot1/tp_remote"
    token = node.endpoint_token(
        5,
        rmw.SUBSCRIPTION,
        "/robot1/cmd_vel",
        "geometry_msgs::msg::dds_::Twist_",
        TWIST_HASH,
        rmw.DEFAULT_QOS,
    )
    assert token == (
        "@ros2_lv/3/abc/2/5/MS/%secure%x/%robot1/tp_remote/%robot1%cmd_vel/"
        f"geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}/::,10:,:,:,,"
    )
    with pytest.raises(ValueError):
        node.endpoint_token(5, rmw.NODE, "/x", "t", TWIST_HASH, rmw.DEFAULT_QOS)


def test_gid_is_16_bytes_and_differs_per_endpoint() -> None:
    a, b = rmw.gid_for("@ros2_lv/0/z/0/1/MP/x"), rmw.gid_for("@ros2_lv/0/z/0/2/MP/x")
    assert len(a) == len(b) == 16 and a != b


def test_namespace_check() -> None:
    assert rmw.check_namespace("") == ""
    assert rmw.check_namespace("/") == ""
    assert rmw.check_namespace("robot1") == "/robot1"
    with pytest.raises(ValueError):
        rmw.check_namespace("robot 1")
