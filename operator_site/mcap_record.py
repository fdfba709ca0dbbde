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
* Cost. The loop's thread only appends to a queue (a few microseconds a wake-up). The
  messages are built, encoded and written in a child process (:class:`McapRecord`), not
  in a thread of the operator: a writer thread holds the GIL the loop's wake-ups wait for
  (with one, the operator's command period p99 was higher in each of six runs of
  benchmarks/operator.py --mcap than in the run without it, by 1.3 to 9 ms). A sender
  thread hands the child each 0.1 s's messages as one pickled batch. The queue is
  bounded: if the writer stalls so long that it fills, messages are dropped and counted
  rather than the loop blocked or the memory grown.
* Interruptions. The writer closes a chunk and flushes the file every ``flush_period_s``
  (``[operator.record]``). A run that ends (normally, by a signal, or by an exception the
  operator catches) finishes the file with its summary and indexes; so does an operator
  killed outright, as the writer sees its socket close and finishes what it was sent.
  Only if the writer dies too (a power loss, the process group killed) does the file end
  at its last flushed chunk with no summary: MCAP readers read it to that chunk and say
  it is truncated (:func:`read_messages` does too). Each run has its own directory: no
  earlier run's file is ever touched.
* Failure. A write that fails (a full disk) or a writer that dies stops the recording
  with one error logged; the run goes on.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, TypedDict

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from tp_common.children import die_with_parent, end_after_parent
from tp_common.cpu import unpin_child
from tp_common.ros2 import messages as m
from tp_common.wire import CameraFrame, CmdVel, Pose

if TYPE_CHECKING:
    from operator_site.foxglove_feed import FoxgloveFeed

log = logging.getLogger("tp-operator")

TRUTH_TOPIC = "/ground_truth/pose"
POSE_TOPIC = "/pose"
ESTIMATE_TOPIC_PREFIX = "/estimate/"
CMD_VEL_TOPIC = "/cmd_vel"
CAMERA_TOPIC = "/camera/image_raw"
#: The file's name in the run directory.
FILE_NAME = "run.mcap"
#: How often the sender thread hands what the loop queued to the writer (s).
DRAIN_PERIOD_S = 0.1
#: How long the writer process may take to start, and to end once told (s).
CHILD_START_TIMEOUT_S = 30.0
CHILD_STOP_TIMEOUT_S = 10.0
#: How long the writer may take to finish the file once the operator has ended (s).
WRITER_GRACE_S = 30.0
#: The writer process's nice value: below the operator's loop.
WRITER_NICE = 10
#: Queued messages at most (about 30 s of a run's messages at the default rates).
MAX_QUEUED = 8192
#: MCAP chunks close at this size, or at each flush, whichever comes first.
CHUNK_SIZE_BYTES = 1 << 20

#: rosbag2's QoS of a reliable, volatile, keep-last-10 publisher with no deadline,
#: lifespan or lease. MCAP's ros2 profile requires the key; ``ros2 bag play`` offers its
#: topics with it. The integer form: rosbag2's MCAP storage gives a bare file (no
#: metadata.yaml) metadata version 2, and decodes versions up to 8 as integers (its
#: rosbag2_storage/qos.cpp; the names "reliable", "volatile" are for version 9 on).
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
    #: Dropped: the queue was full (the writer stalled); a value no message holds.
    dropped_queue_full: int
    dropped_bad: int
    #: The file was finished with its summary; else why not.
    complete: bool
    error: str


#: A message to write: (topic, log_time_ns, stamp_ns, *the message's values).
Item = tuple[Any, ...]


class RecordQueue:
    """The loop's side: what to keep (the rates above), queued for the writer; bounded.

    Only appends: no message is built here. Not thread-safe beyond what a deque is: one
    thread calls the adders, another :meth:`take`.
    """

    def __init__(self, pose_period_s: float) -> None:
        self._pose_period_ns = round(pose_period_s * 1e9)
        self._items: deque[Item] = deque()
        self._last_truth_ns = self._last_pose_ns = -(1 << 62)
        #: Messages dropped because the queue was full.
        self.dropped = 0
        #: Nothing more is kept (the writer is gone).
        self.stopped = False

    def _put(self, item: Item) -> None:
        if self.stopped:
            return
        if len(self._items) >= MAX_QUEUED:
            self.dropped += 1
            return
        self._items.append(item)

    def take(self) -> list[Item]:
        """Everything queued so far, oldest first."""
        items, pop = [], self._items.popleft
        while self._items:
            items.append(pop())
        return items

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


