"""The operator site: command sources, round-trip compensation, the predictive
display and its recording, and the fault behaviours, with the real processes."""

from __future__ import annotations

import json
import math
import os
import pty
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from conftest import start, write_config, zenoh_client

from estimator import motion
from operator_site.roundtrip import MEDIAN_EVERY, MIN_ECHOES, CommandTimeline
from operator_site.sources import KeyboardSource, WaypointSource, read_waypoints
from tp_common.config import ConfigError, load_config
from tp_common.model.delays import ConstantDelay
from tp_common.model.drive import DriveLimiter
from tp_common.wire import Pose, decode_cmd_vel, decode_pose

DT = 0.002


# -- round-trip compensation ---------------------------------------------------------


def _robot_applies(sent: np.ndarray, delay_ticks: int, robot: object) -> np.ndarray:
    """What the robot's driver does with commands arriving ``delay_ticks`` late."""
    limiter = DriveLimiter(robot)  # type: ignore[arg-type]
    out = np.zeros_like(sent)
    for t in range(len(sent)):
        target = sent[t - delay_ticks] if t >= delay_ticks else (0.0, 0.0)
        out[t] = limiter.step(*target, DT)
    return out


def test_timeline_predicts_what_the_robot_applies_and_where_a_command_lands() -> None:
    cfg = load_config(None)
    d = 50
    # A step in speed faster than the robot may accelerate, then a turn.
    sent = np.zeros((1500, 2))
    sent[100:700, 0] = 0.4
    sent[700:1200, 1] = 0.5
    applied = _robot_applies(sent, d, cfg.robot)
    truth = np.zeros((len(sent) + 1, 3))
    for t, u in enumerate(applied):
        truth[t + 1] = motion.step(truth[t], u, DT)
    tl = CommandTimeline(cfg.robot, DT, ConstantDelay(d * DT))
    worst = 0.0
    for t, u in enumerate(sent):
        tl.sent(t, t, 0, (float(u[0]), float(u[1])))
        np.testing.assert_allclose(tl.applied(t), applied[t], atol=1e-12)
        if t + d < len(sent):
            # The command sent in t first acts in tick t + d, from truth[t + d].
            landing = tl.landing(truth[t + 1])
            worst = max(worst, float(np.hypot(*(landing[:2] - truth[t + d, :2]))))
    assert worst < 1e-9


def test_timeline_learns_the_uplink_delay_from_cmd_seq_echoes() -> None:
    cfg = load_config(None)
    tl = CommandTimeline(cfg.robot, DT, ConstantDelay(0.0))
    assert tl.delay_ticks == 0
    t_ns = 1_000_000_000
    for seq in range(MIN_ECHOES + MEDIAN_EVERY):
        tl.sent(seq, seq, t_ns + seq * 2_000_000, (0.1, 0.0))
    for seq in range(MIN_ECHOES + MEDIAN_EVERY):
        # Applied 80 ms after it was sent; a second pose with the same cmd_seq is no echo.
        assert tl.echo(seq, t_ns + seq * 2_000_000 + 80_000_000) == pytest.approx(0.08)
        assert tl.echo(seq, t_ns + seq * 2_000_000 + 82_000_000) is None
    assert tl.echo(10_000, t_ns) is None  # never sent: no echo
    assert tl.delay_ticks == 40


# -- command sources -----------------------------------------------------------------


def test_waypoint_source_reaches_every_waypoint_closed_loop() -> None:
    cfg = load_config(None)
    pts = np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    src = WaypointSource(pts, 0.3, 0.5, 0.05, 2.0, 1.0)
    limiter = DriveLimiter(cfg.robot)
    x = np.zeros(3)
    closest = [math.inf] * len(pts)
    for _ in range(round(60 / DT)):
        if src.done:
            break
        u = limiter.step(*src.next(x), DT)
        x = motion.step(x, np.array(u), DT)
        for i, p in enumerate(pts):
            closest[i] = min(closest[i], float(np.hypot(*(x[:2] - p))))
    assert src.done
    assert max(closest) <= 0.05
    assert src.next(x) == (0.0, 0.0)


def test_waypoint_file_errors_name_row_and_column(tmp_path: Path) -> None:
    good = tmp_path / "good.csv"
    good.write_text("x,y\n1.0,0.0\n1.0,1.0\n")
    np.testing.assert_allclose(read_waypoints(good), [[1.0, 0.0], [1.0, 1.0]])
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y\n1.0,0.0\n1.0,abc\n")
    with pytest.raises(ConfigError, match="row 3, column y"):
        read_waypoints(bad)
    nocol = tmp_path / "nocol.csv"
    nocol.write_text("x,z\n1,2\n")
    with pytest.raises(ConfigError, match="no column 'y'"):
        read_waypoints(nocol)
    with pytest.raises(ConfigError, match=r"operator\.waypoints\.file"):
        read_waypoints(tmp_path / "missing.csv")


