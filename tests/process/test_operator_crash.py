"""A crashed operator leaves its run readable (operator_site/run_guard.py):
SIGKILL the real tp-operator mid-run and ``operator.rrd`` still passes
``rerun rrd verify``, ``metrics.json`` holds the figures of the run so far and
says ``crashed``, and ``config.toml`` is the configuration it ran with. A run
that ends says ``completed``; one stopped by SIGINT says ``interrupted``."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

from conftest import start, wait_until, write_config

from tp_common.config import load_config


def _config(tmp_path: Path, endpoint: str, legs: int) -> Path:
    return write_config(
        tmp_path / "run.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
[remote]
camera_rate_hz = 5.0
[operator]
out_dir = "{tmp_path / "runs"}"
settle_s = 0.5
[operator.raster]
legs = {legs}
leg_m = 0.8
step_m = 0.4
""",
    )


def _run_dir(tmp_path: Path) -> Path | None:
    runs = tmp_path / "runs"
    dirs = list(runs.iterdir()) if runs.exists() else []
    return dirs[0] if dirs else None


def _metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


def _verify(rrd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "rerun", "rrd", "verify", str(rrd)],
        capture_output=True,
        text=True,
        timeout=120,
    )


def _robot(tmp_path: Path, cfg: Path, procs: list[subprocess.Popen[str]]) -> None:
    procs.append(start("channel", "--config", str(cfg)))
    procs.append(start("remote_site", "--config", str(cfg)))


def test_sigkill_of_the_operator_leaves_a_recording_that_verifies_and_metrics_marked_crashed(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    cfg = _config(tmp_path, endpoint, legs=40)  # far longer than the test
    _robot(tmp_path, cfg, procs)
    operator = start("operator_site", "--config", str(cfg))
    procs.append(operator)

    def snapshot_with_figures() -> bool:
        d = _run_dir(tmp_path)
        if d is None or not (d / "metrics.json").exists():
            return False
        m = _metrics(d)
        return m["ended"] == "running" and m["metrics"].get("asekf", {}).get("n", 0) > 1000

    wait_until(snapshot_with_figures, 90, "a metrics.json snapshot with figures")
    run_dir = _run_dir(tmp_path)
    assert run_dir is not None
    operator.send_signal(signal.SIGKILL)
    operator.wait(timeout=10)
    wait_until(lambda: _metrics(run_dir)["ended"] == "crashed", 120, "the guard's salvage")

    m = _metrics(run_dir)
    asekf = m["metrics"]["asekf"]
    assert asekf["n"] > 1000 and 0.0 < asekf["rmse_mm"] < 50.0, asekf
    checked = _verify(run_dir / "operator.rrd")
    assert checked.returncode == 0, checked.stdout + checked.stderr
    # The resolved configuration reads back as the one the run used.
    ran = load_config(str(run_dir / "config.toml"))
    assert ran == load_config(str(cfg))
    # Nothing half-written is left in the folder.
    assert not [p.name for p in run_dir.iterdir() if p.name.startswith(".")]


def test_a_run_that_ends_says_completed_and_one_stopped_says_interrupted(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    cfg = _config(tmp_path, endpoint, legs=1)
    _robot(tmp_path, cfg, procs)
    done = subprocess.run(
        [sys.executable, "-m", "operator_site", "--config", str(cfg)],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert done.returncode == 0, done.stderr
    first = _run_dir(tmp_path)
    assert first is not None
    assert _metrics(first)["ended"] == "completed"
    assert _verify(first / "operator.rrd").returncode == 0

    long_cfg = _config(tmp_path, endpoint, legs=40)
    operator = start("operator_site", "--config", str(long_cfg))
    procs.append(operator)
    wait_until(lambda: len(list((tmp_path / "runs").iterdir())) == 2, 60, "the second run's folder")
    second = next(d for d in (tmp_path / "runs").iterdir() if d != first)
    wait_until(lambda: (second / "metrics.json").exists(), 60, "the first snapshot")
    operator.send_signal(signal.SIGINT)
    assert operator.wait(timeout=60) == 0
    m = _metrics(second)
    assert m["ended"] == "interrupted"
    assert m["metrics"]["asekf"]["n"] > 0
    assert _verify(second / "operator.rrd").returncode == 0
