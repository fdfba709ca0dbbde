"""The three real processes over real Zenoh on loopback, end to end."""

from __future__ import annotations

import json
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from conftest import start, wait_until, write_config, zenoh_client

from tp_common.wire import (
    CmdVel,
    EStop,
    Pose,
    decode_pose,
    decode_truth,
    encode_cmd_vel,
    encode_estop,
)

DELAY_S = 0.1


def _config(tmp_path: Path, endpoint: str, legs: int = 1, leg_m: float = 1.0) -> Path:
    return write_config(
        tmp_path / "run.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
# These tests check the plumbing to the centimetre (the robot drove the leg it
# was sent): on the ideal plant, whose wheels do what they are told. The
# realistic plant is the plant's own tests' and the fault tests'.
[remote]
plant = "ideal"
[channel.downlink.delay]
model = "constant"
mean_s = {DELAY_S}
[operator]
out_dir = "{tmp_path / "runs"}"
settle_s = 0.5
[operator.raster]
legs = {legs}
leg_m = {leg_m}
""",
    )


class PoseProbe:
    """Records delayed poses (with their age on arrival) and truth."""

    def __init__(self, session: zenoh.Session) -> None:
        self.ages_s: list[float] = []
        self.truth: list[Pose] = []
        #: What the channel delivered to the robot (commands and e-stops).
        self.delivered: list[bytes] = []
        self._lock = threading.Lock()
        self._subs = [
            session.declare_subscriber("tp/robot1/operator/in/pose", self._on_pose),
            session.declare_subscriber("tp/robot1/truth", self._on_truth),
            session.declare_subscriber("tp/robot1/remote/in/**", self._on_delivered),
        ]

    def _on_delivered(self, s: zenoh.Sample) -> None:
        with self._lock:
            self.delivered.append(s.payload.to_bytes())

    def wait_landed(self, msg: bytes, timeout_s: float = 10.0) -> None:
        """Wait until the channel has delivered ``msg`` to the robot."""

        def landed() -> bool:
            with self._lock:
                return msg in self.delivered

        wait_until(landed, timeout_s, "a message delivered to the robot")

    def wait_at_rest(self, steps: int = 100, timeout_s: float = 10.0) -> None:
        """Wait until ``steps`` more truths have arrived and the robot has moved
        less than 0.2 mm over the last ``steps`` of them (below 1 mm/s at the
        default 500 Hz: braked; the simulator's contact lets it creep slower)."""
        with self._lock:
            n0 = len(self.truth)

        def at_rest() -> bool:
            with self._lock:
                if len(self.truth) < n0 + steps:
                    return False
                xs = [p.x for p in self.truth[-steps:]]
            return max(xs) - min(xs) < 2e-4

        wait_until(at_rest, timeout_s, "the robot to come to rest")

    def _on_pose(self, s: zenoh.Sample) -> None:
        p = decode_pose(s.payload.to_bytes())
        with self._lock:
            self.ages_s.append((time.time_ns() - p.stamp_ns) * 1e-9)

    def _on_truth(self, s: zenoh.Sample) -> None:
        batch = decode_truth(s.payload.to_bytes())  # every step's, in batches
        with self._lock:
            self.truth.extend(batch)

    def wait_for(self, n: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if len(self.ages_s) >= n and len(self.truth) >= n:
                    return
            time.sleep(0.05)
        raise AssertionError(f"only {len(self.ages_s)} poses / {len(self.truth)} truths arrived")


def _stop_ok(p: subprocess.Popen[str]) -> str:
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=20)
    assert p.returncode == 0, err
    return out


def test_three_processes_delay_follow_record_and_stop(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    cfg = str(_config(tmp_path, endpoint))
    channel = start("channel", "--config", cfg)
    procs.append(channel)
    remote = start("remote_site", "--config", cfg)
    procs.append(remote)
    session = zenoh_client(endpoint)
    try:
        probe = PoseProbe(session)
        probe.wait_for(500, timeout_s=30)
        # Delayed poses arrive with the configured delay (median within 2 ms).
        median = statistics.median(probe.ages_s[-400:])
        assert DELAY_S <= median <= DELAY_S + 0.002, median

        operator = start("operator_site", "--config", cfg)
        procs.append(operator)
        out, err = operator.communicate(timeout=90)
        assert operator.returncode == 0, err
        assert "asekf" in out and "ekf" in out

        # The robot followed the 1 m leg of the path.
        final = probe.truth[-1]
        assert final.x == pytest.approx(1.0, abs=0.03)
        assert abs(final.y) < 0.03
        # The AS-EKF removes most of the lag error (the paper: -72 %).
        run_dir = next((tmp_path / "runs").iterdir())
        summary = json.loads((run_dir / "metrics.json").read_text())
        metrics = summary["metrics"]
        # On failure, what the run went through (stalls, lost feedback, refusals).
        why = {k: summary.get(k) for k in ("loop", "faults", "estimator_stats", "delays_ms")}
        assert metrics["asekf"]["rmse_mm"] < 0.5 * metrics["ekf"]["rmse_mm"], (metrics, why, err)
        assert metrics["ekf"]["rmse_mm"] > 5.0  # the lag is visible without compensation
        _check_recording(run_dir / "operator.rrd")
    finally:
        session.close()
    # SIGINT ends every process with exit status 0.
    assert "forwarded" in _stop_ok(channel)
    assert "steps" in _stop_ok(remote)


def _check_recording(rrd: Path) -> None:
    """The .rrd reads back with rerun's own reader and holds the display's entities."""
    from rerun.chunk import RrdReader

    reader = RrdReader(rrd)
    assert reader.recordings(), "no recording store"
    assert reader.blueprints(), "no default blueprint"
    entities = {chunk.entity_path for chunk in reader.stream()}
    for name in ("truth", "measured", "ekf", "asekf"):
        assert f"/world/robots/{name}" in entities
        assert f"/world/paths/{name}" in entities
    for name in ("measured", "ekf", "asekf"):
        assert f"/errors/{name}" in entities


def test_foreign_client_drives_robot_from_protocol_doc(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    """A client that knows only docs/protocol.md moves the robot and sees its late pose."""
    cfg = str(_config(tmp_path, endpoint))
    procs.append(start("channel", "--config", cfg))
    procs.append(start("remote_site", "--config", cfg))
    session = zenoh_client(endpoint)
    try:
        probe = PoseProbe(session)
        probe.wait_for(100, timeout_s=30)
        pub = session.declare_publisher("tp/robot1/operator/out/cmd_vel")

        def drive(seqs: range) -> None:
            """Commands every 2 ms on absolute deadlines (so that 500 of them are
            1 s of driving on a loaded machine too), until the last has landed."""
            t0 = time.monotonic()
            for i, seq in enumerate(seqs):
                msg = encode_cmd_vel(CmdVel(seq, time.time_ns(), 0.2, 0.0, "foreign"))
                pub.put(msg)
                time.sleep(max(0.0, t0 + (i + 1) * 0.002 - time.monotonic()))
            probe.wait_landed(msg)

        x_start = probe.truth[-1].x
        drive(range(500))  # 1 s at 0.2 m/s, within the acceleration limit
        probe.wait_at_rest()  # the watchdog brakes it once the commands stop
        moved = probe.truth[-1].x - x_start
        assert 0.1 < moved < 0.3, moved
        assert np.median(probe.ages_s[-200:]) >= DELAY_S

        # An emergency stop latches: commands that follow do not move the robot.
        estop = session.declare_publisher("tp/robot1/operator/out/estop")
        engage = encode_estop(EStop(0, time.time_ns(), True))
        estop.put(engage)
        probe.wait_landed(engage)
        x_stop = probe.truth[-1].x
        drive(range(500, 750))
        assert abs(probe.truth[-1].x - x_stop) < 0.002
        clear = encode_estop(EStop(1, time.time_ns(), False))
        estop.put(clear)
        probe.wait_landed(clear)
        drive(range(750, 1000))
        # Cleared: it obeys again (the truth comes in batches, a little after).
        wait_until(lambda: probe.truth[-1].x - x_stop > 0.03, 10.0, "the robot to move again")
    finally:
        session.close()


def test_launcher_runs_the_main_job(tmp_path: Path, endpoint: str) -> None:
    cfg = str(_config(tmp_path, endpoint, leg_m=0.5))
    out = subprocess.run(
        [sys.executable, "-m", "tp_common.launch", "--config", cfg],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "exit codes: channel 0, remote 0, operator 0" in out.stdout
    assert "rerun " in out.stdout and ".rrd" in out.stdout


def test_launcher_forwards_sigint(tmp_path: Path, endpoint: str) -> None:
    cfg = str(_config(tmp_path, endpoint, legs=3))
    p = subprocess.Popen(
        [sys.executable, "-m", "tp_common.launch", "--config", cfg],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    # SIGINT once the run is under way: the operator's commands reach the robot.
    session = zenoh_client(endpoint)
    try:
        commands: list[bytes] = []
        _sub = session.declare_subscriber(
            "tp/robot1/remote/in/cmd_vel", lambda s: commands.append(s.payload.to_bytes())
        )
        wait_until(lambda: len(commands) >= 100 or p.poll() is not None, 120, "commands")
    finally:
        session.close()
    assert p.poll() is None, "the run ended before its SIGINT"
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    assert "exit codes: channel 0, remote 0, operator 0" in out
    assert "asekf" in out  # the operator still reports what it measured


def _run_on_a_taken_port(
    tmp_path: Path, module: str
) -> tuple[int, subprocess.CompletedProcess[str]]:
    """Run ``python -m module`` on the run's endpoint while something else
    listens there (another run); the port and what it printed."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        cfg = str(_config(tmp_path, f"tcp/127.0.0.1:{port}"))
        out = subprocess.run(
            [sys.executable, "-m", module, "--config", cfg],
            capture_output=True,
            text=True,
            timeout=60,
        )
    return port, out


def test_port_in_use_is_a_clear_error(tmp_path: Path) -> None:
    port, out = _run_on_a_taken_port(tmp_path, "channel")
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    assert f"cannot listen on tcp/127.0.0.1:{port}: address already in use" in out.stderr


def test_the_launcher_starts_no_robot_or_operator_without_its_channel(tmp_path: Path) -> None:
    """Another run holds the port: the channel cannot listen, and the launcher
    does not start the robot and the operator (they would join whatever listens
    there, another run's channel and its robot). One clear error, exit 2."""
    _, out = _run_on_a_taken_port(tmp_path, "tp_common.launch")
    assert out.returncode == 2, out.stderr
    assert "address already in use" in out.stderr
    assert "the robot and the operator were not started" in out.stderr
    assert "tp-remote" not in out.stderr + out.stdout
    assert "tp-operator" not in out.stderr + out.stdout
    assert "Traceback" not in out.stderr
