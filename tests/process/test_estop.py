"""The e-stop holds through a real reordering, jittery channel (tp-channel and
tp-remote as real processes): a CLEAR overtaken by its own ENGAGE, a replayed
old CLEAR and a CLEAR older than another sender's ENGAGE all leave the robot
latched, and a genuine CLEAR still releases it."""

from __future__ import annotations

import subprocess
import threading
import time
from collections import deque
from pathlib import Path

import msgpack
import pytest
import zenoh
from conftest import start, wait_until, write_config, zenoh_client

from tp_common.wire import CmdVel, EStop, decode_pose, encode_cmd_vel, encode_estop

ROOT = "tp/robot1"
#: CLEAR-then-ENGAGE pairs sent; each is overtaken with probability about 0.45.
TRIALS = 12
#: Deadline for a message to cross the uplink (mean 0.1 s) on a loaded machine (s).
LAND_S = 10.0
#: Deadline for the robot to come to rest after an ENGAGE has landed: the
#: driver's ramp and the wheels' lag (the default plant's three time constants,
#: 0.45 s), on a loaded machine (s).
REST_S = 10.0
#: At rest: the true x moved less than REST_M over the last REST_WINDOW_S.
REST_M = 1e-4
REST_WINDOW_S = 0.2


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
    """What the test sees of the robot: its true x, its published stats, and
    what the channel delivered to it (the messages as the robot received them)."""

    def __init__(self, session: zenoh.Session) -> None:
        self._lock = threading.Lock()
        self.x = float("nan")
        self._xs: deque[tuple[float, float]] = deque(maxlen=2000)  # (monotonic s, x m)
        self.stats: dict[str, object] = {}
        self._delivered: list[bytes] = []
        self._subs = [
            session.declare_subscriber(f"{ROOT}/truth", self._on_truth),
            session.declare_subscriber(f"{ROOT}/remote/out/stats", self._on_stats),
            session.declare_subscriber(f"{ROOT}/remote/in/estop", self._on_delivered),
            session.declare_subscriber(f"{ROOT}/remote/in/cmd_vel", self._on_delivered),
        ]

    def _on_truth(self, s: zenoh.Sample) -> None:
        x = decode_pose(s.payload.to_bytes()).x
        with self._lock:
            self.x = x
            self._xs.append((time.monotonic(), x))

    def _on_stats(self, s: zenoh.Sample) -> None:
        with self._lock:
            self.stats = msgpack.unpackb(s.payload.to_bytes())

    def _on_delivered(self, s: zenoh.Sample) -> None:
        with self._lock:
            self._delivered.append(s.payload.to_bytes())

    def delivered(self, msg: bytes) -> int:
        """How many times the channel has delivered ``msg`` to the robot."""
        with self._lock:
            return self._delivered.count(msg)

    def wait_landed(self, *msgs: bytes, times: int = 1) -> None:
        """Wait until the channel has delivered each of ``msgs`` (``times`` times)."""
        wait_until(
            lambda: all(self.delivered(m) >= times for m in msgs),
            LAND_S,
            f"{len(msgs)} message(s) delivered to the robot",
        )

    def at_rest(self) -> bool:
        """The true x has moved less than :data:`REST_M` over the last
        :data:`REST_WINDOW_S` (and truth has been coming for that long)."""
        with self._lock:
            if not self._xs:
                return False
            now = time.monotonic()
            recent = [x for t, x in self._xs if t >= now - REST_WINDOW_S]
            covered = self._xs[0][0] <= now - REST_WINDOW_S
        return covered and len(recent) > 1 and max(recent) - min(recent) < REST_M

    def wait_at_rest(self) -> None:
        wait_until(self.at_rest, REST_S, "the robot to come to rest")

    def fresh_stats(self) -> dict[str, object]:
        """Stats published after now (they go out once a second)."""
        with self._lock:
            old = self.stats.get("seq")

        def fresh() -> bool:
            with self._lock:
                return self.stats.get("seq") != old

        wait_until(fresh, 10.0, "fresh stats from the robot")
        with self._lock:
            return dict(self.stats)


