"""The task study live: an operator model drives a task through the three real
processes, and the operator writes the task metrics."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from conftest import write_config

ROOT = Path(__file__).resolve().parents[2]


def test_the_move_and_wait_model_drives_the_stop_task_live(tmp_path: Path, endpoint: str) -> None:
    # A delayed display at 0.25 s each way: the model moves and waits (after
    # 0.1 s at 0.5 m/s and the commands in flight, the robot may be more than
    # 0.1 m from the delayed pose), the robot comes to rest in the waits (a
    # round trip and a reaction time long), and it stops on the mark.
    cfg = write_config(
        tmp_path / "run.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
[channel.uplink.delay]
model = "constant"
mean_s = 0.25
[channel.downlink.delay]
model = "constant"
mean_s = 0.25
[operator]
source = "move_and_wait"
out_dir = "{tmp_path / "runs"}"
settle_s = 1.5
view_rate_hz = 0.0
[operator.task]
file = "{ROOT / "config/tasks/stop.toml"}"
display = "delayed"
timeout_s = 60.0
[estimator]
run = ["measured"]
""",
    )
    out = subprocess.run(
        [sys.executable, "-m", "tp_common.launch", "--config", str(cfg)],
        capture_output=True,
        text=True,
        timeout=150,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "task: completion_time_s" in out.stdout
    run_dir = next((tmp_path / "runs").iterdir())
    task = json.loads((run_dir / "metrics.json").read_text())["task"]
    assert task["completed"] == 1.0 and task["collisions"] == 0
    # 2 m at up to 0.5 m/s with waits: more than 4 s, well under the timeout.
    assert 4.0 < task["completion_time_s"] < 45.0
    assert task["driver_waits"] >= 1 and task["stops"] >= 1
    assert task["final_error_mm"] < 250.0
    assert task["path_error_rmse_mm"] < 100.0