def test_keyboard_source_keys_of_teleop_twist_keyboard() -> None:
    master, slave = pty.openpty()
    term = os.fdopen(slave, "r")
    try:
        kb = KeyboardSource(0.2, 0.4, 0.5, 0.5, terminal=term)  # type: ignore[arg-type]

        def after(keys: bytes) -> tuple[float, float]:
            n = kb.keys + len(keys)
            os.write(master, keys)
            deadline = time.monotonic() + 5
            while kb.keys < n and time.monotonic() < deadline:
                time.sleep(0.01)
            return kb.next(np.zeros(3))

        assert kb.next(np.zeros(3)) == (0.0, 0.0)
        assert after(b"i") == pytest.approx((0.2, 0.0))
        assert after(b"j") == pytest.approx((0.0, 0.4))
        assert after(b"o") == pytest.approx((0.2, -0.4))
        assert after(b"k") == (0.0, 0.0)
        assert after(b"qi") == pytest.approx((0.22, 0.0))
        assert after(b",") == pytest.approx((-0.22, 0.0))
        assert after(b" ") == (0.0, 0.0)  # any other key stops
        for _ in range(20):
            after(b"q")
        assert after(b"u") == pytest.approx((0.5, 0.5))  # never beyond the robot's limits
        kb.close()
    finally:
        term.close()
        os.close(master)


# -- live runs -----------------------------------------------------------------------

#: Every entity of the blueprint a raster run logs.
DISPLAY_ENTITIES = [
    "/world/room/walls",
    "/world/room/furniture",
    "/world/people",
    "/world/headings",
    "/world/covariance",
    *(f"/world/robots/{n}" for n in ("truth", "measured", "ekf", "asekf", "landing")),
    *(f"/world/paths/{n}" for n in ("truth", "measured", "ekf", "asekf", "landing")),
    "/camera/delayed",
    "/camera/predicted",
    *(f"/errors/{n}" for n in ("measured", "ekf", "asekf")),
    "/delays/uplink",
    "/delays/downlink",
    "/delays/feedback_age",
    "/loss/downlink",
    "/nis/asekf",
    "/status",
    "/legend",
]


