"""The e-stop holds through a real reordering, jittery channel (tp-channel and
tp-remote as real processes): a CLEAR overtaken by its own ENGAGE, a replayed
old CLEAR and a CLEAR older than another sender's ENGAGE all leave the robot
latched, and a genuine CLEAR still releases it."""

from __future__ import annotations

import subprocess
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zenoh
from conftest import start, write_config, zenoh_client

from tp_common.wire import CmdVel, EStop, decode_pose, encode_cmd_vel, encode_estop

ROOT = "tp/robot1"
#: CLEAR-then-ENGAGE pairs sent; each is overtaken with probability about 0.45.
TRIALS = 12
#: Time for an ENGAGE to land and the robot to come to rest: the uplink (about
#: 0.1 s), the driver's ramp and the wheels' lag (the default plant's three
#: time constants: 0.45 s).
STOP_S = 0.8


def _config(tmp_path: Path, endpoint: str) -> Path:
    return write_config(
        tmp_path / "run.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
[remote]
camera_rate_hz = 0.0
[channel.uplink]
reorder = true
[channel.uplink.delay]
model = "gamma"
mean_s = 0.1
std_s = 0.02
[channel.downlink.delay]
model = "constant"
mean_s = 0.0
""",
    )


class Robot:
    """What the test sees of the robot: its true x and its published stats."""

    def __init__(self, session: zenoh.Session) -> None:
        self._lock = threading.Lock()
        self.x = float("nan")
        self.stats: dict[str, object] = {}
        self._subs = [
            session.declare_subscriber(f"{ROOT}/truth", self._on_truth),
            session.declare_subscriber(f"{ROOT}/remote/out/stats", self._on_stats),
        ]

    def _on_truth(self, s: zenoh.Sample) -> None:
        with self._lock:
            self.x = decode_pose(s.payload.to_bytes()).x

    def _on_stats(self, s: zenoh.Sample) -> None:
        with self._lock:
            self.stats = msgpack.unpackb(s.payload.to_bytes())

    def fresh_stats(self, after_s: float = 1.2) -> dict[str, object]:
        """Stats published after now (they go out once a second)."""
        with self._lock:
            old = self.stats.get("seq")
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            time.sleep(0.05)
            with self._lock:
                if self.stats.get("seq") != old:
                    return dict(self.stats)
        raise AssertionError("no stats from the robot")


class Operator:
    """Commands and e-stops as the operator site sends them, with its sender id."""

    def __init__(self, session: zenoh.Session, sender: str) -> None:
        self.sender = sender
        self._cmd = session.declare_publisher(f"{ROOT}/operator/out/cmd_vel")
        self._estop = session.declare_publisher(f"{ROOT}/operator/out/estop")
        self._cmd_seq = 0
        self._estop_seq = 0
        self.sent: list[bytes] = []

    def estop(self, engage: bool) -> bytes:
        msg = encode_estop(EStop(self._estop_seq, time.time_ns(), engage, self.sender))
        self._estop_seq += 1
        self._estop.put(msg)
        self.sent.append(msg)
        return msg

    def drive(self, seconds: float, linear: float = 0.2) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self._cmd.put(
                encode_cmd_vel(CmdVel(self._cmd_seq, time.time_ns(), linear, 0.0, self.sender))
            )
            self._cmd_seq += 1
            time.sleep(0.004)


def _moved_while_driving(robot: Robot, op: Operator, seconds: float = 0.5) -> float:
    x0 = robot.x
    op.drive(seconds)
    time.sleep(0.15)  # the last commands land (uplink about 0.1 s)
    return abs(robot.x - x0)


@pytest.fixture
def loop(tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]):
    cfg = str(_config(tmp_path, endpoint))
    procs.append(start("channel", "--config", cfg))
    procs.append(start("remote_site", "--config", cfg))
    session = zenoh_client(endpoint)
    robot = Robot(session)
    deadline = time.monotonic() + 30
    while robot.x != robot.x and time.monotonic() < deadline:  # NaN until the first truth
        time.sleep(0.05)
    assert robot.x == robot.x, "the robot never came up"
    try:
        yield session, robot
    finally:
        session.close()


def test_clear_then_engage_through_a_reordering_link_always_ends_latched(loop) -> None:
    session, robot = loop
    op = Operator(session, "operator-test")
    # The link obeys: a command moves the robot, an ENGAGE stops it, a CLEAR releases it.
    assert _moved_while_driving(robot, op) > 0.02
    op.estop(True)
    time.sleep(STOP_S)
    assert _moved_while_driving(robot, op) < 0.002
    op.estop(False)
    time.sleep(0.3)
    assert _moved_while_driving(robot, op) > 0.02
    op.estop(True)
    time.sleep(STOP_S)

    moved = []
    for _ in range(TRIALS):
        op.estop(False)
        time.sleep(0.002)
        op.estop(True)
        time.sleep(0.25)  # both have landed, in whichever order the link chose
        moved.append(_moved_while_driving(robot, op, 0.3))
    assert max(moved) < 0.002, moved
    stats = robot.fresh_stats()
    assert stats["estop_latched"] is True
    # The link did reorder: some CLEARs arrived after their ENGAGE and were refused.
    assert stats["bad_messages"] > 0


def test_a_replayed_clear_and_a_clear_older_than_another_engage_release_nothing(loop) -> None:
    session, robot = loop
    op = Operator(session, "operator-test")
    monitor = Operator(session, "safety-monitor")
    op.estop(True)
    time.sleep(STOP_S)
    old_clear = op.estop(False)
    time.sleep(0.3)
    assert _moved_while_driving(robot, op) > 0.02  # released

    op.estop(True)
    time.sleep(STOP_S)
    raw = session.declare_publisher(f"{ROOT}/operator/out/estop")
    for _ in range(3):  # the captured CLEAR, replayed byte for byte
        raw.put(old_clear)
        time.sleep(0.05)
    time.sleep(0.3)
    assert _moved_while_driving(robot, op) < 0.002

    # Another sender latches too; the operator's CLEAR, stamped before that ENGAGE
    # but delivered after it, is newer than its own ENGAGE only: still latched.
    stale = encode_estop(EStop(op._estop_seq, time.time_ns(), False, op.sender))
    op._estop_seq += 1
    time.sleep(0.01)
    monitor.estop(True)
    time.sleep(STOP_S)
    raw.put(stale)
    time.sleep(0.3)
    assert _moved_while_driving(robot, op) < 0.002
    assert robot.fresh_stats()["estop_latched"] is True

    # A genuine CLEAR newer than both releases it; motion resumes on new commands.
    op.estop(False)
    time.sleep(0.3)
    assert _moved_while_driving(robot, op) > 0.02
