"""run.mcap's two halves (operator_site/mcap_record.py) in one process, with no socket or
child: what the loop's queue keeps at which rate, the file's values and stamps read back,
a file cut short read to its last chunk, and the file as rosbag2 (through rosbags'
reader) sees it. tests/process/test_mcap_process.py runs the writer process in a real run."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader

from operator_site import mcap_record
from operator_site.mcap_record import (
    CAMERA_TOPIC,
    CMD_VEL_TOPIC,
    POSE_TOPIC,
    TRUTH_TOPIC,
    Frames,
    McapFile,
    RecordQueue,
    estimate_topic,
    read_messages,
)
from tp_common.ros2 import messages as m
from tp_common.wire import CameraFrame, CmdVel, Pose

T0_NS = 1_765_800_000_000_000_000
STEP_NS = 2_000_000  # 500 Hz
FRAMES = Frames("map", "base_link", "camera_link")


class _Record:
    """The queue and the file, joined in one thread as the writer process joins them."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.queue = RecordQueue(1 / 30)
        self.file = McapFile(path, ["measured", "asekf"], FRAMES)

    def write(self) -> None:
        self.file.write(self.queue.take())

    def close(self) -> McapFile:
        self.write()
        self.file.finish()
        return self.file


def _record(path: Path) -> _Record:
    return _Record(path)


def _by_topic(path: Path) -> dict[str, list[tuple[int, object]]]:
    out: dict[str, list[tuple[int, object]]] = {}
    res = read_messages(path)
    assert res.complete, res.truncated_reason
    for topic, log_ns, msg in res.messages:
        out.setdefault(topic, []).append((log_ns, msg))
    return out