def topic_types(estimators: Sequence[str]) -> dict[str, str]:
    """Each topic of a run with ``estimators`` and its ROS 2 message type."""
    return {
        TRUTH_TOPIC: m.POSE_STAMPED,
        POSE_TOPIC: m.POSE_STAMPED,
        **{estimate_topic(n): m.POSE_WITH_COVARIANCE_STAMPED for n in estimators},
        CMD_VEL_TOPIC: m.TWIST_STAMPED,
        CAMERA_TOPIC: m.IMAGE,
    }


def channel_metadata(msgtype: str) -> dict[str, str]:
    """A channel's metadata as Jazzy's rosbag2 records it: the QoS its topic is
    replayed with, and the type's RIHS01 hash."""
    return {"offered_qos_profiles": OFFERED_QOS_PROFILES, "topic_type_hash": m.type_hash(msgtype)}


def encode_item(item: Item, frames: Frames) -> bytes:
    """A queued item as the CDR of its ROS 2 message (one place for the file and the
    live feed). Raises ValueError or KeyError if no message can hold it."""
    topic, _log_ns, stamp_ns, *rest = item
    f = frames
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
    if not topic.startswith(ESTIMATE_TOPIC_PREFIX):
        raise KeyError(topic)
    x, y, yaw, P = rest
    msg = m.pose_with_covariance_stamped(stamp_ns, f.world, x, y, yaw, P)
    return m.encode(msg, m.POSE_WITH_COVARIANCE_STAMPED)


class McapFile:
    """Writes queued items to a new MCAP file as ROS 2 messages (one thread; no I/O but the
    file's).

    Parameters
    ----------
    path : the file to create (it must not exist: never an earlier run's).
    estimators : the estimators whose poses are recorded (a topic each).
    frames : the frames of the messages.
    """

    def __init__(self, path: Path, estimators: Sequence[str], frames: Frames) -> None:
        self.path = path
        self._frames = frames
        self._stream: IO[bytes] = path.open("xb")
        self._writer = Writer(
            self._stream, chunk_size=CHUNK_SIZE_BYTES, compression=CompressionType.LZ4
        )
        self._writer.start(profile="ros2", library="telepresence-delay tp-operator")
        topics = topic_types(estimators)
        schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        for topic, msgtype in topics.items():
            if msgtype not in schemas:
                schemas[msgtype] = self._writer.register_schema(
                    msgtype, "ros2msg", m.msgdef(msgtype).encode()
                )
            self._channels[topic] = self._writer.register_channel(
                topic, "cdr", schemas[msgtype], channel_metadata(msgtype)
            )
        # rosbag2 reads the distribution from this record (mcap_storage.cpp); the types'
        # definitions and hashes are Jazzy's.
        self._writer.add_metadata("rosbag2", {"ROS_DISTRO": "jazzy"})
        self._writer.flush()  # the header, schemas and channels are on disk from the start
        #: Messages written, by topic; dropped because no message can hold them.
        self.written = dict.fromkeys(topics, 0)
        self.dropped_bad = 0

    def write(self, items: Sequence[Item]) -> None:
        """Write ``items`` (a message each); one no message can hold is dropped and counted.

        Raises OSError when the file cannot be written.
        """
        for item in items:
            data = self.encode(item)
            if data is not None:
                self.add(item[0], item[1], item[2], data)

    def encode(self, item: Item) -> bytes | None:
        """``item`` as its message's CDR; None (counted) if no message can hold it."""
        try:
            return encode_item(item, self._frames)
        except (ValueError, KeyError) as exc:  # a stamp past 2038; an unknown topic
            self.dropped_bad += 1
            log.warning("run.mcap: a %s message not written: %s", item[0], exc)
            return None

    def add(self, topic: str, log_ns: int, stamp_ns: int, data: bytes) -> None:
        """Write one encoded message. Raises OSError when the file cannot be written."""
        seq = self.written[topic]
        self._writer.add_message(self._channels[topic], log_ns, data, stamp_ns, seq)
        self.written[topic] = seq + 1

    def flush(self) -> None:
        """Close the chunk and put what is written on disk (a killed run keeps it)."""
        self._writer.flush()

    def finish(self) -> None:
        """Write the summary and indexes and close the file."""
        self._writer.finish()
        self._stream.close()

    def abandon(self) -> None:
        """Close the file as it is (after a failed write)."""
        try:
            self._stream.close()
        except OSError:
            pass


