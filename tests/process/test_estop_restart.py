"""The e-stop survives a restart of the robot's process (remote_site/state.py):
latch it, SIGKILL tp-remote, start it again, and it is still latched with the
operator still sending; no CLEAR from before the restart releases it; a CLEAR
sent after it (``tp-estop clear``) does. A robot that did not end cleanly starts
latched too; one that ended cleanly and unlatched drives at once."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zenoh
from conftest import start, wait_until, write_config, zenoh_client

from tp_common.wire import CmdVel, EStop, decode_pose, encode_cmd_vel, encode_estop

ROOT = "tp/robot1"
#: The speed the operator asks for throughout (m/s).
SPEED_MPS = 0.2


def _config(tmp_path: Path, endpoint: str) -> Path:
    return write_config(
        tmp_path / "run.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
[remote]
camera_rate_hz = 0.0
state_dir = "{tmp_path / "robot-state"}"
[channel.uplink.delay]
model = "constant"
mean_s = 0.05
[channel.downlink.delay]
model = "constant"
mean_s = 0.0
""",
    )


class Robot:
    """The robot as the test sees it: its true x, its stats, and every truth
    sample's x with the latch the newest stats reported when it came."""

    def __init__(self, session: zenoh.Session) -> None:
        self._lock = threading.Lock()
        self.x = float("nan")
        self.truths = 0
        self.stats: dict[str, object] = {}
        self._subs = [
            session.declare_subscriber(f"{ROOT}/truth", self._on_truth),
            session.declare_subscriber(f"{ROOT}/remote/out/stats", self._on_stats),
        ]

    def _on_truth(self, s: zenoh.Sample) -> None:
        with self._lock:
            self.x = decode_pose(s.payload.to_bytes()).x
            self.truths += 1

    def _on_stats(self, s: zenoh.Sample) -> None:
        with self._lock:
            self.stats = msgpack.unpackb(s.payload.to_bytes())

    def stats_after(self, stamp_ns: int, timeout_s: float = 10.0) -> dict[str, object]:
        """The first stats stamped after ``stamp_ns`` (they go out once a second)."""
        wait_until(lambda: int(self.stats.get("stamp_ns", -1)) > stamp_ns, timeout_s, "robot stats")
        return dict(self.stats)

    def wait_truth(self, timeout_s: float = 60.0) -> None:
        """Wait for truth from a (re)started robot."""
        n = self.truths
        wait_until(lambda: self.truths > n + 10, timeout_s, "the robot's truth")


class Driver(threading.Thread):
    """The operator keeps sending 0.2 m/s at 50 Hz, fresh sender id, fresh stamps,
    through the whole test: a robot that obeys moves."""

    def __init__(self, session: zenoh.Session) -> None:
        super().__init__(daemon=True)
        self._pub = session.declare_publisher(f"{ROOT}/operator/out/cmd_vel")
        self.halt = threading.Event()

    def run(self) -> None:
        seq = 0
        while not self.halt.wait(0.02):
            cmd = CmdVel(seq, time.time_ns(), SPEED_MPS, 0.0, "operator-restart-test")
            self._pub.put(encode_cmd_vel(cmd))
            seq += 1


def _moved(robot: Robot, seconds: float) -> float:
    """How far the robot went in ``seconds`` of the driver's commands (m)."""
    x0 = robot.x
    time.sleep(seconds)  # the measured interval itself, not a synchronisation
    return abs(robot.x - x0)


def _estop(cfg: Path, action: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "operator_site.estop", action, "--config", str(cfg), "--wait", "15"],
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.fixture
def run(tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]):
    cfg = _config(tmp_path, endpoint)
    procs.append(start("channel", "--config", str(cfg)))
    session = zenoh_client(endpoint)
    robot = Robot(session)
    driver = Driver(session)
    driver.start()
    try:
        yield cfg, robot, procs
    finally:
        driver.halt.set()
        session.close()


def _start_robot(cfg: Path, robot: Robot, procs: list[subprocess.Popen[str]]) -> None:
    procs.append(start("remote_site", "--config", str(cfg)))
    try:
        robot.wait_truth()
    except AssertionError:
        p = procs[-1]
        p.kill()
        raise AssertionError(f"rc {p.wait()}: {_peek_stderr(p)[-3000:]}") from None


