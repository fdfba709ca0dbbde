"""The whole loop in ROS 2 mode: robot, channel and operator all with ``interface = "ros2"``
(the robot in domain 0, the operator in domain 1, the channel between), as real processes
started by tp-launch. The AS-EKF beats the EKF as it does in the native mode."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

from conftest import write_config


def test_the_loop_in_ros2_mode_and_the_asekf_beats_the_ekf(tmp_path: Path, endpoint: str) -> None:
    cfg = write_config(
        tmp_path / "run.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
[remote]
interface = "ros2"
plant = "ideal"
[channel]
interface = "ros2"
[channel.downlink.delay]
model = "constant"
mean_s = 0.1
[operator]
interface = "ros2"
out_dir = "{tmp_path / "runs"}"
settle_s = 0.5
[operator.raster]
legs = 1
leg_m = 1.0
""",
    )
    out = subprocess.run(
        [sys.executable, "-m", "tp_common.launch", "--config", str(cfg)],
        capture_output=True,
        text=True,
        timeout=150,
    )
    assert out.returncode == 0, out.stderr
    assert "exit codes: channel 0, remote 0, operator 0" in out.stdout
    run_dir = next((tmp_path / "runs").iterdir())
    summary = json.loads((run_dir / "metrics.json").read_text())
    metrics = summary["metrics"]
    # The poses came over ROS 2 (PoseStamped, with the attachment) through the channel.
    assert summary["received"]["pose"] > 1000
    assert summary["received"]["truth"] > 50
    assert summary["dropped_messages"] == {}, summary["dropped_messages"]
    delays = summary["delays_ms"]
    assert 100.0 <= delays["downlink"]["p50"] <= 110.0, delays
    # No cmd_seq echoes over ROS 2: the configured uplink delay (0 here) is the one used.
    assert delays["uplink"]["n"] == 0 and delays["uplink_in_use"] == 0.0
    # The AS-EKF removes most of the lag error, as in the native mode (tests/process/test_loop.py).
    assert metrics["ekf"]["rmse_mm"] > 5.0
    assert metrics["asekf"]["rmse_mm"] < 0.5 * metrics["ekf"]["rmse_mm"], metrics
    # The operator's /cmd_vel went up through the channel (50 Hz for the run's seconds).
    up = re.search(r"tp-channel: uplink: received (\d+), forwarded (\d+)", out.stdout)
    assert up is not None and int(up.group(2)) > 100, out.stdout
