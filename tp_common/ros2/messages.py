"""ROS 2 message types: the one place that builds, encodes, decodes and reads them.

Everything goes through ``rosbags``' built-in ROS 2 Jazzy typestore, so no ROS installation
is needed. Its RIHS01 hashes (REP 2011) are the ones rmw_zenoh puts in every data key
(``geometry_msgs/msg/Twist`` is ``RIHS01_9c45bf16...``, ``nav_msgs/msg/Odometry`` is
``RIHS01_3cc97dc7...``); the six types used here hash the same in Humble, Jazzy, Kilted and
Lyrical's stores, so one store serves every current distribution.

Conventions (decisions, made here once):

- Stamps are integer nanoseconds since the epoch, split into ``builtin_interfaces/Time``'s
  ``sec`` (int32) and ``nanosec`` (uint32, ``[0, 1e9)``); a stamp outside int32 seconds is a
  ``ValueError`` rather than a wrapped time.
- Planar poses are ``(x, y, yaw)`` in m, m, rad (REP 103: x forward, y left, yaw about +z);
  the quaternion is the pure yaw ``(0, 0, sin(yaw/2), cos(yaw/2))`` and ``z`` is 0.
- A planar covariance is 3x3 over ``(x, y, yaw)`` (m², m·rad, rad²). ROS's 6x6 covariance is
  row-major over ``(x, y, z, rot x, rot y, rot z)``, so the 3x3 goes to rows and columns
  ``0, 1, 5``; the rest is 0, as AMCL writes for a planar robot.
- A velocity is ``(v, w)``: forward m/s along the body's +x and yaw rate rad/s about +z.
- CDR is little endian with its encapsulation header ``00 01 00 00``, as rmw_zenoh sends it.
"""

from __future__ import annotations

import math
import struct

import numpy as np
from numpy.typing import NDArray
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.stores.ros2_jazzy import (
    builtin_interfaces__msg__Time as Time,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Point as Point,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Pose as Pose,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__PoseStamped as PoseStamped,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__PoseWithCovariance as PoseWithCovariance,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__PoseWithCovarianceStamped as PoseWithCovarianceStamped,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Quaternion as Quaternion,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Twist as Twist,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__TwistStamped as TwistStamped,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__TwistWithCovariance as TwistWithCovariance,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Vector3 as Vector3,
)
from rosbags.typesys.stores.ros2_jazzy import (
    nav_msgs__msg__Odometry as Odometry,
)
from rosbags.typesys.stores.ros2_jazzy import (
    sensor_msgs__msg__Image as Image,
)
from rosbags.typesys.stores.ros2_jazzy import (
    std_msgs__msg__Header as Header,
)

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
"""The rosbags typestore every ROS 2 message of the project goes through."""

TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_WITH_COVARIANCE_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
IMAGE = "sensor_msgs/msg/Image"

POSE_TYPES = (POSE_STAMPED, POSE_WITH_COVARIANCE_STAMPED, ODOMETRY)
"""The message types ``pose_from_msg`` reads."""
TWIST_TYPES = (TWIST, TWIST_STAMPED)
"""The message types ``twist_from_msg`` reads."""

CDR_LE_HEADER = b"\x00\x01\x00\x00"
"""CDR encapsulation header: plain CDR, little endian, no options."""

_COV6_INDEX = (0, 1, 5)
"""Rows and columns of ROS's 6x6 covariance that hold x, y and yaw (rot z)."""
# Their 9 entries' places in the 36 row-major floats (a flat take is 5x faster than np.ix_).
_COV36_FLAT = np.array([6 * r + c for r in _COV6_INDEX for c in _COV6_INDEX])

_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1
_NS_PER_S = 1_000_000_000


def _known(msgtype: str) -> None:
    if msgtype not in TYPESTORE.types:
        raise ValueError(f"unknown ROS 2 message type {msgtype!r} (expected pkg/msg/Name)")


def dds_type_name(msgtype: str) -> str:
    """The DDS type name rmw_zenoh puts in keys: ``pkg/msg/Name`` -> ``pkg::msg::dds_::Name_``."""
    parts = msgtype.split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"ROS 2 message type {msgtype!r} is not pkg/msg/Name")
    pkg, kind, name = parts
    return f"{pkg}::{kind}::dds_::{name}_"


def type_hash(msgtype: str) -> str:
    """The type's REP 2011 hash, ``RIHS01_`` and 64 lowercase hex digits."""
    _known(msgtype)
    return TYPESTORE.hash_rihs01(msgtype)


def msgdef(msgtype: str) -> str:
    """The type's ROS 2 ``.msg`` schema text with its dependencies (MCAP's ``ros2msg``)."""
    _known(msgtype)
    text, _md5 = TYPESTORE.generate_msgdef(msgtype, ros_version=2)
    return text


def encode(msg: object, msgtype: str) -> bytes:
    """Serialise ``msg`` (a rosbags message of ``msgtype``) to little-endian CDR with its header."""
    _known(msgtype)
    try:
        return bytes(TYPESTORE.serialize_cdr(msg, msgtype, little_endian=True))
    except (struct.error, AttributeError, TypeError) as exc:
        raise ValueError(f"cannot encode a {type(msg).__name__} as {msgtype}: {exc}") from exc


