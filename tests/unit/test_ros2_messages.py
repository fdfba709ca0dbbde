"""ROS 2 messages (tp_common/ros2/messages.py): the issue's hashes and DDS names, CDR bytes,
round trips of every builder through its reader, and malformed bytes refused as ValueError."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from tp_common.ros2 import messages as m

# The exact strings of issue 15 (from rmw_zenoh's design.md): a wrong one means no data.
TWIST_HASH = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
ODOMETRY_HASH = "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"

STAMP_NS = 1_765_800_000_123_456_789


def test_type_hashes_of_the_issue() -> None:
    assert m.type_hash(m.TWIST) == TWIST_HASH
    assert m.type_hash(m.ODOMETRY) == ODOMETRY_HASH
    for t in (m.TWIST_STAMPED, m.POSE_STAMPED, m.POSE_WITH_COVARIANCE_STAMPED, m.IMAGE):
        h = m.type_hash(t)
        assert h.startswith("RIHS01_") and len(h) == 7 + 64 and int(h[7:], 16) >= 0


def test_dds_type_names_of_the_issue() -> None:
    assert m.dds_type_name(m.TWIST) == "geometry_msgs::msg::dds_::Twist_"
    assert m.dds_type_name(m.ODOMETRY) == "nav_msgs::msg::dds_::Odometry_"
    assert m.dds_type_name(m.IMAGE) == "sensor_msgs::msg::dds_::Image_"
    with pytest.raises(ValueError, match="pkg/msg/Name"):
        m.dds_type_name("Twist")


def test_unknown_type_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="unknown ROS 2 message type"):
        m.type_hash("geometry_msgs/msg/Nope")
    with pytest.raises(ValueError, match="unknown ROS 2 message type"):
        m.decode(b"\x00\x01\x00\x00", "geometry_msgs/msg/Nope")


def test_twist_cdr_bytes_exactly() -> None:
    # Twist is six float64 with no padding after the 4-byte header: 52 bytes, every one known.
    data = m.encode(m.twist(0.5, -1.25), m.TWIST)
    assert data[:4] == b"\x00\x01\x00\x00" == m.CDR_LE_HEADER
    assert data == m.CDR_LE_HEADER + struct.pack("<6d", 0.5, 0.0, 0.0, 0.0, 0.0, -1.25)


def test_pose_stamped_cdr_layout() -> None:
    data = m.encode(m.pose_stamped(STAMP_NS, "map", 1.0, -2.0, 0.0), m.POSE_STAMPED)
    assert data[:4] == m.CDR_LE_HEADER
    sec, nanosec, strlen = struct.unpack_from("<iII", data, 4)
    assert (sec, nanosec) == divmod(STAMP_NS, 1_000_000_000)
    assert strlen == 4 and data[16:20] == b"map\x00"  # CDR strings count their NUL
    # CDR aligns to the payload's start, after the header: the doubles start at payload
    # offset 16 (already 8-aligned), byte 20 of the message, and end it.
    assert struct.unpack_from("<7d", data, 20) == (1.0, -2.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    assert len(data) == 20 + 7 * 8


@pytest.mark.parametrize("yaw", [0.0, 0.3, -0.3, 1.5, -2.9, math.pi - 1e-9, -math.pi + 1e-9])
def test_yaw_quaternion_round_trip(yaw: float) -> None:
    q = m.yaw_quaternion(yaw)
    assert math.isclose(q.x**2 + q.y**2 + q.z**2 + q.w**2, 1.0)
    assert (q.x, q.y) == (0.0, 0.0)
    assert math.isclose(m.quaternion_yaw(q), yaw, abs_tol=1e-12)


def test_quaternion_yaw_of_a_general_rotation_and_wrap() -> None:
    # yaw 3.5 rad wraps to 3.5 - 2 pi; a non-unit quaternion gives the same yaw.
    q = m.yaw_quaternion(3.5)
    assert math.isclose(m.quaternion_yaw(q), 3.5 - 2 * math.pi, abs_tol=1e-12)
    q.x, q.y, q.z, q.w = 0.0, 0.0, 2 * q.z, 2 * q.w
    assert math.isclose(m.quaternion_yaw(q), 3.5 - 2 * math.pi, abs_tol=1e-12)
    # Roll 90 degrees then yaw 90 degrees (ZYX): yaw reads 90 degrees.
    r, y = math.pi / 2, math.pi / 2
    q.x = math.sin(r / 2) * math.cos(y / 2)
    q.y = math.sin(r / 2) * math.sin(y / 2)
    q.z = math.cos(r / 2) * math.sin(y / 2)
    q.w = math.cos(r / 2) * math.cos(y / 2)
    assert math.isclose(m.quaternion_yaw(q), math.pi / 2, abs_tol=1e-12)


def test_covariance_layout_is_ros_row_major_x_y_rotz() -> None:
    c3 = np.array([[1.0, 2.0, 3.0], [2.0, 5.0, 6.0], [3.0, 6.0, 9.0]])
    c6 = m.cov6_from_cov3(c3).reshape(6, 6)
    assert c6[0, 0] == 1.0 and c6[0, 1] == 2.0 and c6[0, 5] == 3.0
    assert c6[1, 1] == 5.0 and c6[1, 5] == 6.0 and c6[5, 5] == 9.0 and c6[5, 0] == 3.0
    assert np.count_nonzero(c6) == 9  # z, roll and pitch left at 0, as AMCL writes them
    flat = m.cov6_from_cov3(c3)
    assert flat[5] == 3.0 and flat[35] == 9.0 and flat[6 + 1] == 5.0
    np.testing.assert_array_equal(m.cov3_from_cov6(flat), c3)
    with pytest.raises(ValueError, match="3x3"):
        m.cov6_from_cov3(np.eye(2))


def test_pose_stamped_round_trip() -> None:
    msg = m.pose_stamped(STAMP_NS, "map", 1.25, -0.5, 2.0)
    back = m.decode(m.encode(msg, m.POSE_STAMPED), m.POSE_STAMPED)
    t, x, y, yaw, cov = m.pose_from_msg(back, m.POSE_STAMPED)
    assert (t, x, y, cov) == (STAMP_NS, 1.25, -0.5, None)
    assert math.isclose(yaw, 2.0, abs_tol=1e-12)
    assert back.header.frame_id == "map"  # type: ignore[attr-defined]


def test_pose_with_covariance_round_trip() -> None:
    c3 = np.array([[0.01, 0.002, 0.0], [0.002, 0.02, 0.001], [0.0, 0.001, 0.003]])
    msg = m.pose_with_covariance_stamped(STAMP_NS, "map", 3.0, 4.0, -1.0, c3)
    data = m.encode(msg, m.POSE_WITH_COVARIANCE_STAMPED)
    t, x, y, yaw, cov = m.pose_from_msg(
        m.decode(data, m.POSE_WITH_COVARIANCE_STAMPED), m.POSE_WITH_COVARIANCE_STAMPED
    )
    assert (t, x, y) == (STAMP_NS, 3.0, 4.0) and math.isclose(yaw, -1.0, abs_tol=1e-12)
    assert cov is not None
    np.testing.assert_array_equal(cov, c3)
    # A zero covariance is the message's default, "not given": None, not an exact measurement.
    zero = m.pose_with_covariance_stamped(STAMP_NS, "map", 3.0, 4.0, -1.0, np.zeros((3, 3)))
    assert m.pose_from_msg(zero, m.POSE_WITH_COVARIANCE_STAMPED)[4] is None


def test_odometry_round_trip() -> None:
    msg = m.odometry(STAMP_NS, "odom", "base_link", 0.5, 0.25, 0.1, 0.4, -0.2)
    back = m.decode(m.encode(msg, m.ODOMETRY), m.ODOMETRY)
    t, x, y, yaw, cov = m.pose_from_msg(back, m.ODOMETRY)
    assert (t, x, y, cov) == (STAMP_NS, 0.5, 0.25, None)
    assert math.isclose(yaw, 0.1, abs_tol=1e-12)
    assert back.child_frame_id == "base_link"  # type: ignore[attr-defined]
    assert back.twist.twist.linear.x == 0.4 and back.twist.twist.angular.z == -0.2  # type: ignore[attr-defined]
    c3 = np.diag([1e-4, 2e-4, 3e-4])
    with_cov = m.odometry(STAMP_NS, "odom", "base_link", 0, 0, 0, 0, 0, pose_cov3x3=c3)
    got = m.pose_from_msg(m.decode(m.encode(with_cov, m.ODOMETRY), m.ODOMETRY), m.ODOMETRY)[4]
    assert got is not None
    np.testing.assert_array_equal(got, c3)


def test_twist_round_trips() -> None:
    assert m.twist_from_msg(m.decode(m.encode(m.twist(0.3, 0.7), m.TWIST), m.TWIST), m.TWIST) == (
        0.3,
        0.7,
    )
    ts = m.twist_stamped(STAMP_NS, "base_link", -0.1, 0.2)
    back = m.decode(m.encode(ts, m.TWIST_STAMPED), m.TWIST_STAMPED)
    assert m.twist_from_msg(back, m.TWIST_STAMPED) == (-0.1, 0.2)
    assert m.stamp_ns(back.header.stamp) == STAMP_NS  # type: ignore[attr-defined]


def test_readers_refuse_the_wrong_type() -> None:
    with pytest.raises(ValueError, match="pose_from_msg reads"):
        m.pose_from_msg(m.twist(0, 0), m.POSE_STAMPED)
    with pytest.raises(ValueError, match="twist_from_msg reads"):
        m.twist_from_msg(m.pose_stamped(0, "map", 0, 0, 0), m.TWIST)
    with pytest.raises(ValueError, match="cannot encode"):
        m.encode(m.twist(0, 0), m.POSE_STAMPED)


def test_image_round_trip_rgb8_and_bgr8() -> None:
    rgb = np.random.default_rng(3).integers(0, 256, (6, 5, 3), dtype=np.uint8)
    msg = m.image(STAMP_NS, "camera", rgb)
    assert (msg.encoding, msg.height, msg.width, msg.step) == ("rgb8", 6, 5, 15)
    back = m.decode(m.encode(msg, m.IMAGE), m.IMAGE)
    np.testing.assert_array_equal(m.image_from_msg(back), rgb)
    # A bgr8 camera (the common ROS driver default) reads as RGB too.
    msg.encoding = "bgr8"
    msg.data = np.ascontiguousarray(rgb[:, :, ::-1]).reshape(-1)
    np.testing.assert_array_equal(m.image_from_msg(msg), rgb)


def test_image_with_row_padding() -> None:
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    msg = m.image(0, "camera", rgb)
    msg.step = 12  # 9 bytes of pixels and 3 of padding a row
    msg.data = np.concatenate([rgb[0].reshape(-1), [0, 0, 0], rgb[1].reshape(-1), [0, 0, 0]])
    np.testing.assert_array_equal(m.image_from_msg(msg.__class__(**vars(msg))), rgb)


def test_image_refuses_a_wrong_encoding_or_size() -> None:
    msg = m.image(0, "camera", np.zeros((4, 4, 3), dtype=np.uint8))
    msg.encoding = "mono8"
    with pytest.raises(ValueError, match="mono8"):
        m.image_from_msg(msg)
    msg.encoding, msg.height = "rgb8", 5
    with pytest.raises(ValueError, match="does not match"):
        m.image_from_msg(msg)
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        m.image(0, "camera", np.zeros((4, 4), dtype=np.uint8))
    with pytest.raises(ValueError, match="image_from_msg reads"):
        m.image_from_msg(m.twist(0, 0))


def test_stamps_split_and_range() -> None:
    t = m.stamp(-1)  # just before the epoch: sec -1, nanosec 999999999
    assert (t.sec, t.nanosec) == (-1, 999_999_999) and m.stamp_ns(t) == -1
    with pytest.raises(ValueError, match="int32"):
        m.stamp(2**31 * 1_000_000_000)


def test_malformed_bytes_are_a_value_error() -> None:
    good = m.encode(m.pose_stamped(STAMP_NS, "map", 1.0, 2.0, 3.0), m.POSE_STAMPED)
    cases = [
        b"",
        b"\x00\x01",
        b"\x07\x07\x00\x00" + good[4:],  # not a CDR encapsulation
        good[:-1],  # short
        good[:20],
        good + b"\x00" * 16,  # too long
        good[:12] + b"\xff\xff\xff\x7f" + good[16:],  # absurd string length
        good[:16] + b"\xff\xfe\x00\x00" + good[20:],  # not UTF-8
    ]
    for data in cases:
        with pytest.raises(ValueError, match="malformed geometry_msgs/msg/PoseStamped"):
            m.decode(data, m.POSE_STAMPED)
    img = m.encode(m.image(0, "c", np.zeros((2, 2, 3), dtype=np.uint8)), m.IMAGE)
    with pytest.raises(ValueError, match="malformed"):
        m.decode(img[:-5], m.IMAGE)


def test_random_bytes_never_raise_anything_but_value_error() -> None:
    rng = np.random.default_rng(15)
    good = {
        t: m.encode(msg, t)
        for t, msg in [
            (m.POSE_STAMPED, m.pose_stamped(1, "map", 1, 2, 3)),
            (m.ODOMETRY, m.odometry(1, "odom", "base_link", 1, 2, 3, 4, 5)),
            (m.IMAGE, m.image(1, "camera", np.zeros((2, 3, 3), dtype=np.uint8))),
            (m.TWIST_STAMPED, m.twist_stamped(1, "base_link", 1, 2)),
        ]
    }
    for t, data in good.items():
        for _ in range(500):
            mutated = bytearray(data)
            for i in rng.integers(0, len(mutated), size=int(rng.integers(1, 4))):
                mutated[i] = int(rng.integers(0, 256))
            cut = bytes(mutated[: int(rng.integers(0, len(mutated) + 1))])
            for candidate in (bytes(mutated), cut):
                try:
                    m.decode(candidate, t)
                except ValueError:
                    pass


def test_schema_text_is_ros2_msg() -> None:
    text = m.msgdef(m.POSE_WITH_COVARIANCE_STAMPED)
    assert text.startswith("std_msgs/Header header\n")
    assert "MSG: geometry_msgs/PoseWithCovariance" in text
    assert "float64[36] covariance" in text
    assert "builtin_interfaces/Time stamp" in text