def test_a_latched_robot_killed_and_restarted_stays_latched_until_a_new_clear(run) -> None:
    cfg, robot, procs = run
    _start_robot(cfg, robot, procs)
    assert _moved(robot, 1.0) > 0.05  # the link obeys

    done = _estop(cfg, "engage")
    assert done.returncode == 0, done.stderr
    assert "LATCHED" in done.stdout
    wait_until(lambda: _moved(robot, 0.3) < 0.001, 10, "the robot to stop")

    # A CLEAR sent now, before the restart, by a sender with a seq far ahead: the
    # robot's memory of seqs dies with its process, this message must not count.
    session = zenoh_client(str(_endpoint(cfg)))
    try:
        early_clear = encode_estop(EStop(10**6, time.time_ns(), False, "operator-restart-test"))
        procs[-1].send_signal(signal.SIGKILL)
        procs[-1].wait(timeout=10)
        procs.append(start("remote_site", "--config", str(cfg)))
        restarted = procs[-1]
        wait_until(lambda: "LATCHED" in _peek_stderr(restarted), 60, "the restart's warning")
        robot.wait_truth()
        # Replayed after the restart, within the robot's 1 s freshness window.
        session.put(f"{ROOT}/operator/out/estop", early_clear)
        restarted_ns = time.time_ns()
        moved = _moved(robot, 3.0)
    finally:
        session.close()
    assert moved < 0.001, f"the restarted robot drove {moved * 1000:.1f} mm while latched"
    stats = robot.stats_after(restarted_ns)
    assert stats["estop_latched"] is True
    assert stats["bad_messages"] >= 1  # the early CLEAR, refused and counted

    done = _estop(cfg, "clear")
    assert done.returncode == 0, done.stderr
    wait_until(lambda: _moved(robot, 0.3) > 0.02, 10, "the robot to drive after the clear")


def test_a_robot_killed_unlatched_starts_latched_one_stopped_cleanly_does_not(run) -> None:
    cfg, robot, procs = run
    _start_robot(cfg, robot, procs)
    assert _moved(robot, 1.0) > 0.05
    procs[-1].send_signal(signal.SIGKILL)  # a crash: the end is never written
    procs[-1].wait(timeout=10)
    _start_robot(cfg, robot, procs)
    assert _moved(robot, 2.0) < 0.001, "a robot that crashed must start latched"
    assert robot.stats_after(time.time_ns())["estop_latched"] is True

    assert _estop(cfg, "clear").returncode == 0
    wait_until(lambda: _moved(robot, 0.3) > 0.02, 10, "the robot to drive after the clear")
    procs[-1].send_signal(signal.SIGINT)  # a clean stop, unlatched
    assert procs[-1].wait(timeout=30) == 0
    _start_robot(cfg, robot, procs)
    assert _moved(robot, 1.0) > 0.05, "a robot that ended cleanly and unlatched drives"


def test_two_robots_on_one_state_folder_the_second_exits_2_naming_the_key(run) -> None:
    cfg, robot, procs = run
    _start_robot(cfg, robot, procs)
    second = subprocess.run(
        [sys.executable, "-m", "remote_site", "--config", str(cfg)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert second.returncode == 2
    lines = second.stderr.strip().splitlines()
    assert len(lines) == 1 and "remote.state_dir" in lines[0] and "in use" in lines[0], lines


def _endpoint(cfg: Path) -> str:
    for line in cfg.read_text().splitlines():
        if line.startswith("endpoint"):
            return line.split('"')[1]
    raise AssertionError("no endpoint in the config")


_seen_stderr: dict[int, str] = {}


def _peek_stderr(p: subprocess.Popen[str]) -> str:
    """What ``p`` wrote on stderr so far (read without blocking)."""
    import os
    import select

    assert p.stderr is not None
    fd = p.stderr.fileno()
    buf = _seen_stderr.get(p.pid, "")
    while select.select([fd], [], [], 0)[0]:
        chunk = os.read(fd, 65536)
        if not chunk:
            break
        buf += chunk.decode(errors="replace")
    _seen_stderr[p.pid] = buf
    return buf
