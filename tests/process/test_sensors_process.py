"""The sensors from real processes: the camera worker publishes over Zenoh, and
``tp-remote`` publishes odometry, camera frames and collisions (or no camera)."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import start, write_config
from test_sensors import DT_S, _request

from remote_site.camera import CameraWorker
from remote_site.sim import RobotSim
from tp_common.config import RunConfig, parse_config
from tp_common.session import free_port
from tp_common.wire import (
    CameraFrame,
    decode_camera,
    decode_collision,
    decode_odom,
)


def _listening(endpoint: str) -> zenoh.Session:
    """A session in the channel's place: listening on the run's endpoint."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", f'["{endpoint}"]')
    return zenoh.open(conf)


def test_camera_worker_publishes_frames_over_zenoh(cfg: RunConfig, endpoint: str) -> None:
    run = parse_config({"zenoh": {"endpoint": endpoint}})
    frames: list[CameraFrame] = []
    got = threading.Event()

    def on_frame(sample: zenoh.Sample) -> None:
        frames.append(decode_camera(sample.payload.to_bytes()))
        got.set()

    with _listening(endpoint) as session, RobotSim(cfg.robot, DT_S, room=cfg.remote.room) as sim:
        session.declare_subscriber("tp/robot1/remote/out/camera", on_frame)
        worker = CameraWorker(run)
        try:
            assert worker.wait_started(30.0)
            assert worker.request(_request(sim, step=7))
            assert not worker.request(_request(sim, step=8))  # busy: skipped, not queued
            assert got.wait(10.0)
            deadline = time.monotonic() + 5.0
            while worker.poll() is None and time.monotonic() < deadline:
                time.sleep(0.01)
            assert worker.ready
        finally:
            worker.close()
    assert (worker.frames, worker.skipped) == (1, 1)
    (frame,) = frames
    assert (frame.step, frame.width, frame.height) == (7, 160, 120)
    assert len(frame.data) == 160 * 120 * 3


class Probe:
    """Collects what the robot publishes, by topic."""

    def __init__(self, session: zenoh.Session) -> None:
        self.payloads: dict[str, list[bytes]] = {}
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber("tp/robot1/remote/out/*", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        topic = str(sample.key_expr).rsplit("/", 1)[1]
        with self._lock:
            self.payloads.setdefault(topic, []).append(sample.payload.to_bytes())

    def count(self, topic: str) -> int:
        with self._lock:
            return len(self.payloads.get(topic, []))


def test_remote_process_publishes_its_sensors(tmp_path: Path, endpoint: str, procs: list) -> None:
    cfg = write_config(tmp_path / "run.toml", f'[zenoh]\nendpoint = "{endpoint}"\n')
    with _listening(endpoint) as session:
        probe = Probe(session)
        remote = start("remote_site", "--config", str(cfg))
        procs.append(remote)
        deadline = time.monotonic() + 30.0
        while probe.count("stats") < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        remote.send_signal(signal.SIGINT)
        out, err = remote.communicate(timeout=20)
    assert remote.returncode == 0, err
    assert probe.count("stats") >= 2, err
    odoms = [decode_odom(b) for b in probe.payloads["odom"]]
    frames = [decode_camera(b) for b in probe.payloads["camera"]]
    stats = msgpack.unpackb(probe.payloads["stats"][-1])
    # About a second of running: odometry every 10 steps (the default 50 Hz),
    # a camera frame every 50.
    assert len(odoms) > 30 and len(frames) >= 5
    assert 3 < len(odoms) / len(frames) < 8
    assert all(np.diff([o.seq for o in odoms]) > 0)
    assert (frames[0].width, frames[0].height) == (160, 120)
    assert np.frombuffer(frames[-1].data, np.uint8).std() > 20
    assert stats["collisions"] == 0 and stats["odom_sent"] > 0
    assert set(stats["section_us"]) >= {"physics", "pose", "odom", "world", "camera"}
    assert "period error p50" in out and "collisions 0" in out and "camera" in out


def test_a_fixed_listen_port_keeps_the_camera(tmp_path: Path, endpoint: str, procs: list) -> None:
    """``--listen`` on a fixed port is the robot's own: the camera's child process
    joins without listening there (it would fail with "address already in use")."""
    cfg = write_config(tmp_path / "run.toml", f'[zenoh]\nendpoint = "{endpoint}"\n')
    listen = f"tcp/127.0.0.1:{free_port()}"
    with _listening(endpoint) as session:
        probe = Probe(session)
        remote = start("remote_site", "--config", str(cfg), "--listen", listen)
        procs.append(remote)
        deadline = time.monotonic() + 30.0
        while probe.count("camera") < 3 and time.monotonic() < deadline and remote.poll() is None:
            time.sleep(0.05)
        remote.send_signal(signal.SIGINT)
        _, err = remote.communicate(timeout=20)
    assert remote.returncode == 0, err
    assert probe.count("camera") >= 3, err
    assert probe.count("pose") > 0
    assert "address already in use" not in err.lower()
    assert "renderer process ended" not in err


def test_remote_without_a_camera(tmp_path: Path, endpoint: str, procs: list) -> None:
    cfg = write_config(
        tmp_path / "run.toml",
        f'[zenoh]\nendpoint = "{endpoint}"\n[remote]\ncamera_rate_hz = 0.0\nodom_rate_hz = 50.0\n',
    )
    with _listening(endpoint) as session:
        probe = Probe(session)
        remote = start("remote_site", "--config", str(cfg))
        procs.append(remote)
        deadline = time.monotonic() + 30.0
        while probe.count("stats") < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        remote.send_signal(signal.SIGINT)
        out, err = remote.communicate(timeout=20)
    assert remote.returncode == 0, err
    assert probe.count("camera") == 0
    assert probe.count("pose") > 300
    assert probe.count("odom") / probe.count("pose") == pytest.approx(0.1, abs=0.02)
    assert "camera off" in out


def test_remote_process_reports_a_collision(tmp_path: Path, endpoint: str, procs: list) -> None:
    cfg = write_config(
        tmp_path / "run.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
[remote]
camera_rate_hz = 0.0
[remote.room]
people = []
[[remote.room.boxes]]
name = "test crate"
center_m = [0.9, 0.0]
size_m = [0.3, 0.8, 0.5]
yaw_rad = 0.0
color_rgb = [0.5, 0.5, 0.5]
""",
    )
    with _listening(endpoint) as session:
        probe = Probe(session)
        remote = start("remote_site", "--config", str(cfg))
        procs.append(remote)
        deadline = time.monotonic() + 30.0
        while probe.count("pose") == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        # Drive at it for 3 s: the base's front reaches the crate after about 1.5 s.
        for seq in range(60):
            cmd = {"ver": 1, "seq": seq, "stamp_ns": time.time_ns(), "linear": 0.3, "angular": 0}
            session.put("tp/robot1/remote/in/cmd_vel", msgpack.packb(cmd))
            time.sleep(0.05)
        remote.send_signal(signal.SIGINT)
        out, err = remote.communicate(timeout=20)
    assert remote.returncode == 0, err
    hits = [decode_collision(b) for b in probe.payloads.get("collisions", [])]
    assert [(c.count, c.obstacle) for c in hits] == [(1, "test crate")]
    assert "collisions 1" in out and "test crate" in out