def _config(tmp_path: Path, endpoint: str, legs: int = 2, leg_m: float = 0.8) -> Path:
    return write_config(
        tmp_path / "run.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
[channel.uplink.delay]
model = "constant"
mean_s = 0.1
[channel.downlink.delay]
model = "constant"
mean_s = 0.1
[operator]
out_dir = "{tmp_path / "runs"}"
settle_s = 0.5
[operator.raster]
legs = {legs}
leg_m = {leg_m}
step_m = 0.4
""",
    )


def _entities(rrd: Path) -> set[str]:
    from rerun.chunk import RrdReader

    reader = RrdReader(rrd)
    assert reader.blueprints(), "no default blueprint"
    return {chunk.entity_path for chunk in reader.stream()}


def _metrics(tmp_path: Path) -> dict:
    run_dir = next((tmp_path / "runs").iterdir())
    return json.loads((run_dir / "metrics.json").read_text())


def test_predictive_display_round_trip_0_1_s_each_way(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    """The issue's live criteria: with 0.1 s each way, the view from the AS-EKF
    pose is at least 2x closer to the true view than the delayed one, and the
    command landing pose is within 2 cm (RMSE) of where the robot is when the
    command is applied; every entity of the blueprint is in the recording."""
    cfg = str(_config(tmp_path, endpoint))
    procs.append(start("channel", "--config", cfg))
    procs.append(start("remote_site", "--config", cfg))
    operator = start("operator_site", "--config", cfg)
    procs.append(operator)
    out, err = operator.communicate(timeout=120)
    assert operator.returncode == 0, err
    m = _metrics(tmp_path)
    assert m["landing_rmse_mm"] < 20.0, m["landing_rmse_mm"]
    views = m["view_error"]
    assert views["samples"] >= 5
    assert views["delayed_mean_px"] >= 2.0 * views["asekf_mean_px"], views
    # Round-trip compensation is what keeps the AS-EKF good with the uplink delayed.
    assert m["metrics"]["asekf"]["rmse_mm"] < 0.3 * m["metrics"]["ekf"]["rmse_mm"]
    assert 95.0 <= m["delays_ms"]["uplink"]["p50"] <= 110.0
    assert 95.0 <= m["delays_ms"]["downlink"]["p50"] <= 110.0
    assert m["received"]["pose"] > 1000 and m["received"]["camera"] > 10
    for key in ("heading_rmse_deg", "heading_mean_deg", "heading_max_deg", "max_mm"):
        assert key in m["metrics"]["asekf"]
    assert "view error" in out and "landing" in out
    entities = _entities(next((tmp_path / "runs").iterdir()) / "operator.rrd")
    missing = [e for e in DISPLAY_ENTITIES if e not in entities]
    assert not missing, missing


class CommandProbe:
    """Records the operator's commands as it sends them (before the channel)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.cmds: list[tuple[float, float, float]] = []
        self.truth: list[Pose] = []
        self.truth_t: list[float] = []
        self._lock = threading.Lock()
        self._subs = [
            session.declare_subscriber("tp/robot1/operator/out/cmd_vel", self._on_cmd),
            session.declare_subscriber("tp/robot1/truth", self._on_truth),
        ]

    def _on_cmd(self, s: zenoh.Sample) -> None:
        c = decode_cmd_vel(s.payload.to_bytes())
        with self._lock:
            self.cmds.append((time.monotonic(), c.linear, c.angular))

    def _on_truth(self, s: zenoh.Sample) -> None:
        p = decode_pose(s.payload.to_bytes())
        with self._lock:
            self.truth.append(p)
            self.truth_t.append(time.monotonic())

    def truth_since(self, t0: float) -> list[Pose]:
        with self._lock:
            return [p for t, p in zip(self.truth_t, self.truth, strict=True) if t >= t0]

    def commands_between(self, t0: float, t1: float) -> list[tuple[float, float]]:
        with self._lock:
            return [(v, w) for t, v, w in self.cmds if t0 <= t <= t1]

    def last_truth(self) -> Pose:
        with self._lock:
            return self.truth[-1]


def _travelled(poses: list[Pose]) -> float:
    """Largest distance (m) from the first of ``poses``."""
    if not poses:
        return 0.0
    return max(math.hypot(p.x - poses[0].x, p.y - poses[0].y) for p in poses)


class LineWatcher:
    """Reads a process's stderr as it comes, noting when each line arrived."""

    def __init__(self, stream: object) -> None:
        self.lines: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream: object) -> None:
        for line in stream:  # type: ignore[attr-defined]
            with self._lock:
                self.lines.append((time.monotonic(), line))

    def wait_for(self, text: str, after: float, timeout_s: float) -> float:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                for t, line in self.lines:
                    if t >= after and text in line:
                        return t
            time.sleep(0.005)
        raise AssertionError(f"no {text!r} within {timeout_s} s:\n{self.text()[-3000:]}")

    def text(self) -> str:
        with self._lock:
            return "".join(line for _, line in self.lines)


def _query_channel(session: zenoh.Session, update: dict) -> None:
    replies = list(session.get("tp/robot1/channel/config", payload=json.dumps(update)))
    assert replies and replies[0].ok is not None, "the channel refused the update"


