"""The operator's display serves rerun's web viewer on a free loopback port."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tp_common.config import load_config


def _entities(rrd: Path) -> set[str]:
    from rerun.chunk import RrdReader

    reader = RrdReader(rrd)
    assert reader.blueprints(), "no default blueprint"
    return {chunk.entity_path for chunk in reader.stream()}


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