def decode(data: bytes | memoryview, msgtype: str) -> object:
    """Parse CDR ``data`` (with its 4-byte header, either endianness) as a ``msgtype``.

    Raises
    ------
    ValueError
        The bytes are not a ``msgtype`` (too short, bad header, size mismatch, bad string...),
        or ``msgtype`` is unknown. No other exception escapes.
    """
    _known(msgtype)
    try:
        return TYPESTORE.deserialize_cdr(data, msgtype)
    except Exception as exc:
        # Besides rosbags' own SerdeError (an Exception, not a ValueError), its generated
        # parsers raise whatever a malformed buffer provokes: struct.error or IndexError on a
        # short buffer, UnicodeDecodeError on a bad string, MemoryError on an absurd sequence
        # length. Callers drop and count bad messages: they catch one thing.
        raise ValueError(f"malformed {msgtype} ({len(data)} bytes): {exc}") from exc


# ---- builders: SI values and int ns stamps in, rosbags messages out ----


def stamp(stamp_ns: int) -> Time:
    """``builtin_interfaces/Time`` from ns since the epoch (floor to the second, ns remainder)."""
    sec, nanosec = divmod(int(stamp_ns), _NS_PER_S)
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise ValueError(f"stamp {stamp_ns} ns is outside builtin_interfaces/Time's int32 seconds")
    return Time(sec=sec, nanosec=nanosec)


def stamp_ns(time: Time) -> int:
    """Ns since the epoch from a ``builtin_interfaces/Time``."""
    return int(time.sec) * _NS_PER_S + int(time.nanosec)


def header(stamp_ns: int, frame_id: str) -> Header:
    """``std_msgs/Header`` with the stamp in ns since the epoch."""
    return Header(stamp=stamp(stamp_ns), frame_id=frame_id)


def yaw_quaternion(yaw_rad: float) -> Quaternion:
    """The pure-yaw unit quaternion (rotation of ``yaw_rad`` about +z)."""
    half = 0.5 * yaw_rad
    return Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))


def quaternion_yaw(q: Quaternion) -> float:
    """Yaw (rad, in (-pi, pi]) of a quaternion: its rotation about +z (ZYX Euler's first angle).

    Both atan2 terms are quadratic in the quaternion (``w² + x² - y² - z²`` rather than the
    unit-norm shortcut ``1 - 2(y² + z²)``), so a slightly unnormalised quaternion from another
    node gives the same yaw without normalising it first.
    """
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), q.w * q.w + q.x * q.x - q.y * q.y - q.z * q.z)


def _planar_pose(x: float, y: float, yaw: float) -> Pose:
    return Pose(position=Point(x=float(x), y=float(y), z=0.0), orientation=yaw_quaternion(yaw))


def cov6_from_cov3(cov3x3: NDArray[np.float64]) -> NDArray[np.float64]:
    """ROS's 36-element row-major 6x6 covariance from a 3x3 over ``(x, y, yaw)``."""
    c3 = np.asarray(cov3x3, dtype=np.float64)
    if c3.shape != (3, 3):
        raise ValueError(f"planar covariance must be 3x3 over (x, y, yaw), got shape {c3.shape}")
    c36 = np.zeros(36, dtype=np.float64)
    c36[_COV36_FLAT] = c3.reshape(9)
    return c36


def cov3_from_cov6(cov36: NDArray[np.float64]) -> NDArray[np.float64]:
    """The 3x3 over ``(x, y, yaw)`` of ROS's 36-element row-major 6x6 covariance (a copy)."""
    c = np.asarray(cov36, dtype=np.float64)
    if c.size != 36:
        raise ValueError(f"ROS covariance must have 36 elements, got {c.size}")
    return c.reshape(36)[_COV36_FLAT].reshape(3, 3)  # a take copies


def pose_stamped(stamp_ns: int, frame_id: str, x: float, y: float, yaw: float) -> PoseStamped:
    """``geometry_msgs/PoseStamped`` of a planar pose (m, m, rad) at ``stamp_ns``."""
    return PoseStamped(header=header(stamp_ns, frame_id), pose=_planar_pose(x, y, yaw))


def pose_with_covariance_stamped(
    stamp_ns: int,
    frame_id: str,
    x: float,
    y: float,
    yaw: float,
    cov3x3: NDArray[np.float64],
) -> PoseWithCovarianceStamped:
    """``geometry_msgs/PoseWithCovarianceStamped`` of a planar pose and its (x, y, yaw) 3x3."""
    return PoseWithCovarianceStamped(
        header=header(stamp_ns, frame_id),
        pose=PoseWithCovariance(pose=_planar_pose(x, y, yaw), covariance=cov6_from_cov3(cov3x3)),
    )


def twist(v: float, w: float) -> Twist:
    """``geometry_msgs/Twist`` of a planar velocity: ``v`` m/s along +x, ``w`` rad/s about +z."""
    return Twist(
        linear=Vector3(x=float(v), y=0.0, z=0.0),
        angular=Vector3(x=0.0, y=0.0, z=float(w)),
    )


