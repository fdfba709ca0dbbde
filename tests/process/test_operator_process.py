"""The real ``tp-operator`` with the real robot and channel: the predictive display
and its recording over a 0.1 s round trip, the fault behaviours, and keyboard
teleoperation in a terminal."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from conftest import start, wait_until, write_config, zenoh_client
from test_operator_loopback import _entities

from estimator import motion
from tp_common.wire import Pose, decode_cmd_vel, decode_truth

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
        batch = decode_truth(s.payload.to_bytes())  # every step's, in batches
        now = time.monotonic()
        with self._lock:
            self.truth.extend(batch)
            self.truth_t.extend(now for _ in batch)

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
        t_drive = log.wait_for("driving with the raster source", 0.0, 60)
        # Under way: the operator's commands (50 Hz) and the robot's truth flow.
        wait_until(
            lambda: (
                len(probe.commands_between(t_drive, time.monotonic())) >= 50
                and probe.truth_since(t_drive)
            ),
            30,
            "the operator's commands and the robot's truth",
        )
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
        t_fb = log.wait_for("feedback back", t_fix, 5)
        wait_until(
            lambda: len(probe.commands_between(t_fb, time.monotonic())) >= 25,
            10,
            "commands after the feedback came back",
        )
        # The robot dies.
        t_kill = time.monotonic()
        remote.send_signal(signal.SIGKILL)
        remote.wait()
        t_gone = log.wait_for("the robot is gone", t_kill, 5)
        time.sleep(1.0)  # the interval measured: a second of the operator's commands
        zero_window = probe.commands_between(t_gone + 0.01, time.monotonic())
        assert len(zero_window) > 40  # 1 s of commands at 50 Hz, still sent
        assert all(v == 0.0 and w == 0.0 for v, w in zero_window)
        # It comes back (a fresh robot at the origin), latched: it was killed, so
        # it starts latched (remote_site/state.py) and stays put with the
        # operator still sending, until a CLEAR; then the path resumes.
        remote2 = start("remote_site", "--config", cfg)
        procs.append(remote2)
        t_back = log.wait_for("the robot is back", time.monotonic(), 60)
        time.sleep(1.0)  # the interval measured: a second of the operator's commands
        assert _travelled(probe.truth_since(t_back)) < 0.002, probe.last_truth()
        cleared = subprocess.run(
            [sys.executable, "-m", "operator_site.estop", "clear", "--config", cfg, "--wait", "20"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert cleared.returncode == 0, cleared.stderr
        wait_until(
            lambda: _travelled(probe.truth_since(t_back)) >= 0.05, 10, "the new robot to drive on"
        )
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
        time.sleep(2.0)  # the interval measured: 2 s of driving
        moved = probe.last_truth()
        assert moved.x - start_x > 0.3, (moved, pane())  # 0.3 m/s for ~2 s
        assert "command: (+0.30 m/s, +0.00 rad/s)" in pane()
        t_k = time.monotonic()
        keys("k")

        def at_rest() -> bool:
            """The zero command went out and the robot moved < 1 mm in 0.2 s."""
            now = time.monotonic()
            zero = any(v == 0.0 and w == 0.0 for v, w in probe.commands_between(t_k, now))
            recent = probe.truth_since(now - 0.2)
            return zero and len(recent) > 1 and _travelled(recent) < 0.001

        wait_until(at_rest, 10, "the robot to stop")
        stopped = probe.last_truth().x
        time.sleep(0.5)  # the interval measured: it stays stopped
        assert abs(probe.last_truth().x - stopped) < 0.005  # stopped
        yaw0 = probe.last_truth().yaw
        keys("j")
        time.sleep(1.5)  # the interval measured: 1.5 s of turning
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