def test_faults_feedback_lost_and_robot_gone(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    """No pose for feedback_timeout_s: the operator says so at once and keeps
    predicting; the robot's liveliness gone: zero commands and the operator is
    told; the robot back: the path resumes."""
    cfg = str(_config(tmp_path, endpoint, legs=3, leg_m=1.0))
    procs.append(start("channel", "--config", cfg))
    remote = start("remote_site", "--config", cfg)
    procs.append(remote)
    session = zenoh_client(endpoint)
    try:
        probe = CommandProbe(session)
        operator = start("operator_site", "--config", cfg)
        procs.append(operator)
        log = LineWatcher(operator.stderr)
        log.wait_for("driving with the raster source", 0.0, 60)
        time.sleep(2.0)
        # The downlink drops everything for 0.5 s.
        t_cut = time.monotonic()
        _query_channel(session, {"downlink": {"loss": {"model": "bernoulli", "prob": 1.0}}})
        t_lost = log.wait_for("feedback lost", t_cut, 5)
        # Poses already on the link still arrive for its 0.1 s delay; then the
        # 0.05 s feedback timeout; the rest is margin for a busy machine.
        assert t_lost - t_cut < 0.35
        time.sleep(0.5)
        t_fix = time.monotonic()
        _query_channel(session, {"downlink": {"loss": {"model": "none"}}})
        log.wait_for("feedback back", t_fix, 5)
        time.sleep(1.0)
        # The robot dies.
        t_kill = time.monotonic()
        remote.send_signal(signal.SIGKILL)
        remote.wait()
        t_gone = log.wait_for("the robot is gone", t_kill, 5)
        time.sleep(1.0)
        zero_window = probe.commands_between(t_gone + 0.01, time.monotonic())
        assert len(zero_window) > 200
        assert all(v == 0.0 and w == 0.0 for v, w in zero_window)
        # It comes back (a fresh robot at the origin) and the path resumes.
        remote2 = start("remote_site", "--config", cfg)
        procs.append(remote2)
        t_back = log.wait_for("the robot is back", time.monotonic(), 60)
        deadline = time.monotonic() + 10
        while _travelled(probe.truth_since(t_back)) < 0.05:  # the new robot drives on
            assert time.monotonic() < deadline, probe.last_truth()
            time.sleep(0.1)
        moving = probe.commands_between(t_back, time.monotonic())
        assert any(abs(v) > 0.05 or abs(w) > 0.05 for v, w in moving)
        operator.send_signal(signal.SIGINT)
        operator.wait(timeout=30)
        assert operator.returncode == 0, log.text()
    finally:
        session.close()
    m = _metrics(tmp_path)
    assert m["faults"]["feedback_losses"] >= 1
    assert m["faults"]["robot_losses"] == 1
    entities = _entities(next((tmp_path / "runs").iterdir()) / "operator.rrd")
    assert "/events" in entities


@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed")
def test_keyboard_teleop_under_tmux(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    """A person at a terminal drives the robot with teleop_twist_keyboard's keys."""
    cfg_path = write_config(
        tmp_path / "kb.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
[channel.downlink.delay]
model = "constant"
mean_s = 0.05
[operator]
source = "keyboard"
out_dir = "{tmp_path / "runs"}"
view_rate_hz = 0.0
[operator.keyboard]
linear_mps = 0.3
angular_radps = 0.5
""",
    )
    procs.append(start("channel", "--config", str(cfg_path)))
    procs.append(start("remote_site", "--config", str(cfg_path)))
    sock = f"tp-test-{os.getpid()}"
    done = tmp_path / "done.txt"
    cmd = (
        f"cd {tmp_path} && {sys.executable} -m operator_site --config {cfg_path}; echo $? > {done}"
    )
    tmux = ["tmux", "-L", sock]
    subprocess.run([*tmux, "new-session", "-d", "-s", "op", "-x", "160", "-y", "40", cmd],
                   check=True)  # fmt: skip
    session = zenoh_client(endpoint)
    try:
        probe = CommandProbe(session)

        def pane() -> str:
            r = subprocess.run([*tmux, "capture-pane", "-p", "-t", "op"],
                               capture_output=True, text=True)  # fmt: skip
            return r.stdout

        def keys(*k: str) -> None:
            subprocess.run([*tmux, "send-keys", "-t", "op", *k], check=True)

        deadline = time.monotonic() + 60
        while "speeds:" not in pane():
            assert time.monotonic() < deadline, pane()
            time.sleep(0.2)
        deadline = time.monotonic() + 30
        while not probe.truth:
            assert time.monotonic() < deadline
            time.sleep(0.1)
        start_x = probe.last_truth().x
        keys("i")
        time.sleep(2.0)
        moved = probe.last_truth()
        assert moved.x - start_x > 0.3, (moved, pane())  # 0.3 m/s for ~2 s
        assert "command: (+0.30 m/s, +0.00 rad/s)" in pane()
        keys("k")
        time.sleep(1.0)
        stopped = probe.last_truth().x
        time.sleep(0.5)
        assert abs(probe.last_truth().x - stopped) < 0.005  # stopped
        yaw0 = probe.last_truth().yaw
        keys("j")
        time.sleep(1.5)
        assert motion.wrap_angle(probe.last_truth().yaw - yaw0) > 0.3  # turning left
        keys("k")
        keys("C-c")
        deadline = time.monotonic() + 30
        while not done.exists() or not done.read_text().strip():
            assert time.monotonic() < deadline, pane()
            time.sleep(0.2)
        assert done.read_text().strip() == "0", pane()
    finally:
        session.close()
        subprocess.run([*tmux, "kill-server"], capture_output=True)
    m = _metrics(tmp_path)
    assert m["source"] == "keyboard"
    assert m["metrics"]["asekf"]["rmse_mm"] < m["metrics"]["ekf"]["rmse_mm"]


def test_display_serves_the_web_viewer(tmp_path: Path) -> None:
    """``--viewer web``: the web viewer answers, and the recording is still saved."""
    import urllib.request

    from conftest import free_port

    from operator_site.display import Display

    cfg = load_config(None)
    web = free_port()
    display = Display(tmp_path / "op.rrd", cfg.robot, cfg.remote.room, "web",
                      web_port=web, grpc_port=free_port())  # fmt: skip
    try:
        assert display.viewer_url.startswith(f"http://127.0.0.1:{web}/")
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read().lower()
        display.frame(0.0, {"asekf": np.zeros(3)})
    finally:
        display.close(0.0)
    assert "/world/robots/asekf" in _entities(tmp_path / "op.rrd")
