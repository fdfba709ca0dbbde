"""``run.mcap``: the run as ROS 2 messages, beside the display's ``operator.rrd``.

Foxglove, ``ros2 bag`` (rosbag2's MCAP storage) and rerun (``rerun mcap convert``) open it.
It follows MCAP's ``ros2`` profile: schemas are ROS 2 ``.msg`` text (encoding ``ros2msg``,
from :mod:`tp_common.ros2.messages`), messages are little-endian CDR (``cdr``), and every
channel carries the ``offered_qos_profiles`` rosbag2 replays with (and the type's RIHS01
hash, as Jazzy's rosbag2 records it). Topics (frames from ``[ros2]``; docs/recording.md):

===========================  ===================================  ==========================
topic                        type                                 what
===========================  ===================================  ==========================
``/ground_truth/pose``       geometry_msgs/msg/PoseStamped         the truth (never delayed)
``/pose``                    geometry_msgs/msg/PoseStamped         the delayed pose, received
``/estimate/<name>``         geometry_msgs/msg/PoseWith...Stamped  each estimator, and its P
``/cmd_vel``                 geometry_msgs/msg/TwistStamped        every command sent
``/camera/image_raw``        sensor_msgs/msg/Image (rgb8)          the delayed camera frame
===========================  ===================================  ==========================

Stamps: ``header.stamp`` is the time the message is of (the measurement for a pose or a
frame, the tick an estimate is of, a command's send time); the MCAP ``log_time`` is when the
operator had it (the arrival, for what came over the link), so a viewer on log time replays
what the operator saw and one on header stamps shows what happened.

Decisions made here:

* Rates. The truth and the delayed pose come at the robot's step rate (500 Hz); they are
  kept at the display rate, the first pose of each display period by stamp (a pose older
  than the last one kept, reordered by the link, is skipped). The estimates are written
  with each display frame. Commands (50 Hz) and camera frames (10 Hz) are all kept: each
  command is a decision, and each frame is already at its own rate.
* Cost. The loop's thread only appends to a queue (a few microseconds a wake-up); a writer
  thread builds, encodes and writes the messages, waking every ``DRAIN_PERIOD_S`` and
  handing the GIL back after each message (benchmarks/mcap_record.py). The
  queue is bounded: if the disk stalls so long that it fills, messages are dropped and
  counted rather than the loop blocked or the memory grown.
* Interruptions. The writer closes a chunk and flushes the file every ``flush_period_s``
  (``[operator.record]``), so a run killed outright loses at most that much: its file has
  no summary, and MCAP readers read it to its last whole chunk and say it is truncated
  (:func:`read_messages` does so too). A run that ends, normally or by an exception the
  operator catches, finishes the file with its summary and indexes. Each run has its own
  directory: no earlier run's file is ever touched.
* Failure. A write that fails (a full disk) stops the recording with one error logged;
  the run goes on.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, TypedDict

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from tp_common.ros2 import messages as m
from tp_common.wire import CameraFrame, CmdVel, Pose

log = logging.getLogger("tp-operator")

TRUTH_TOPIC = "/ground_truth/pose"
POSE_TOPIC = "/pose"
ESTIMATE_TOPIC_PREFIX = "/estimate/"
CMD_VEL_TOPIC = "/cmd_vel"
CAMERA_TOPIC = "/camera/image_raw"
#: The file's name in the run directory.
FILE_NAME = "run.mcap"
#: How often the writer thread wakes to write what the loop queued (s).
DRAIN_PERIOD_S = 0.1
#: Queued messages at most (about 30 s of a run's messages at the default rates).
MAX_QUEUED = 8192
#: MCAP chunks close at this size, or at each flush, whichever comes first.
CHUNK_SIZE_BYTES = 1 << 20

#: rosbag2's QoS of a reliable, volatile, keep-last-10 publisher with no deadline,
#: lifespan or lease (the integer form every rosbag2 since Foxy reads). MCAP's ros2
#: profile requires the key; ``ros2 bag play`` offers its topics with it.
OFFERED_QOS_PROFILES = """\
- history: 1
  depth: 10
  reliability: 1
  durability: 2
  deadline:
    sec: 9223372036
    nsec: 854775807
  lifespan:
    sec: 9223372036
    nsec: 854775807
  liveliness: 1
  liveliness_lease_duration:
    sec: 9223372036
    nsec: 854775807
  avoid_ros_namespace_conventions: false"""


@dataclass(frozen=True)
class Frames:
    """The frames the messages are in (``[ros2]``'s)."""

    world: str = "map"
    base: str = "base_link"
    camera: str = "camera_link"


def estimate_topic(name: str) -> str:
    """The topic of estimator ``name``'s pose."""
    return ESTIMATE_TOPIC_PREFIX + name


class McapSummary(TypedDict):
    """What :meth:`McapRecord.close` says of the file (``metrics.json``'s ``"mcap"``)."""

    path: str
    #: Messages written, by topic.
    messages: dict[str, int]
    #: Dropped: the queue was full (the disk stalled); a value no message holds.
    dropped_queue_full: int
    dropped_bad: int
    #: The file was finished with its summary; else why not.
    complete: bool
    error: str


@dataclass
class _Stats:
    written: dict[str, int] = field(default_factory=dict)
    dropped_queue_full: int = 0
    dropped_bad: int = 0
    failed: str = ""


class McapRecord:
    """Writes one run's ``run.mcap`` from a thread of its own.

    Parameters
    ----------
    path : the file to create (it must not exist).
    estimators : the names of the estimators whose poses are recorded.
    frames : the frames of the messages.
    pose_period_s : the truth and the delayed pose are kept once a period (s) by stamp.
    flush_period_s : a chunk is closed and the file flushed this often (s).
    """

    def __init__(
        self,
        path: Path,
        estimators: Sequence[str],
        frames: Frames,
        *,
        pose_period_s: float,
        flush_period_s: float,
    ) -> None:
        self.path = path
        self._frames = frames
        self._pose_period_ns = round(pose_period_s * 1e9)
        self._flush_period_s = flush_period_s
        self._stream: IO[bytes] = path.open("xb")  # never an earlier run's file
        self._writer = Writer(
            self._stream, chunk_size=CHUNK_SIZE_BYTES, compression=CompressionType.LZ4
        )
        self._writer.start(profile="ros2", library="telepresence-delay tp-operator")
        topics = {
            TRUTH_TOPIC: m.POSE_STAMPED,
            POSE_TOPIC: m.POSE_STAMPED,
            **{estimate_topic(n): m.POSE_WITH_COVARIANCE_STAMPED for n in estimators},
            CMD_VEL_TOPIC: m.TWIST_STAMPED,
            CAMERA_TOPIC: m.IMAGE,
        }
        schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        for topic, msgtype in topics.items():
            if msgtype not in schemas:
                schemas[msgtype] = self._writer.register_schema(
                    msgtype, "ros2msg", m.msgdef(msgtype).encode()
                )
            self._channels[topic] = self._writer.register_channel(
                topic,
                "cdr",
                schemas[msgtype],
                {
                    "offered_qos_profiles": OFFERED_QOS_PROFILES,
                    "topic_type_hash": m.type_hash(msgtype),
                },
            )
        self._writer.flush()  # the header, schemas and channels are on disk from the start
        self._stats = _Stats(written=dict.fromkeys(topics, 0))
        self._queue: deque[tuple[Any, ...]] = deque()
        self._last_truth_ns = self._last_pose_ns = -(1 << 62)
        self._stop = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    @classmethod
    def open(
        cls,
        path: Path,
        estimators: Sequence[str],
        frames: Frames,
        *,
        pose_period_s: float,
        flush_period_s: float,
    ) -> McapRecord | None:
        """A recorder, or None (with one error logged) if the file cannot be created: a run
        is not given up for its recording."""
        try:
            return cls(
                path, estimators, frames, pose_period_s=pose_period_s, flush_period_s=flush_period_s
            )
        except OSError as exc:
            log.error("run.mcap: not recorded (%s: %s); the run goes on", type(exc).__name__, exc)
            return None

    # -- what the loop's thread calls: appends, nothing else ---------------------------

    def _put(self, item: tuple[Any, ...]) -> None:
        if self._stats.failed:  # the recording stopped: nothing more is kept
            return
        if len(self._queue) >= MAX_QUEUED:
            self._stats.dropped_queue_full += 1
            return
        self._queue.append(item)

    def truth(self, poses: Sequence[Pose]) -> None:
        """The truth poses received (oldest first): one a pose period is kept, logged at its
        stamp (it does not come over the link: when its batch arrived says nothing)."""
        for p in poses:
            if p.stamp_ns - self._last_truth_ns >= self._pose_period_ns:
                self._last_truth_ns = p.stamp_ns
                self._put((TRUTH_TOPIC, p.stamp_ns, p.stamp_ns, p.x, p.y, p.yaw))

    def pose(self, pose: Pose, arrived_ns: int) -> None:
        """A delayed pose as received at ``arrived_ns``: one a pose period is kept."""
        if pose.stamp_ns - self._last_pose_ns >= self._pose_period_ns:
            self._last_pose_ns = pose.stamp_ns
            self._put((POSE_TOPIC, arrived_ns, pose.stamp_ns, pose.x, pose.y, pose.yaw))

    def estimate(self, name: str, stamp_ns: int, now_ns: int, x: np.ndarray, P: np.ndarray) -> None:
        """Estimator ``name``'s pose ``x`` (3,) and covariance ``P`` (3, 3) for ``stamp_ns``.

        ``x`` and ``P`` are copied (the estimator updates its own in place).
        """
        self._put((estimate_topic(name), now_ns, stamp_ns, *map(float, x[:3]), np.array(P[:3, :3])))

    def command(self, cmd: CmdVel) -> None:
        """A command sent."""
        self._put((CMD_VEL_TOPIC, cmd.stamp_ns, cmd.stamp_ns, cmd.linear, cmd.angular))

    def camera(self, frame: CameraFrame, arrived_ns: int) -> None:
        """A delayed camera frame, taken by the loop at ``arrived_ns``."""
        self._put((CAMERA_TOPIC, arrived_ns, frame.stamp_ns, frame.width, frame.height, frame.data))

    # -- the writer thread --------------------------------------------------------------

    def _encode(self, item: tuple[Any, ...]) -> bytes:
        topic, _log_ns, stamp_ns, *rest = item
        f = self._frames
        if topic in (TRUTH_TOPIC, POSE_TOPIC):
            x, y, yaw = rest
            return m.encode(m.pose_stamped(stamp_ns, f.world, x, y, yaw), m.POSE_STAMPED)
        if topic == CMD_VEL_TOPIC:
            v, w = rest
            return m.encode(m.twist_stamped(stamp_ns, f.base, v, w), m.TWIST_STAMPED)
        if topic == CAMERA_TOPIC:
            width, height, data = rest
            rgb = np.frombuffer(data, dtype=np.uint8).reshape(height, width, 3)
            return m.encode(m.image(stamp_ns, f.camera, rgb), m.IMAGE)
        x, y, yaw, P = rest
        msg = m.pose_with_covariance_stamped(stamp_ns, f.world, x, y, yaw, P)
        return m.encode(msg, m.POSE_WITH_COVARIANCE_STAMPED)

    def _drain(self) -> None:
        queue, writer, stats = self._queue, self._writer, self._stats
        while queue and not stats.failed:
            item = queue.popleft()
            topic, log_ns, stamp_ns = item[0], item[1], item[2]
            try:
                data = self._encode(item)
            except ValueError as exc:  # a value no message can hold (a stamp past 2038)
                stats.dropped_bad += 1
                log.warning("run.mcap: a %s message not written: %s", topic, exc)
                continue
            seq = stats.written[topic]
            writer.add_message(self._channels[topic], log_ns, data, stamp_ns, seq)
            stats.written[topic] = seq + 1
            # Hand the GIL back after each message: the loop's thread would otherwise wait
            # up to the interpreter's switch interval (5 ms) while a batch is written.
            time.sleep(0)

    def _run(self) -> None:
        next_flush = time.monotonic() + self._flush_period_s
        while True:
            stopping = self._stop.wait(DRAIN_PERIOD_S)
            try:
                self._drain()
                if stopping:
                    self._writer.finish()
                    self._stream.close()
                    return
                if time.monotonic() >= next_flush:
                    next_flush = time.monotonic() + self._flush_period_s
                    self._writer.flush()
            except OSError as exc:  # a full disk
                self._fail(exc)
                return

    def _fail(self, exc: Exception) -> None:
        self._stats.failed = f"{type(exc).__name__}: {exc}"
        log.error("run.mcap: recording stopped (%s); the run goes on", self._stats.failed)
        try:
            self._stream.close()
        except OSError:
            pass

    def close(self, timeout_s: float = 30.0) -> McapSummary:
        """Write what is queued, finish the file (summary, indexes), and say what was written.

        Idempotent; ``metrics.json`` keeps the summary under ``"mcap"``.
        """
        if not self._closed:
            self._closed = True
            self._stop.set()
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                self._stats.failed = f"the writer did not finish within {timeout_s:.0f} s"
                log.error("run.mcap: %s; the file may be truncated", self._stats.failed)
        stats = self._stats
        return {
            "path": str(self.path),
            "messages": dict(stats.written),
            "dropped_queue_full": stats.dropped_queue_full,
            "dropped_bad": stats.dropped_bad,
            "complete": not stats.failed,
            "error": stats.failed,
        }


@dataclass(frozen=True)
class ReadResult:
    """What :func:`read_messages` found in a ``run.mcap``."""

    #: ``(topic, log_time_ns, decoded message)`` in file order.
    messages: list[tuple[str, int, object]]
    #: The file has its summary (a finished run) rather than ending at a chunk.
    complete: bool
    #: Why the file ends early, if it does.
    truncated_reason: str = ""


def read_messages(path: Path) -> ReadResult:
    """Every message of a ``run.mcap``, decoded; a truncated file is read to its last
    whole chunk and said to be truncated.

    It walks the file from its start, chunk by chunk (CRCs checked), with no need of the
    summary a killed run never wrote.
    """
    out: list[tuple[str, int, object]] = []
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    complete, reason = False, ""
    with path.open("rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    ch = channels[record.channel_id]
                    msgtype = schemas[ch.schema_id].name
                    out.append((ch.topic, record.log_time, m.decode(record.data, msgtype)))
                elif isinstance(record, Footer):
                    complete = True
        except (McapError, EOFError, ValueError, KeyError, struct.error) as exc:
            # Where a killed run's file ends: inside a chunk or a record (EndOfFile, a
            # short read), or on a chunk whose CRC does not match what was written.
            detail = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            reason = f"truncated ({detail}): read to its last whole chunk, no summary or footer"
    if not complete and not reason:
        reason = "truncated: the file ends without its footer"
    return ReadResult(out, complete and not reason, reason)
