"""The configuration from the console scripts: the default loads from any
directory, and a bad config exits 2 with one line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest


def test_default_config_loads_from_any_directory(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-c", "from tp_common.config import load_config; "
         "print(load_config().remote.rate_hz)"],
        cwd=tmp_path, capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert out.stdout.strip() == "500.0"


@pytest.mark.parametrize("script", ["remote_site", "channel", "operator_site", "tp_common.launch"])
def test_bad_config_exits_2_with_one_line(tmp_path: Path, script: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text("[channel.downlink.delay]\nstd_s = -1.0\n")
    out = subprocess.run(
        [sys.executable, "-m", script, "--config", str(f)], capture_output=True, text=True,
        timeout=60,
    )  # fmt: skip
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert "channel.downlink.delay.std_s" in lines[0] and "-1.0" in lines[0]
