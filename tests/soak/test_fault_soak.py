"""The main job under faults (tp_lab/faults.py): the real processes, one of
them SIGKILLed and restarted every 30 to 60 s, for ``TP_SOAK_S`` seconds (180
by default; ``benchmarks/soak_faults.py`` an hour). No process
ends of its own, the robot never moves while latched, every recording
verifies, the AS-EKF is back within twice its steady error 5 s after each
restart, and memory does not grow."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from tp_lab.faults import FaultSoak

#: How long the soak runs (s).
SOAK_S = float(os.environ.get("TP_SOAK_S", "180"))


@pytest.mark.timeout(SOAK_S + 900)
def test_the_main_job_survives_a_process_killed_every_30_to_60_s(tmp_path: Path) -> None:
    report = FaultSoak(tmp_path / "soak", SOAK_S, seed=1).run()
    summary = json.dumps(report.as_dict(), indent=1)
    print(summary)
    assert len(report.faults) >= max(1, int(SOAK_S // 60) - 1), summary
    # Each kind of fault happened, in a soak long enough to draw them all.
    if SOAK_S >= 300:
        assert {f.name for f in report.faults} == {"channel", "remote", "operator"}, summary
    assert report.operator_runs >= 1 and report.recordings, summary
    assert not report.failures(), summary
