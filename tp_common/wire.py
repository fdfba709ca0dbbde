"""The wire contract v1 (``docs/protocol.md``): key expressions and the msgpack codec.

Every payload is a msgpack map with ``ver`` (int, 1), ``seq`` (int, per publisher)
and ``stamp_ns`` (sender's ``time.time_ns()``). Decoders validate everything a
consumer relies on and raise :class:`WireError` with a short reason; receivers
count and drop such messages (:class:`BadMessages`) and never let them reach an
estimator or a motor.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import msgpack

#: Version of the wire contract this module speaks.
WIRE_VERSION = 1

#: Largest payload a decoder looks at (bytes); larger ones are refused unread.
MAX_PAYLOAD_BYTES = 1 << 20
#: Most poses one truth message carries.
MAX_TRUTH_BATCH = 1000
#: Longest ``sender`` id of a command or e-stop (characters).
MAX_SENDER_CHARS = 128

REMOTE = "remote"
OPERATOR = "operator"


class WireError(ValueError):
    """A payload that does not follow the wire contract; ``reason`` is short."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


@dataclass(frozen=True)
class Keys:
    """Key expressions of one robot's run: ``<ns>/<robot>/...``."""

    namespace: str
    robot_id: str

    @property
    def root(self) -> str:
        """``<ns>/<robot>``."""
        return f"{self.namespace}/{self.robot_id}"

    def out(self, site: str, topic: str) -> str:
        """Where ``site`` publishes ``topic``: ``<ns>/<robot>/<site>/out/<topic>``."""
        return f"{self.root}/{site}/out/{topic}"

    def inp(self, site: str, topic: str) -> str:
        """Where ``site`` receives ``topic``: ``<ns>/<robot>/<site>/in/<topic>``."""
        return f"{self.root}/{site}/in/{topic}"

    @property
    def truth(self) -> str:
        """Ground truth for experiments; never passes through the channel."""
        return f"{self.root}/truth"

    @property
    def remote_alive(self) -> str:
        """Liveliness token of the robot."""
        return f"{self.root}/remote/alive"

    @property
    def channel_config(self) -> str:
        """The channel's configuration queryable for this robot."""
        return f"{self.root}/channel/config"

    @property
    def channel_stats(self) -> str:
        """The channel's counters for this robot."""
        return f"{self.root}/channel/stats"

    def out_prefix(self, site: str) -> str:
        """``<ns>/<robot>/<site>/out/``: what follows it is the topic."""
        return f"{self.root}/{site}/out/"

    def in_prefix(self, site: str) -> str:
        """``<ns>/<robot>/<site>/in/``: what follows it is the topic."""
        return f"{self.root}/{site}/in/"


@dataclass(frozen=True, slots=True)
class Pose:
    """A pose message (``topic = pose``; also used for truth).

    Attributes
    ----------
    seq, stamp_ns:
        Header: per-publisher sequence number, sender's ``time.time_ns()``.
    step:
        Remote simulation step at which the pose was taken.
    x, y, yaw:
        Pose in the world frame (m, m, rad; REP 103, yaw counter-clockwise).
    cmd_seq:
        ``seq`` of the last velocity command applied, -1 if none.
    cov:
        Optional 3x3 covariance of (x, y, yaw), 9 floats row-major.
    sender:
        The publishing process's session (empty if not given): ``seq`` counts
        from 0 again when the robot restarts, so a receiver tells poses apart
        by ``(sender, seq)``.
    """

    seq: int
    stamp_ns: int
    step: int
    x: float
    y: float
    yaw: float
    cmd_seq: int = -1
    cov: tuple[float, ...] | None = None
    sender: str = ""


@dataclass(frozen=True, slots=True)
class CmdVel:
    """A velocity command (``topic = cmd_vel``): ``linear`` (m/s), ``angular`` (rad/s).

    ``sender`` identifies the publishing process (empty if not given), so that a
    receiver can keep sequence numbers per sender. ``end`` marks the zero
    commands with which an operator ends its session: the robot brakes when
    they stop coming, as always, and knows that was meant.
    """

    seq: int
    stamp_ns: int
    linear: float
    angular: float
    sender: str = ""
    end: bool = False