class McapRecord:
    """Writes one run's ``run.mcap`` from a child process, fed by a thread of the operator.

    The loop's thread calls :meth:`truth`, :meth:`pose`, :meth:`estimate`, :meth:`command`
    and :meth:`camera` (appends to a :class:`RecordQueue`). A sender thread hands what was
    queued to the child every ``DRAIN_PERIOD_S`` as one pickled batch (C work: the GIL is
    the loop's again at once; a stalled child blocks the sender, not the loop). The child,
    at a lower priority, builds, encodes and writes the messages (:class:`McapFile`), and
    finishes the file when told to or when the operator is gone (its end of the socket
    closed): even a killed operator's file gets its summary.

    Use :meth:`open`, which waits for the child to have created the file.
    """

    def __init__(
        self,
        path: Path | None,
        conn: Connection,
        proc: subprocess.Popen[bytes],
        pose_period_s: float,
    ) -> None:
        self.path = path
        self._conn = conn
        self._proc = proc
        self._queue = RecordQueue(pose_period_s)
        q = self._queue
        # What the loop calls: the queue's own methods, with no call in between.
        self.truth, self.pose, self.estimate = q.truth, q.pose, q.estimate
        self.command, self.camera = q.command, q.camera
        self._failed = ""
        self._summary: McapSummary | None = None
        #: The live feed's port (0 if none), why it is not served, what it sent by topic.
        self.feed_port = 0
        self.feed_error = ""
        self.feed_sent: dict[str, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._send, name="mcap-sender", daemon=True)
        self._thread.start()

    @property
    def writer_pid(self) -> int:
        """The writer process's id (its CPU is the recording's)."""
        return self._proc.pid

    @classmethod
    def open(
        cls,
        path: Path | None,
        estimators: Sequence[str],
        frames: Frames,
        *,
        pose_period_s: float,
        flush_period_s: float,
        timeout_s: float = CHILD_START_TIMEOUT_S,
        feed: tuple[str, int] | None = None,
    ) -> McapRecord | None:
        """Start the writer and wait for it to have created ``path``; None (with one error
        logged) if it could not: a run is not given up for its recording.

        ``feed``: also serve the messages live on Foxglove's WebSocket protocol at this
        (host, port) (:mod:`operator_site.foxglove_feed`); ``path`` None: the feed
        alone, no file."""
        # A fresh interpreter over a private socket pair, as the renderer: nothing of the
        # operator's threads and sessions is inherited.
        mine, theirs = socket.socketpair()
        proc = subprocess.Popen(
            [sys.executable, "-m", __name__, str(theirs.fileno())],
            pass_fds=(theirs.fileno(),),
            stdin=subprocess.DEVNULL,
            preexec_fn=die_with_parent(),
        )
        theirs.close()
        conn = Connection(mine.detach())
        error = ""
        try:
            conn.send((str(path or ""), list(estimators), frames, flush_period_s, feed))
            if not conn.poll(timeout_s):
                error = f"the writer did not start within {timeout_s:.0f} s"
            else:
                reply = conn.recv()
                error = "" if reply[0] == "ready" else str(reply[1])
        except (OSError, EOFError) as exc:
            error = f"the writer process ended ({type(exc).__name__})"
        if error:
            log.error("run.mcap: not recorded (%s); the run goes on", error)
            conn.close()
            _end(proc)
            return None
        record = cls(path, conn, proc, pose_period_s)
        record.feed_port, record.feed_error = reply[1], reply[2]
        if record.feed_error:
            log.error("foxglove feed: not served (%s); the run goes on", record.feed_error)
        return record

    def _send(self) -> None:
        queue, conn = self._queue, self._conn
        while True:
            stopping = self._stop.wait(DRAIN_PERIOD_S)
            batch = queue.take()
            try:
                if batch:
                    conn.send(batch)
                if stopping:
                    conn.send(None)
                    return
            except OSError as exc:  # the child is gone
                self._failed = f"the writer process ended ({type(exc).__name__}: {exc})"
                log.error("run.mcap: recording stopped (%s); the run goes on", self._failed)
                queue.stopped = True
                return

    def close(self, timeout_s: float = 30.0) -> McapSummary:
        """Write what is queued, finish the file (summary, indexes), and say what was written.

        Idempotent; ``metrics.json`` keeps the summary under ``"mcap"``.
        """
        if self._summary is not None:
            return self._summary
        self._stop.set()
        self._thread.join(timeout_s)
        written: dict[str, int] = {}
        dropped_bad, error = 0, self._failed
        try:
            if not error and self._conn.poll(timeout_s):
                _, written, dropped_bad, error, self.feed_sent = self._conn.recv()
            elif not error:
                error = f"the writer did not finish within {timeout_s:.0f} s"
        except (OSError, EOFError) as exc:
            error = error or f"the writer process ended ({type(exc).__name__})"
        self._conn.close()
        _end(self._proc)
        if error:
            log.error("run.mcap: %s; the file may be truncated", error)
        self._summary = {
            "path": str(self.path),
            "messages": written,
            "dropped_queue_full": self._queue.dropped,
            "dropped_bad": dropped_bad,
            "complete": not error,
            "error": error,
        }
        return self._summary


