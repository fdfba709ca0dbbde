"""``tp-calibrate`` as a console script: it prints the report, writes a
calibration file the config loads, never overwrites it without ``--force``,
and refuses a bad config with one line and exit status 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tp_common.config import load_config

FAST = ["--runs", "1", "--side-m", "1", "--step-repeats", "1"]


def _calibrate(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "remote_site.calibrate", *args],
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip


def test_cli_writes_a_calibration_the_config_loads(tmp_path: Path) -> None:
    out_file = tmp_path / "cal.toml"
    out = _calibrate(*FAST, "--out", str(out_file))
    assert out.returncode == 0, out.stderr
    assert "E_d" in out.stdout and "lag tau" in out.stdout and "q_xy_m2_per_s" in out.stdout
    run = tmp_path / "run.toml"
    run.write_text('[estimator]\ncalibration = "cal.toml"\n')
    est = load_config(run).estimator
    assert est.dynamics.source == "calibration" and 0.05 < est.dynamics.lag_s < 0.5
    text = out_file.read_text()
    again = _calibrate(*FAST, "--out", str(out_file))
    assert again.returncode == 2 and "--force" in again.stderr
    assert out_file.read_text() == text


def test_cli_refuses_bad_config(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[remote]\nwheelbase_scale = -1.0\n")
    out = _calibrate("--config", str(bad), "--out", str(tmp_path / "cal.toml"))
    assert out.returncode == 2
    assert "remote.wheelbase_scale" in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "cal.toml").exists()