@dataclass(frozen=True, slots=True)
class Odometry:
    """Wheel odometry (``topic = odom``): the pose the robot believes it has.

    Attributes
    ----------
    seq, stamp_ns:
        Header: per-publisher sequence number, sender's ``time.time_ns()``.
    step:
        Remote simulation step at which the odometry was read.
    x, y, yaw:
        Pose integrated from the wheel encoders with the nominal kinematics since
        the robot started (m, m, rad; world frame, REP 103). It drifts from the
        truth by the robot's systematic errors and wheel slip.
    wheel_left, wheel_right:
        Wheel speeds measured by the encoders (rad/s, positive driving forward).
    """

    seq: int
    stamp_ns: int
    step: int
    x: float
    y: float
    yaw: float
    wheel_left: float
    wheel_right: float


#: The one pixel encoding of camera frames: 8-bit red, green, blue, row-major.
RGB8 = "rgb8"


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """A head-camera image (``topic = camera``).

    Attributes
    ----------
    seq, stamp_ns:
        Header; ``stamp_ns`` is when the camera's pose and the scene were taken,
        not when rendering finished.
    step:
        Remote simulation step the image shows.
    width, height:
        Image size (pixels).
    data:
        ``height`` rows of ``width`` pixels of 3 bytes (red, green, blue), top row
        first: ``3 * width * height`` bytes.
    encoding:
        Pixel encoding; only ``"rgb8"`` is defined.
    """

    seq: int
    stamp_ns: int
    step: int
    width: int
    height: int
    data: bytes
    encoding: str = RGB8


@dataclass(frozen=True, slots=True)
class Collision:
    """A collision of the robot with an obstacle (``topic = collisions``).

    Sent once when a contact episode begins (see :mod:`tp_common.model.room`).

    Attributes
    ----------
    seq, stamp_ns:
        Header.
    step:
        Remote simulation step at which the contact began.
    count:
        Collisions of this robot so far, this one included.
    obstacle:
        Name of what the robot ran into (a box's or person's name, or a wall).
    """

    seq: int
    stamp_ns: int
    step: int
    count: int
    obstacle: str


def _pack(obj: dict[str, Any]) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def encode_pose(p: Pose) -> bytes:
    """Encode a :class:`Pose` as a v1 msgpack map."""
    return _pack(_pose_map(p))


def _pose_map(p: Pose) -> dict[str, Any]:
    m: dict[str, Any] = {
        "ver": WIRE_VERSION,
        "seq": p.seq,
        "stamp_ns": p.stamp_ns,
        "step": p.step,
        "x": p.x,
        "y": p.y,
        "yaw": p.yaw,
        "cmd_seq": p.cmd_seq,
    }
    if p.cov is not None:
        m["cov"] = list(p.cov)
    if p.sender:
        m["sender"] = p.sender
    return m


def encode_cmd_vel(c: CmdVel) -> bytes:
    """Encode a :class:`CmdVel` as a v1 msgpack map."""
    m: dict[str, Any] = {
        "ver": WIRE_VERSION,
        "seq": c.seq,
        "stamp_ns": c.stamp_ns,
        "linear": c.linear,
        "angular": c.angular,
    }
    if c.sender:
        m["sender"] = c.sender
    if c.end:
        m["end"] = True
    return _pack(m)


def encode_odom(o: Odometry) -> bytes:
    """Encode an :class:`Odometry` as a v1 msgpack map."""
    return _pack(
        {
            "ver": WIRE_VERSION,
            "seq": o.seq,
            "stamp_ns": o.stamp_ns,
            "step": o.step,
            "x": o.x,
            "y": o.y,
            "yaw": o.yaw,
            "wheel_left": o.wheel_left,
            "wheel_right": o.wheel_right,
        }
    )


def encode_camera(f: CameraFrame) -> bytes:
    """Encode a :class:`CameraFrame` as a v1 msgpack map (``data`` as msgpack bin)."""
    return _pack(
        {
            "ver": WIRE_VERSION,
            "seq": f.seq,
            "stamp_ns": f.stamp_ns,
            "step": f.step,
            "width": f.width,
            "height": f.height,
            "encoding": f.encoding,
            "data": f.data,
        }
    )


def encode_collision(c: Collision) -> bytes:
    """Encode a :class:`Collision` as a v1 msgpack map."""
    return _pack(
        {
            "ver": WIRE_VERSION,
            "seq": c.seq,
            "stamp_ns": c.stamp_ns,
            "step": c.step,
            "count": c.count,
            "obstacle": c.obstacle,
        }
    )