def twist_stamped(stamp_ns: int, frame_id: str, v: float, w: float) -> TwistStamped:
    """``geometry_msgs/TwistStamped`` of a planar velocity at ``stamp_ns``."""
    return TwistStamped(header=header(stamp_ns, frame_id), twist=twist(v, w))


def odometry(
    stamp_ns: int,
    frame_id: str,
    child_frame_id: str,
    x: float,
    y: float,
    yaw: float,
    v: float,
    w: float,
    *,
    pose_cov3x3: NDArray[np.float64] | None = None,
) -> Odometry:
    """``nav_msgs/Odometry``: the pose in ``frame_id``, the velocity in ``child_frame_id``.

    ``pose_cov3x3`` is the pose's (x, y, yaw) covariance; without it the covariances are all 0,
    the message's default, which ``pose_from_msg`` reads back as "not given".
    """
    pose_cov = cov6_from_cov3(pose_cov3x3) if pose_cov3x3 is not None else np.zeros(36)
    return Odometry(
        header=header(stamp_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=PoseWithCovariance(pose=_planar_pose(x, y, yaw), covariance=pose_cov),
        twist=TwistWithCovariance(twist=twist(v, w), covariance=np.zeros(36)),
    )


def image(stamp_ns: int, frame_id: str, rgb: NDArray[np.uint8]) -> Image:
    """``sensor_msgs/Image``, encoding ``rgb8``, of an HxWx3 uint8 frame (no copy if contiguous)."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"image must be HxWx3 uint8, got shape {rgb.shape} dtype {rgb.dtype}")
    height, width = int(rgb.shape[0]), int(rgb.shape[1])
    return Image(
        header=header(stamp_ns, frame_id),
        height=height,
        width=width,
        encoding="rgb8",
        is_bigendian=0,
        step=3 * width,
        data=np.ascontiguousarray(rgb).reshape(-1),
    )


# ---- readers: rosbags messages in, SI values out ----


def _cov3_or_none(cov36: NDArray[np.float64]) -> NDArray[np.float64] | None:
    # An all-zero covariance is the message's default: the sender did not fill it (many
    # odometry publishers do not). None tells the caller to use its own configured noise
    # rather than fuse a measurement as exact.
    c3 = cov3_from_cov6(cov36)
    return None if not np.any(c3) else c3


def pose_from_msg(
    msg: object, msgtype: str
) -> tuple[int, float, float, float, NDArray[np.float64] | None]:
    """``(stamp_ns, x, y, yaw, cov3x3 | None)`` of a pose message (one of ``POSE_TYPES``).

    ``cov3x3`` is None for a PoseStamped and for an all-zero (unfilled) covariance.
    """
    if msgtype == POSE_STAMPED and isinstance(msg, PoseStamped):
        pose, cov = msg.pose, None
    elif msgtype == POSE_WITH_COVARIANCE_STAMPED and isinstance(msg, PoseWithCovarianceStamped):
        pose, cov = msg.pose.pose, _cov3_or_none(msg.pose.covariance)
    elif msgtype == ODOMETRY and isinstance(msg, Odometry):
        pose, cov = msg.pose.pose, _cov3_or_none(msg.pose.covariance)
    else:
        raise ValueError(
            f"pose_from_msg reads {', '.join(POSE_TYPES)}; got {type(msg).__name__} as {msgtype!r}"
        )
    return (
        stamp_ns(msg.header.stamp),
        float(pose.position.x),
        float(pose.position.y),
        quaternion_yaw(pose.orientation),
        cov,
    )


def twist_from_msg(msg: object, msgtype: str) -> tuple[float, float]:
    """``(v, w)`` (m/s, rad/s) of a Twist or TwistStamped: linear x and angular z."""
    if msgtype == TWIST and isinstance(msg, Twist):
        tw = msg
    elif msgtype == TWIST_STAMPED and isinstance(msg, TwistStamped):
        tw = msg.twist
    else:
        raise ValueError(
            f"twist_from_msg reads {', '.join(TWIST_TYPES)};"
            f" got {type(msg).__name__} as {msgtype!r}"
        )
    return float(tw.linear.x), float(tw.angular.z)


def image_from_msg(msg: object) -> NDArray[np.uint8]:
    """HxWx3 uint8 RGB frame of a ``sensor_msgs/Image`` in ``rgb8`` or ``bgr8`` (a view if rgb8).

    Raises ValueError on another encoding or when the data does not hold height rows of step bytes.
    """
    if not isinstance(msg, Image):
        raise ValueError(f"image_from_msg reads {IMAGE}; got {type(msg).__name__}")
    if msg.encoding not in ("rgb8", "bgr8"):
        raise ValueError(f"image encoding {msg.encoding!r} is not supported (rgb8 or bgr8)")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < 3 * w or data.size != h * step:
        raise ValueError(
            f"image {w}x{h} step {step} does not match its {data.size} data bytes ({msg.encoding})"
        )
    rows = data.reshape(h, step)[:, : 3 * w].reshape(h, w, 3)
    return rows[:, :, ::-1] if msg.encoding == "bgr8" else rows
