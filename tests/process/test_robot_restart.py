"""A robot restarted mid-run costs the run's figures only the time it was gone
(issue 31), with the real processes: the channel, the robot and the operator
drive a short raster; the robot is killed (SIGKILL) out on its first leg,
started again (it comes back latched, at its start pose, and is released by
``tp-estop clear``), and the operator drives the raster to its end. Each
estimator's error is then about that of the same run uninterrupted, and the
gap is reported on its own. (Before, the truth was drawn as a line from where
the robot died to where it started again, and every estimator, ``measured``
too, was charged for it: hundreds of mm.)"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

from conftest import start, wait_until, write_config, zenoh_client
from test_faults import TruthProbe
from test_operator_process import LineWatcher

#: Where the robot is killed: this far out on the raster's first leg (m).
KILL_AT_X_M = 0.6


def _config(tmp_path: Path, endpoint: str, name: str) -> Path:
    """A two-leg raster, 50 ms down; the ideal plant, as the fault tests' recovery
    check (a robot starting from rest on the beam plant adds the motion model's
    own error over the wheels' lag); no camera (nothing here looks at it)."""
    d = tmp_path / name
    d.mkdir()
    return write_config(
        d / "run.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
[remote]
plant = "ideal"
camera_rate_hz = 0.0
state_dir = "{d / "robot-state"}"
[channel.downlink.delay]
model = "constant"
mean_s = 0.05
[operator]
out_dir = "{d / "runs"}"
view_rate_hz = 0.0
settle_s = 0.5
[operator.raster]
legs = 2
leg_m = 1.0
step_m = 0.3
""",
    )


def _run(
    tmp_path: Path,
    endpoint: str,
    procs: list[subprocess.Popen[str]],
    name: str,
    *,
    restart: bool,
) -> tuple[dict, float]:
    """One run to the raster's end, the robot killed and started again mid-run if
    ``restart``: its metrics.json, and the time (s) from the kill until the
    operator heard from the new robot (0 without a restart)."""
    cfg = str(_config(tmp_path, endpoint, name))
    channel = start("channel", "--config", cfg)
    remote = start("remote_site", "--config", cfg)
    procs += [channel, remote]
    down_s = 0.0
    session = zenoh_client(endpoint)
    try:
        truth = TruthProbe(session)
        operator = start("operator_site", "--config", cfg)
        procs.append(operator)
        log = LineWatcher(operator.stderr)
        log.wait_for("driving with the raster source", 0.0, 60)
        if restart:
            wait_until(
                lambda: bool(truth.rows) and truth.rows[-1][1].x > KILL_AT_X_M,
                60,
                "the robot to drive out on its first leg",
            )
            t_kill = time.monotonic()
            remote.send_signal(signal.SIGKILL)
            remote.wait(timeout=10)
            log.wait_for("the robot is gone", t_kill, 10)
            procs.append(start("remote_site", "--config", cfg))
            t_back = log.wait_for("the robot restarted", t_kill, 90)
            down_s = t_back - t_kill
            # It came back latched (it did not end cleanly): release it.
            done = subprocess.run(
                [sys.executable, "-m", "operator_site.estop", "clear", "--config", cfg,
                 "--wait", "30"],
                capture_output=True, text=True, timeout=60,
            )  # fmt: skip
            assert done.returncode == 0, done.stderr
        operator.wait(timeout=180)
        assert operator.returncode == 0, log.text()[-3000:]
    finally:
        session.close()
    for p in procs:  # the channel and the robot: ended cleanly, the endpoint freed
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in procs:
        p.wait(timeout=30)
    run_dir = next((tmp_path / name / "runs").iterdir())
    return json.loads((run_dir / "metrics.json").read_text()), down_s


def test_a_robot_restarted_mid_run_costs_the_figures_only_its_gap(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    base, _ = _run(tmp_path, endpoint, procs, "uninterrupted", restart=False)
    procs.clear()  # all ended
    m, down_s = _run(tmp_path, endpoint, procs, "restarted", restart=True)
    assert m["faults"]["robot_restarts"] == 1
    # On failure, what the runs went through (stalls, gaps, refusals).
    why = {k: m.get(k) for k in ("loop", "faults", "estimator_stats", "truth_gaps")}
    figures = {n: (base["metrics"][n]["rmse_mm"], r["rmse_mm"]) for n, r in m["metrics"].items()}
    for name, r in m["metrics"].items():
        b = base["metrics"][name]
        assert r["rmse_mm"] < 2.0 * b["rmse_mm"] + 10.0, (name, figures, why)
    # measured, the delayed pose as it is, was 1 m off where the line across the
    # gap was drawn.
    measured = m["metrics"]["measured"]["max_mm"]
    assert measured < 2.0 * base["metrics"]["measured"]["max_mm"] + 20.0, (figures, why)
    # The gap is reported: about the time the robot was gone, and after it the
    # AS-EKF was back within twice its steady error within 5 s.
    gaps = m["truth_gaps"]
    restarts = [g for g in gaps["gaps"] if g["restart"]]
    assert len(restarts) == 1, gaps
    (gap,) = restarts
    assert down_s - 1.0 < gap["seconds"] < down_s + 1.0, (down_s, gap)
    assert gap["after"]["asekf"]["recovered_s"] <= 5.0, gap
    n_ticks = m["ticks"]
    assert m["metrics"]["asekf"]["n"] <= n_ticks - gap["ticks"]
    back_s = gap["after"]["asekf"]["recovered_s"]
    print(f"robot down {down_s:.1f} s, gap {gap['seconds']:.1f} s; RMSE mm uninterrupted, "
          f"restarted: {figures}; AS-EKF back in {back_s:.2f} s")  # fmt: skip