def _unpack(payload: bytes) -> dict[str, Any]:
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError("too large")
    try:
        m = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception:  # msgpack raises many types for corrupt input
        raise WireError("not msgpack") from None
    if not isinstance(m, dict):
        raise WireError("not a map")
    ver = m.get("ver")
    if type(ver) is not int:
        raise WireError("no ver")
    if ver != WIRE_VERSION:
        raise WireError("other ver")
    return m


def _int(m: dict[str, Any], key: str) -> int:
    v = m.get(key)
    if type(v) is not int:
        raise WireError(f"bad {key}")
    return v


def _float(m: dict[str, Any], key: str) -> float:
    v = m.get(key)
    if type(v) is not float and type(v) is not int:
        raise WireError(f"bad {key}")
    f = float(v)
    if not math.isfinite(f):
        raise WireError(f"non-finite {key}")
    return f


def _header(m: dict[str, Any]) -> tuple[int, int]:
    seq = _int(m, "seq")
    stamp = _int(m, "stamp_ns")
    if seq < 0 or stamp < 0:
        raise WireError("negative header")
    return seq, stamp


def decode_pose(payload: bytes) -> Pose:
    """Decode and validate a pose message.

    Raises
    ------
    WireError
        If the payload is not a finite, complete v1 pose.
    """
    return _pose_from_map(_unpack(payload))


def _pose_from_map(m: dict[str, Any]) -> Pose:
    seq, stamp = _header(m)
    cmd_seq = m.get("cmd_seq", -1)
    if type(cmd_seq) is not int:
        raise WireError("bad cmd_seq")
    cov_raw = m.get("cov")
    cov: tuple[float, ...] | None = None
    if cov_raw is not None:
        if not isinstance(cov_raw, list) or len(cov_raw) != 9:
            raise WireError("bad cov")
        if not all(type(c) is float or type(c) is int for c in cov_raw):
            raise WireError("bad cov")
        cov = tuple(float(c) for c in cov_raw)
        if not all(math.isfinite(c) for c in cov):
            raise WireError("non-finite cov")
    return Pose(
        seq=seq,
        stamp_ns=stamp,
        step=_int(m, "step"),
        x=_float(m, "x"),
        y=_float(m, "y"),
        yaw=_float(m, "yaw"),
        cmd_seq=cmd_seq,
        cov=cov,
        sender=_sender(m),
    )


def encode_truth(batch: Sequence[Pose]) -> bytes:
    """Encode ground-truth poses, oldest first, as one v1 truth message: the
    newest is the message's own pose fields (what :func:`decode_pose` reads),
    the others are rows of ``earlier``."""
    if not batch or len(batch) > MAX_TRUTH_BATCH:
        raise ValueError(f"a truth batch holds 1 to {MAX_TRUTH_BATCH} poses, not {len(batch)}")
    *rest, newest = batch
    m = _pose_map(newest)
    if rest:
        m["earlier"] = [[p.seq, p.stamp_ns, p.step, p.x, p.y, p.yaw, p.cmd_seq] for p in rest]
    return _pack(m)


def decode_truth(payload: bytes) -> list[Pose]:
    """Decode and validate a truth message: every pose it carries, oldest first
    (a message without ``earlier`` is one pose).

    Raises
    ------
    WireError
        If the payload is not a valid v1 pose, or a row of ``earlier`` is not
        ``[seq, stamp_ns, step, x, y, yaw, cmd_seq]`` of finite numbers.
    """
    m = _unpack(payload)
    newest = _pose_from_map(m)
    rows = m.get("earlier")
    if rows is None:
        return [newest]
    if not isinstance(rows, list) or len(rows) >= MAX_TRUTH_BATCH:
        raise WireError("bad earlier")
    out = []
    for row in rows:
        if not isinstance(row, list) or len(row) != 7:
            raise WireError("bad earlier row")
        seq, stamp, step, x, y, yaw, cmd_seq = row
        if not all(type(v) is int for v in (seq, stamp, step, cmd_seq)) or seq < 0 or stamp < 0:
            raise WireError("bad earlier row")
        if not all(type(v) in (int, float) and math.isfinite(v) for v in (x, y, yaw)):
            raise WireError("bad earlier row")
        out.append(Pose(seq, stamp, step, float(x), float(y), float(yaw), cmd_seq,
                        sender=newest.sender))  # fmt: skip
    out.append(newest)
    return out