def test_rates_values_and_stamps_read_back(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    rec = _record(path)
    rgb = np.random.default_rng(1).integers(0, 256, (12, 16, 3), dtype=np.uint8)
    cov = np.array([[1e-4, 2e-5, 0.0], [2e-5, 3e-4, 1e-6], [0.0, 1e-6, 5e-5]])
    for k in range(500):  # one second at the robot's 500 Hz
        t = T0_NS + k * STEP_NS
        rec.queue.truth([Pose(k, t, k, 0.001 * k, 0.5, 0.2)])
        rec.queue.pose(Pose(k, t, k, 0.001 * k, 0.5, 0.2), t + 100_000_000)  # 0.1 s late
        if k % 17 == 0:  # a display frame
            rec.queue.estimate("asekf", t, t + 50_000, np.array([0.001 * k, 0.5, 0.2]), cov)
        if k % 10 == 0:
            rec.queue.command(CmdVel(k // 10, t, 0.3, -0.5, "op"))
        if k % 50 == 0:
            rec.queue.camera(CameraFrame(k, t, k, 16, 12, rgb.tobytes()), t + 120_000_000)
    f = rec.close()
    assert rec.queue.dropped == 0 and f.dropped_bad == 0
    topics = _by_topic(path)
    counts = {t: len(v) for t, v in topics.items()}
    assert counts == {t: n for t, n in f.written.items() if n}
    # 500 Hz kept at the display's 30 Hz, the first pose of each period by stamp.
    assert counts[TRUTH_TOPIC] == counts[POSE_TOPIC] == 30
    assert counts[estimate_topic("asekf")] == 30 and counts[CMD_VEL_TOPIC] == 50
    assert counts[CAMERA_TOPIC] == 10 and estimate_topic("measured") not in counts

    truth = [msg for _, msg in topics[TRUTH_TOPIC]]
    stamps = [m.pose_from_msg(p, m.POSE_STAMPED)[0] for p in truth]
    gaps = np.diff(stamps)
    assert gaps.min() >= 1e9 / 30 and gaps.max() <= 1e9 / 30 + STEP_NS
    for log_ns, msg in topics[POSE_TOPIC]:
        t, x, y, yaw, c = m.pose_from_msg(msg, m.POSE_STAMPED)
        assert log_ns - t == 100_000_000  # log time: arrival; header: the measurement
        assert x == pytest.approx((t - T0_NS) / STEP_NS * 0.001) and y == 0.5
        assert yaw == pytest.approx(0.2) and c is None
        assert msg.header.frame_id == "map"  # type: ignore[attr-defined]
    log_ns, est = topics[estimate_topic("asekf")][0]
    t, x, y, yaw, c = m.pose_from_msg(est, m.POSE_WITH_COVARIANCE_STAMPED)
    assert (t, log_ns) == (T0_NS, T0_NS + 50_000) and (x, y) == (0.0, 0.5)
    assert c is not None
    np.testing.assert_allclose(c, cov)
    cmd = topics[CMD_VEL_TOPIC][3][1]
    assert m.twist_from_msg(cmd, m.TWIST_STAMPED) == (0.3, -0.5)
    assert cmd.header.frame_id == "base_link"  # type: ignore[attr-defined]
    assert m.stamp_ns(cmd.header.stamp) == T0_NS + 30 * STEP_NS  # type: ignore[attr-defined]
    log_ns, img = topics[CAMERA_TOPIC][1]
    np.testing.assert_array_equal(m.image_from_msg(img), rgb)
    assert img.header.frame_id == "camera_link"  # type: ignore[attr-defined]
    assert log_ns - m.stamp_ns(img.header.stamp) == 120_000_000  # type: ignore[attr-defined]


def test_a_reordered_older_pose_is_not_kept(tmp_path: Path) -> None:
    rec = _record(tmp_path / "run.mcap")
    for k in (0, 20, 5, 17, 40):  # steps of 2 ms; 5 and 17 arrive after 20 (reordered)
        t = T0_NS + k * STEP_NS
        rec.queue.pose(Pose(k, t, k, float(k), 0.0, 0.0), t)
    rec.close()
    kept = [m.pose_from_msg(msg, m.POSE_STAMPED)[1] for _, msg in _by_topic(rec.path)[POSE_TOPIC]]
    # 20 is 40 ms after 0: kept; 5 and 17 are older than 20: skipped; 40 is 40 ms after 20.
    assert kept == [0.0, 20.0, 40.0]


def test_the_file_is_rosbag2s(tmp_path: Path) -> None:
    """What rosbag2's MCAP storage requires (the ros2 profile, ros2msg schemas, cdr, the
    offered QoS) as rosbags' rosbag2 reader checks it, on the bare file."""
    rec = _record(tmp_path / "run.mcap")
    for k in range(100):
        t = T0_NS + k * STEP_NS
        rec.queue.truth([Pose(k, t, k, 1.0, 2.0, 0.0)])
        rec.queue.command(CmdVel(k, t, 0.1, 0.0, "op"))
    rec.close()
    with Reader(rec.path) as bag:
        found = {c.topic: (c.msgtype, c.msgcount) for c in bag.connections}
        assert found[TRUTH_TOPIC] == (m.POSE_STAMPED, 6)
        assert found[CMD_VEL_TOPIC] == (m.TWIST_STAMPED, 100)
        assert found[estimate_topic("asekf")] == (m.POSE_WITH_COVARIANCE_STAMPED, 0)
        assert found[CAMERA_TOPIC] == (m.IMAGE, 0)
        for c in bag.connections:
            (qos,) = c.ext.offered_qos_profiles  # type: ignore[union-attr]
            assert qos.depth == 10 and qos.reliability.name == "RELIABLE"
            assert qos.durability.name == "VOLATILE" and qos.history.name == "KEEP_LAST"
        cmd_conn = [c for c in bag.connections if c.topic == CMD_VEL_TOPIC]
        _, ts, raw = next(bag.messages(connections=cmd_conn))
        twist = m.twist_from_msg(m.decode(raw, m.TWIST_STAMPED), m.TWIST_STAMPED)
        assert ts == T0_NS and twist == (0.1, 0.0)


def test_what_rosbag2s_mcap_storage_reads(tmp_path: Path) -> None:
    """rosbag2_storage_mcap's get_metadata: the statistics (message counts), each channel's
    schema name as the type, ``offered_qos_profiles`` decoded at metadata version 2 (a bare
    file), so as integers, the ``topic_type_hash``, and the ``rosbag2`` record's distro."""
    from mcap.reader import make_reader
    from ruamel.yaml import YAML

    rec = _record(tmp_path / "run.mcap")
    rec.queue.command(CmdVel(0, T0_NS, 0.1, 0.0, "op"))
    rec.close()
    with rec.path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 1
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            assert channel.metadata["topic_type_hash"] == m.type_hash(schema.name)
            (qos,) = YAML(typ="safe").load(channel.metadata["offered_qos_profiles"])
            assert all(isinstance(qos[k], int) for k in ("reliability", "durability", "liveliness"))
        (meta,) = list(reader.iter_metadata())
        assert meta.name == "rosbag2" and meta.metadata == {"ROS_DISTRO": "jazzy"}


def test_foxglove_s_python_decoder_reads_every_message_from_the_schema_text(tmp_path: Path) -> None:
    """mcap-ros2-support (the Python ROS 2 decoder of Foxglove's foxglove/mcap repository)
    knows no types of its own: it parses each schema's ros2msg text, the format Foxglove
    reads, and must find what rosbags wrote."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    rec = _record(tmp_path / "run.mcap")
    rgb = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    rec.queue.truth([Pose(0, T0_NS, 0, 1.5, -2.5, 0.25)])
    rec.queue.pose(Pose(0, T0_NS, 0, 1.5, -2.5, 0.25), T0_NS + 1)
    rec.queue.estimate("asekf", T0_NS, T0_NS, np.array([1.0, 2.0, 0.5]), np.diag([1.0, 2.0, 3.0]))
    rec.queue.command(CmdVel(0, T0_NS, 0.3, -0.4, "op"))
    rec.queue.camera(CameraFrame(0, T0_NS, 0, 5, 4, rgb.tobytes()), T0_NS)
    rec.close()
    with rec.path.open("rb") as f:
        decoded = {
            channel.topic: msg
            for _, channel, _, msg in make_reader(
                f, decoder_factories=[DecoderFactory()]
            ).iter_decoded_messages()
        }
    assert set(decoded) == {TRUTH_TOPIC, POSE_TOPIC, estimate_topic("asekf"), CMD_VEL_TOPIC,
                            CAMERA_TOPIC}  # fmt: skip
    truth = decoded[TRUTH_TOPIC]
    assert (truth.header.stamp.sec, truth.header.stamp.nanosec) == divmod(T0_NS, 10**9)
    assert (truth.pose.position.x, truth.pose.position.y) == (1.5, -2.5)
    assert truth.pose.orientation.z == pytest.approx(math.sin(0.125))
    est = decoded[estimate_topic("asekf")]
    assert est.header.frame_id == "map" and list(est.pose.covariance)[35] == 3.0
    assert list(est.pose.covariance)[7] == 2.0 and est.pose.pose.position.x == 1.0
    cmd = decoded[CMD_VEL_TOPIC]
    assert (cmd.twist.linear.x, cmd.twist.angular.z) == (0.3, -0.4)
    assert cmd.header.frame_id == "base_link"
    img = decoded[CAMERA_TOPIC]
    assert (img.height, img.width, img.encoding, img.step) == (4, 5, "rgb8", 15)
    assert bytes(img.data) == rgb.tobytes()


def test_a_file_cut_short_is_read_to_its_last_flushed_chunk(tmp_path: Path) -> None:
    """The bytes on disk while the file is being written, as a writer killed with its
    operator (a power loss) leaves them: no summary, every flushed chunk readable."""
    rec = _record(tmp_path / "run.mcap")
    for k in range(300):
        rec.queue.command(CmdVel(k, T0_NS + k * STEP_NS, 0.1 * (k % 3), 0.0, "op"))
    rec.write()
    rec.file.flush()
    for k in range(300, 310):  # written after the last flush: in no closed chunk yet
        rec.queue.command(CmdVel(k, T0_NS + k * STEP_NS, 0.0, 0.0, "op"))
    rec.write()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(rec.path.read_bytes())
    rec.close()
    res = read_messages(cut)
    assert not res.complete and res.truncated_reason.startswith("truncated")
    assert len(res.messages) == 300
    speeds = [m.twist_from_msg(msg, m.TWIST_STAMPED)[0] for _, _, msg in res.messages]
    assert speeds[:3] == [0.0, 0.1, 0.2]
    assert read_messages(rec.path).complete and len(read_messages(rec.path).messages) == 310
    # Cut inside a chunk: the chunks before it are read, the file said truncated.
    data = rec.path.read_bytes()
    half = tmp_path / "half.mcap"
    half.write_bytes(data[: len(data) // 2])
    res = read_messages(half)
    assert not res.complete and res.truncated_reason.startswith("truncated")
    assert all(topic == CMD_VEL_TOPIC for topic, _, _ in res.messages)


def test_an_earlier_file_is_never_overwritten(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    path.write_bytes(b"an earlier run")
    with pytest.raises(FileExistsError):
        McapFile(path, ["asekf"], FRAMES)
    assert path.read_bytes() == b"an earlier run"


def test_a_full_queue_drops_and_counts(monkeypatch: pytest.MonkeyPatch) -> None:
    """A writer that stalls never blocks the loop or grows the memory: past the bound the
    messages are dropped and counted."""
    monkeypatch.setattr(mcap_record, "MAX_QUEUED", 10)
    queue = RecordQueue(1 / 30)
    for k in range(1000):
        queue.command(CmdVel(k, T0_NS + k, 0.0, 0.0, "op"))
    assert len(queue.take()) == 10 and queue.dropped == 990
    queue.command(CmdVel(0, T0_NS, 0.0, 0.0, "op"))  # room again once taken
    assert len(queue.take()) == 1 and queue.take() == []
    queue.stopped = True  # the writer is gone: nothing more is kept
    queue.command(CmdVel(0, T0_NS, 0.0, 0.0, "op"))
    assert queue.take() == []


def test_a_message_no_ros_time_can_hold_is_dropped_not_fatal(tmp_path: Path) -> None:
    rec = _record(tmp_path / "run.mcap")
    rec.queue.command(CmdVel(0, 2**31 * 1_000_000_000, 0.0, 0.0, "op"))  # no int32 seconds
    rec.queue.command(CmdVel(1, T0_NS, 0.2, 0.0, "op"))
    f = rec.close()
    assert f.dropped_bad == 1 and f.written[CMD_VEL_TOPIC] == 1
    (only,) = _by_topic(rec.path)[CMD_VEL_TOPIC]
    assert m.twist_from_msg(only[1], m.TWIST_STAMPED) == (0.2, 0.0)


def test_loop_thread_cost_is_an_append() -> None:
    """What the operator's loop pays a call (generous bound: a busy shared machine)."""
    queue = RecordQueue(1 / 30)
    n = 2000
    t0 = time.perf_counter()
    for k in range(n):
        queue.pose(Pose(k, T0_NS + k * STEP_NS, k, 0.0, 0.0, 0.0), T0_NS)
    per_call_us = (time.perf_counter() - t0) / n * 1e6
    assert per_call_us < 50.0 and math.isfinite(per_call_us)
    # 4 s of poses at 500 Hz: one kept every 17 steps (34 ms, the first at least 1/30 s
    # after the last one kept).
    assert len(queue.take()) == -(-n // 17)