def _end(proc: subprocess.Popen[bytes]) -> None:
    """Wait for the writer process to end; kill it if it does not."""
    try:
        proc.wait(CHILD_STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def serve(conn: Connection) -> None:
    """The writer process: create the file, write each batch received, flush every flush
    period, and finish the file at ``None`` (answering what was written) or when the
    operator's end of ``conn`` closes."""
    # The operator decides when the writer stops (a Ctrl-C or a SIGTERM reaches the
    # whole process group): it finishes the file at the end of its input, whatever
    # ended it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # Nor does the SIGTERM the operator's end sends it (tp_common/children.py):
    # the end of its input does. Should finishing the file hang, this ends it
    # WRITER_GRACE_S after the operator.
    end_after_parent(WRITER_GRACE_S)
    # Below the operator when the two compete for a core. Not SCHED_IDLE, as the
    # renderer: a starved writer would drop the run's messages, not just frames.
    os.nice(WRITER_NICE)
    # Not held to the CPU a pinned operator keeps to: it takes whichever is free.
    unpin_child()
    try:
        path, estimators, frames, flush_period_s, feed_at = conn.recv()
    except EOFError:
        return
    try:
        f = McapFile(Path(path), estimators, frames) if path else _NoFile(frames)
    except OSError as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    feed, feed_error = _open_feed(feed_at, estimators)
    conn.send(("ready", feed.port if feed is not None else 0, feed_error))
    error = ""
    next_flush = time.monotonic() + flush_period_s
    while True:
        try:
            ready = conn.poll(max(0.0, next_flush - time.monotonic()))
            batch = conn.recv() if ready else []
        except (EOFError, OSError):  # the operator is gone: finish what it sent
            batch = None
        try:
            if batch is None:
                if not error:
                    f.finish()
                break
            if not error or feed is not None:
                _write(f, feed, batch, error)
                if not error and time.monotonic() >= next_flush:
                    next_flush = time.monotonic() + flush_period_s
                    f.flush()
        except OSError as exc:  # a full disk: keep reading (the sender never blocks)
            error = f"{type(exc).__name__}: {exc}"
            log.error("run.mcap: recording stopped (%s); the run goes on", error)
            f.abandon()
    if feed is not None:
        feed.close()
    try:
        conn.send(("done", f.written, f.dropped_bad, error, feed.sent if feed else {}))
    except OSError:
        pass


class _NoFile(McapFile):
    """The writer with no file (the live feed alone): it encodes, and keeps nothing."""

    def __init__(self, frames: Frames) -> None:  # no file to open
        self._frames = frames
        self.written: dict[str, int] = {}
        self.dropped_bad = 0

    def add(self, topic: str, log_ns: int, stamp_ns: int, data: bytes) -> None:
        pass

    def flush(self) -> None:
        pass

    def finish(self) -> None:
        pass

    def abandon(self) -> None:
        pass


def _open_feed(
    feed_at: tuple[str, int] | None, estimators: Sequence[str]
) -> tuple[FoxgloveFeed | None, str]:
    """The live feed at ``feed_at`` (host, port), or None and why not."""
    if feed_at is None:
        return None, ""
    from operator_site.foxglove_feed import FoxgloveFeed  # its Rust server only when asked

    topics = topic_types(estimators)
    try:
        feed = FoxgloveFeed(*feed_at, topics, {t: channel_metadata(mt) for t, mt in topics.items()})
    except Exception as exc:  # the SDK's errors: a port taken, an address not ours
        return None, f"{type(exc).__name__}: {exc}"
    return feed, ""


def _write(f: McapFile, feed: FoxgloveFeed | None, batch: Sequence[Item], error: str) -> None:
    """Encode each item of ``batch`` once; write it to the file (unless it failed
    with ``error``) and send it to the feed."""
    for item in batch:
        data = f.encode(item)
        if data is None:
            continue
        if not error:
            f.add(item[0], item[1], item[2], data)
        if feed is not None:
            feed.add(item[0], item[1], data)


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


if __name__ == "__main__":
    serve(Connection(int(sys.argv[1])))