class Operator:
    """Commands and e-stops as the operator site sends them, with its sender id."""

    def __init__(self, session: zenoh.Session, sender: str) -> None:
        self.sender = sender
        self._cmd = session.declare_publisher(f"{ROOT}/operator/out/cmd_vel")
        self._estop = session.declare_publisher(f"{ROOT}/operator/out/estop")
        self._cmd_seq = 0
        self._estop_seq = 0
        self.sent: list[bytes] = []
        self.last_cmd = b""

    def estop(self, engage: bool) -> bytes:
        msg = encode_estop(EStop(self._estop_seq, time.time_ns(), engage, self.sender))
        self._estop_seq += 1
        self._estop.put(msg)
        self.sent.append(msg)
        return msg

    def drive(self, seconds: float, linear: float = 0.2) -> None:
        """Send commands at 250 Hz for ``seconds`` (the measured interval)."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.last_cmd = encode_cmd_vel(
                CmdVel(self._cmd_seq, time.time_ns(), linear, 0.0, self.sender)
            )
            self._cmd.put(self.last_cmd)
            self._cmd_seq += 1
            time.sleep(0.004)


def _moved_while_driving(robot: Robot, op: Operator, seconds: float = 0.5) -> float:
    """How far the robot went while ``op`` drove for ``seconds``, measured when
    the last command has reached the robot."""
    x0 = robot.x
    op.drive(seconds)
    robot.wait_landed(op.last_cmd)
    return abs(robot.x - x0)


def _engage(robot: Robot, op: Operator) -> None:
    """ENGAGE, and wait until it has landed and the robot has come to rest."""
    robot.wait_landed(op.estop(True))
    robot.wait_at_rest()


@pytest.fixture
def loop(tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]):
    cfg = str(_config(tmp_path, endpoint))
    procs.append(start("channel", "--config", cfg))
    procs.append(start("remote_site", "--config", cfg))
    session = zenoh_client(endpoint)
    robot = Robot(session)
    wait_until(lambda: robot.x == robot.x, 30, "the robot's first truth")  # NaN until then
    try:
        yield session, robot
    finally:
        session.close()


def test_clear_then_engage_through_a_reordering_link_always_ends_latched(loop) -> None:
    session, robot = loop
    op = Operator(session, "operator-test")
    # The link obeys: a command moves the robot, an ENGAGE stops it, a CLEAR releases it.
    assert _moved_while_driving(robot, op) > 0.02
    _engage(robot, op)
    assert _moved_while_driving(robot, op) < 0.002
    robot.wait_landed(op.estop(False))
    assert _moved_while_driving(robot, op) > 0.02
    _engage(robot, op)

    moved = []
    for _ in range(TRIALS):
        clear = op.estop(False)
        time.sleep(0.002)  # sent 2 ms apart: the link's jitter may swap them
        engage = op.estop(True)
        robot.wait_landed(clear, engage)  # in whichever order the link chose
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
    _engage(robot, op)
    old_clear = op.estop(False)
    robot.wait_landed(old_clear)
    assert _moved_while_driving(robot, op) > 0.02  # released

    _engage(robot, op)
    raw = session.declare_publisher(f"{ROOT}/operator/out/estop")
    for _ in range(3):  # the captured CLEAR, replayed byte for byte, 50 ms apart
        raw.put(old_clear)
        time.sleep(0.05)
    robot.wait_landed(old_clear, times=1 + 3)
    assert _moved_while_driving(robot, op) < 0.002

    # Another sender latches too; the operator's CLEAR, stamped before that ENGAGE
    # but delivered after it, is newer than its own ENGAGE only: still latched.
    stale_ns = time.time_ns()
    stale = encode_estop(EStop(op._estop_seq, stale_ns, False, op.sender))
    op._estop_seq += 1
    wait_until(lambda: time.time_ns() > stale_ns, 1.0, "the wall clock to pass the CLEAR")
    robot.wait_landed(monitor.estop(True))
    raw.put(stale)
    robot.wait_landed(stale)
    assert _moved_while_driving(robot, op) < 0.002
    assert robot.fresh_stats()["estop_latched"] is True

    # A genuine CLEAR newer than both releases it; motion resumes on new commands.
    robot.wait_landed(op.estop(False))
    assert _moved_while_driving(robot, op) > 0.02
