"""``tp-umbmark`` as a console script: it prints the estimate and refuses a bad
config with one line and exit status 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


def test_cli_prints_the_estimate_and_refuses_bad_config(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "remote_site.umbmark", "--runs", "1", "--side-m", "1"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "estimated" in out.stdout and "corrected geometry" in out.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text("[remote]\nwheelbase_scale = -1.0\n")
    out = subprocess.run(
        [sys.executable, "-m", "remote_site.umbmark", "--config", str(bad)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2
    assert "remote.wheelbase_scale" in out.stderr and len(out.stderr.strip().splitlines()) == 1