@dataclass(frozen=True, slots=True)
class EStop:
    """An emergency-stop request (``topic = estop``): ``engage`` latches a stop,
    ``engage = False`` clears it.

    ``sender`` identifies the publishing process (empty if not given): the robot
    orders e-stop messages per sender by ``seq``, as it does commands, and a
    clear must be newer than every engage it releases (``remote_site.safety``).
    """

    seq: int
    stamp_ns: int
    engage: bool
    sender: str = ""


def encode_estop(e: EStop) -> bytes:
    """Encode an :class:`EStop` as a v1 msgpack map."""
    m: dict[str, Any] = {
        "ver": WIRE_VERSION,
        "seq": e.seq,
        "stamp_ns": e.stamp_ns,
        "engage": e.engage,
    }
    if e.sender:
        m["sender"] = e.sender
    return _pack(m)


def decode_estop(payload: bytes) -> EStop:
    """Decode and validate an emergency-stop request.

    Raises
    ------
    WireError
        If the payload is not a complete v1 e-stop request.
    """
    m = _unpack(payload)
    seq, stamp = _header(m)
    engage = m.get("engage")
    if type(engage) is not bool:
        raise WireError("bad engage")
    return EStop(seq, stamp, engage, _sender(m))


def _sender(m: dict[str, Any]) -> str:
    sender = m.get("sender", "")
    if not isinstance(sender, str) or len(sender) > MAX_SENDER_CHARS:
        raise WireError("bad sender")
    return sender


def decode_cmd_vel(payload: bytes) -> CmdVel:
    """Decode and validate a velocity command.

    Raises
    ------
    WireError
        If the payload is not a finite, complete v1 command.
    """
    m = _unpack(payload)
    seq, stamp = _header(m)
    end = m.get("end", False)
    if not isinstance(end, bool):
        raise WireError("bad end")
    return CmdVel(
        seq=seq,
        stamp_ns=stamp,
        linear=_float(m, "linear"),
        angular=_float(m, "angular"),
        sender=_sender(m),
        end=end,
    )


def decode_odom(payload: bytes) -> Odometry:
    """Decode and validate an odometry message.

    Raises
    ------
    WireError
        If the payload is not a finite, complete v1 odometry message.
    """
    m = _unpack(payload)
    seq, stamp = _header(m)
    return Odometry(
        seq=seq,
        stamp_ns=stamp,
        step=_int(m, "step"),
        x=_float(m, "x"),
        y=_float(m, "y"),
        yaw=_float(m, "yaw"),
        wheel_left=_float(m, "wheel_left"),
        wheel_right=_float(m, "wheel_right"),
    )


#: Largest camera image side a decoder accepts (pixels).
MAX_IMAGE_SIDE_PX = 8192


def decode_camera(payload: bytes) -> CameraFrame:
    """Decode and validate a camera frame.

    Raises
    ------
    WireError
        If the payload is not a complete v1 frame whose ``data`` holds exactly
        ``3 * width * height`` bytes of ``rgb8``.
    """
    m = _unpack(payload)
    seq, stamp = _header(m)
    width = _int(m, "width")
    height = _int(m, "height")
    if not (0 < width <= MAX_IMAGE_SIDE_PX and 0 < height <= MAX_IMAGE_SIDE_PX):
        raise WireError("bad size")
    if m.get("encoding") != RGB8:
        raise WireError("bad encoding")
    data = m.get("data")
    if type(data) is not bytes:
        raise WireError("bad data")
    if len(data) != 3 * width * height:
        raise WireError("bad data size")
    return CameraFrame(
        seq=seq, stamp_ns=stamp, step=_int(m, "step"), width=width, height=height, data=data
    )


def decode_collision(payload: bytes) -> Collision:
    """Decode and validate a collision message.

    Raises
    ------
    WireError
        If the payload is not a complete v1 collision message.
    """
    m = _unpack(payload)
    seq, stamp = _header(m)
    count = _int(m, "count")
    if count < 1:
        raise WireError("bad count")
    obstacle = m.get("obstacle")
    if not isinstance(obstacle, str) or len(obstacle) > 128:
        raise WireError("bad obstacle")
    return Collision(seq=seq, stamp_ns=stamp, step=_int(m, "step"), count=count, obstacle=obstacle)


#: Most entries of a stats message's ``section_us`` a decoder accepts.
MAX_SECTIONS = 64
#: Longest name of a loop section in ``section_us`` (characters).
MAX_SECTION_CHARS = 64


@dataclass(frozen=True, slots=True)
class RemoteStats:
    """The robot's loop statistics (``topic = stats``), once a second.

    Informative: a decoder ignores fields it does not know, so fields may be added.

    Attributes
    ----------
    seq, stamp_ns:
        Header; ``stamp_ns`` is the stamp of the step the figures end with.
    step:
        Remote simulation step the figures end with.
    period_p50_ms, period_p99_ms:
        Percentiles of the absolute period error over the last second (ms).
    deadline_misses:
        Periods longer than two nominal ones, since the start.
    cpu_share:
        The robot process's CPU time over wall time in the last second (its
        camera renderer excluded).
    section_us:
        Mean time per step of each section of the loop over the last second (µs).
    odom_sent, camera_frames, camera_skipped, collisions, watchdog_trips, bad_messages:
        Counters since the start.
    estop_latched:
        Whether the emergency stop is latched.
    """

    seq: int
    stamp_ns: int
    step: int
    period_p50_ms: float
    period_p99_ms: float
    deadline_misses: int
    cpu_share: float
    section_us: Mapping[str, float]
    odom_sent: int
    camera_frames: int
    camera_skipped: int
    collisions: int
    watchdog_trips: int
    estop_latched: bool
    bad_messages: int


def encode_remote_stats(s: RemoteStats) -> bytes:
    """Encode :class:`RemoteStats` as a v1 msgpack map."""
    return _pack(
        {
            "ver": WIRE_VERSION,
            "seq": s.seq,
            "stamp_ns": s.stamp_ns,
            "step": s.step,
            "period_p50_ms": s.period_p50_ms,
            "period_p99_ms": s.period_p99_ms,
            "deadline_misses": s.deadline_misses,
            "cpu_share": s.cpu_share,
            "section_us": dict(s.section_us),
            "odom_sent": s.odom_sent,
            "camera_frames": s.camera_frames,
            "camera_skipped": s.camera_skipped,
            "collisions": s.collisions,
            "watchdog_trips": s.watchdog_trips,
            "estop_latched": s.estop_latched,
            "bad_messages": s.bad_messages,
        }
    )


def _count(m: dict[str, Any], key: str) -> int:
    v = _int(m, key)
    if v < 0:
        raise WireError(f"negative {key}")
    return v


def _sections(m: dict[str, Any]) -> dict[str, float]:
    raw = m.get("section_us")
    if not isinstance(raw, dict) or len(raw) > MAX_SECTIONS:
        raise WireError("bad section_us")
    if not all(isinstance(k, str) and len(k) <= MAX_SECTION_CHARS for k in raw):
        raise WireError("bad section_us")
    return {k: _float(raw, k) for k in raw}


def decode_remote_stats(payload: bytes) -> RemoteStats:
    """Decode and validate the robot's loop statistics; unknown fields are ignored.

    Raises
    ------
    WireError
        If the payload is not a v1 stats message with every field of
        :class:`RemoteStats`, finite and of its type.
    """
    m = _unpack(payload)
    seq, stamp = _header(m)
    latched = m.get("estop_latched")
    if type(latched) is not bool:
        raise WireError("bad estop_latched")
    return RemoteStats(
        seq=seq,
        stamp_ns=stamp,
        step=_count(m, "step"),
        period_p50_ms=_float(m, "period_p50_ms"),
        period_p99_ms=_float(m, "period_p99_ms"),
        deadline_misses=_count(m, "deadline_misses"),
        cpu_share=_float(m, "cpu_share"),
        section_us=_sections(m),
        odom_sent=_count(m, "odom_sent"),
        camera_frames=_count(m, "camera_frames"),
        camera_skipped=_count(m, "camera_skipped"),
        collisions=_count(m, "collisions"),
        watchdog_trips=_count(m, "watchdog_trips"),
        estop_latched=latched,
        bad_messages=_count(m, "bad_messages"),
    )


@dataclass(frozen=True, slots=True)
class LinkCounters:
    """One direction of the channel over the whole run (``downlink`` or ``uplink``).

    ``late`` counts releases more than 1 ms after their target; the release
    errors (realized minus target release time) are in µs.
    """

    received: int
    forwarded: int
    lost: int
    duplicated: int
    late: int
    release_error_p50_us: float
    release_error_p99_us: float
    release_error_max_us: float


@dataclass(frozen=True, slots=True)
class ConfigCounters:
    """The channel's configuration requests: applied (``updates``), refused as
    bad (``refused``), valid but changing nothing (``unchanged``), refused unread
    (``limited``)."""

    updates: int
    refused: int
    unchanged: int
    limited: int


@dataclass(frozen=True, slots=True)
class ChannelStats:
    """One robot's channel counters (``<ns>/<robot>/channel/stats``), about once a second.

    Informative: a decoder ignores fields it does not know, so fields may be added.
    """

    seq: int
    stamp_ns: int
    downlink: LinkCounters
    uplink: LinkCounters
    config: ConfigCounters


def encode_channel_stats(s: ChannelStats) -> bytes:
    """Encode :class:`ChannelStats` as a v1 msgpack map of maps."""
    return _pack(
        {
            "ver": WIRE_VERSION,
            "seq": s.seq,
            "stamp_ns": s.stamp_ns,
            "downlink": _as_map(s.downlink),
            "uplink": _as_map(s.uplink),
            "config": _as_map(s.config),
        }
    )


def _as_map(obj: LinkCounters | ConfigCounters) -> dict[str, Any]:
    return {f.name: getattr(obj, f.name) for f in fields(obj)}


def _submap(m: dict[str, Any], key: str) -> dict[str, Any]:
    sub = m.get(key)
    if not isinstance(sub, dict):
        raise WireError(f"bad {key}")
    return sub


def _link_counters(m: dict[str, Any], key: str) -> LinkCounters:
    sub = _submap(m, key)
    try:
        return LinkCounters(
            received=_count(sub, "received"),
            forwarded=_count(sub, "forwarded"),
            lost=_count(sub, "lost"),
            duplicated=_count(sub, "duplicated"),
            late=_count(sub, "late"),
            release_error_p50_us=_float(sub, "release_error_p50_us"),
            release_error_p99_us=_float(sub, "release_error_p99_us"),
            release_error_max_us=_float(sub, "release_error_max_us"),
        )
    except WireError as exc:
        raise WireError(f"{key}: {exc.reason}") from None


def decode_channel_stats(payload: bytes) -> ChannelStats:
    """Decode and validate a robot's channel counters; unknown fields are ignored.

    Raises
    ------
    WireError
        If the payload is not a v1 channel stats message with both directions'
        counters and the configuration counters, each of its type.
    """
    m = _unpack(payload)
    seq, stamp = _header(m)
    downlink = _link_counters(m, "downlink")
    uplink = _link_counters(m, "uplink")
    sub = _submap(m, "config")
    try:
        config = ConfigCounters(
            updates=_count(sub, "updates"),
            refused=_count(sub, "refused"),
            unchanged=_count(sub, "unchanged"),
            limited=_count(sub, "limited"),
        )
    except WireError as exc:
        raise WireError(f"config: {exc.reason}") from None
    return ChannelStats(seq, stamp, downlink, uplink, config)


class BadMessages:
    """Counts dropped messages by topic and reason; warns at most once per interval.

    Thread-safe: Zenoh calls subscribers from its own threads.
    """

    def __init__(self, logger: logging.Logger, interval_s: float = 1.0) -> None:
        self._log = logger
        self._interval_s = interval_s
        self._lock = threading.Lock()
        self._last_warn = -math.inf
        self._since_warn = 0
        self.counts: Counter[tuple[str, str]] = Counter()

    def drop(self, topic: str, reason: str) -> None:
        """Record one dropped message on ``topic`` for ``reason``."""
        now = time.monotonic()
        with self._lock:
            self.counts[(topic, reason)] += 1
            self._since_warn += 1
            if now - self._last_warn < self._interval_s:
                return
            n, self._since_warn, self._last_warn = self._since_warn, 0, now
        self._log.warning("dropped %d bad message(s); latest on %s: %s", n, topic, reason)

    @property
    def total(self) -> int:
        """All messages dropped so far."""
        with self._lock:
            return sum(self.counts.values())

    def summary(self) -> dict[str, int]:
        """Counts as ``{"topic: reason": n}``."""
        with self._lock:
            return {f"{t}: {r}": n for (t, r), n in sorted(self.counts.items())}
