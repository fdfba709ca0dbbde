"""Faults of the link and of the processes, with real processes and signals:
kill -9 the channel or the operator mid-run, burst loss; the robot stops, the
operator says what happened, and the loop recovers. (The robot's own death and
return are in test_operator.py.)"""

from __future__ import annotations

import json
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from conftest import start, wait_until, write_config, zenoh_client
from test_operator_process import LineWatcher, _query_channel

from tp_common.config import load_config
from tp_common.wire import Pose, decode_truth

#: The robot's watchdog (default config) and its braking from the path's speed:
#: the driver's deceleration ramp, and then its wheels' speed loops settling
#: (three time constants of the default plant's first-order lag: 95 %).
WATCHDOG_S = 0.25
BRAKING_S = 0.3 / 2.0 + 3.0 * load_config().remote.plant_config.wheel_lag_s


def _config(tmp_path: Path, endpoint: str, legs: int = 6, plant: str = "beam") -> Path:
    return write_config(
        tmp_path / "run.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
[remote]
plant = "{plant}"
[channel.downlink.delay]
model = "constant"
mean_s = 0.05
[operator]
out_dir = "{tmp_path / "runs"}"
view_rate_hz = 0.0
[operator.raster]
legs = {legs}
leg_m = 1.0
step_m = 0.3
""",
    )


class TruthProbe:
    """The robot's truth as it is published (directly from the robot: it never
    passes through the channel)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.rows: list[tuple[float, Pose]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber("tp/robot1/truth", self._on)

    def _on(self, s: zenoh.Sample) -> None:
        batch = decode_truth(s.payload.to_bytes())  # every step's, in batches
        now = time.monotonic()
        with self._lock:
            self.rows.extend((now, p) for p in batch)

    def stopped_at(self, after: float, still_s: float = 0.1) -> float | None:
        """The first time after ``after`` from which the robot moved less than
        0.5 mm in ``still_s``."""
        with self._lock:
            rows = [(t, p.x, p.y) for t, p in self.rows if t >= after]
        for i, (t, x, y) in enumerate(rows):
            later = [(x2, y2) for t2, x2, y2 in rows[i:] if t2 <= t + still_s]
            if rows[-1][0] >= t + still_s and all(
                abs(x2 - x) + abs(y2 - y) < 5e-4 for x2, y2 in later
            ):
                return t
        return None

    def moved_since(self, t0: float) -> float:
        """Distance travelled since ``t0``, turns counted at 0.2 m/rad (m)."""
        with self._lock:
            pts = [(p.x, p.y, p.yaw) for t, p in self.rows if t >= t0]
        if len(pts) < 2:
            return 0.0
        d = np.diff(np.asarray(pts), axis=0)
        turn = np.abs(np.remainder(d[:, 2] + np.pi, 2 * np.pi) - np.pi)
        return float(np.hypot(d[:, 0], d[:, 1]).sum() + 0.2 * turn.sum())


def _series(rrd: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """Run times (s) and values of a plotted series of the recording."""
    from rerun.chunk import RrdReader

    ts, vs = [], []
    for ch in RrdReader(rrd).stream():
        if ch.entity_path == entity and not ch.is_static:
            rb = ch.to_record_batch()
            ts.append(_seconds(rb))
            vs.append(rb.column("Scalars:scalars").flatten().to_numpy())
    t, v = np.concatenate(ts), np.concatenate(vs)
    order = np.argsort(t)
    return t[order], v[order]


def _seconds(rb: object) -> np.ndarray:
    """The ``time`` column (a duration) of a record batch, in seconds."""
    import pyarrow as pa

    col = rb.column("time")  # type: ignore[attr-defined]
    return col.cast(pa.int64()).to_numpy() * 1e-9


def _events(rrd: Path) -> list[tuple[float, str]]:
    from rerun.chunk import RrdReader

    out = []
    for ch in RrdReader(rrd).stream():
        if ch.entity_path == "/events":
            rb = ch.to_record_batch()
            texts = rb.column("TextLog:text").flatten().to_pylist()
            out += list(zip(_seconds(rb).tolist(), texts, strict=True))
    return sorted(out)


def _run_dir(tmp_path: Path) -> Path:
    return next((tmp_path / "runs").iterdir())


def _recovered(rrd: Path, lost_text: str, back_text: str) -> tuple[float, float]:
    """The AS-EKF's mean error over the 2 s before the outage (the first
    ``lost_text`` event followed by ``back_text`` more than 1 s later) and over
    the 0.5 s starting 1 s after it ended (mm)."""
    t, e = _series(rrd, "/errors/asekf")
    events = _events(rrd)
    outages = []
    for tt, text in events:
        if lost_text in text:
            back = next((tb for tb, tx in events if back_text in tx and tb > tt), None)
            if back is not None and back - tt > 1.0:
                outages.append((tt, back))
    assert outages, events
    t_lost, t_back = outages[0]
    steady = e[(t >= t_lost - 2.0) & (t < t_lost - 0.1)]
    after = e[(t >= t_back + 1.0) & (t < t_back + 1.5)]
    assert len(steady) > 10 and len(after) > 5, (t_lost, t_back, len(t))
    return float(steady.mean()), float(after.mean())


def _operator(
    cfg: str, procs: list[subprocess.Popen[str]]
) -> tuple[subprocess.Popen[str], LineWatcher]:
    """Start an operator and wait until it drives its path."""
    operator = start("operator_site", "--config", cfg)
    procs.append(operator)
    log = LineWatcher(operator.stderr)
    log.wait_for("driving with the raster source", 0.0, 60)
    return operator, log


def _stop_operator(operator: subprocess.Popen[str], log: LineWatcher) -> None:
    operator.send_signal(signal.SIGINT)
    operator.wait(timeout=30)
    assert operator.returncode == 0, log.text()[-3000:]


def _assert_stopped(truth: TruthProbe, t_kill: float) -> float:
    """The robot came to rest within its watchdog and braking (plus a generous
    margin for a busy machine); when it did (s after the kill)."""
    stopped = truth.stopped_at(t_kill)
    assert stopped is not None, "the robot did not stop"
    assert stopped - t_kill < WATCHDOG_S + BRAKING_S + 0.3, stopped - t_kill
    return stopped - t_kill


def test_kill_channel_robot_stops_operator_told_loop_recovers(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    # The ideal plant: the recovery check compares the estimator's error after
    # the outage with its error before. On the beam plant the robot starting
    # again from rest adds the motion model's own error over the wheels' lag
    # (about 4 mm against 1.4 mm), which is the plant's, not the recovery's.
    cfg = str(_config(tmp_path, endpoint, plant="ideal"))
    channel = start("channel", "--config", cfg)
    procs.append(channel)
    procs.append(start("remote_site", "--config", cfg))
    session = zenoh_client(endpoint)
    try:
        truth = TruthProbe(session)
        operator, log = _operator(cfg, procs)
        time.sleep(3.5)  # the interval measured: the steady error before the outage
        t_kill = time.monotonic()
        channel.send_signal(signal.SIGKILL)
        channel.wait()
        t_lost = log.wait_for("feedback lost", t_kill, 5)
        wait_until(lambda: truth.stopped_at(t_kill) is not None, 10, "the robot at rest")
        stopped = _assert_stopped(truth, t_kill)
        # The target is 100 ms; the bound leaves room for a loaded 2-core machine.
        assert t_lost - t_kill < 0.25, t_lost - t_kill
        channel2 = start("channel", "--config", cfg)
        procs.append(channel2)
        t_back = log.wait_for("feedback back", time.monotonic(), 30)
        time.sleep(2.0)  # the interval measured: the recovery window is 1-1.5 s after
        assert truth.moved_since(t_back + 0.5) > 0.02  # driving again (at rest: < 1 mm)
        _stop_operator(operator, log)
    finally:
        session.close()
    steady, after = _recovered(
        _run_dir(tmp_path) / "operator.rrd", "feedback lost", "feedback back"
    )
    assert after < 2.0 * max(steady, 1.0), (steady, after)
    print(f"link loss shown {1e3 * (t_lost - t_kill):.0f} ms after the kill; robot still "
          f"{1e3 * stopped:.0f} ms after; AS-EKF {steady:.2f} mm before, "
          f"{after:.2f} mm 1 s after recovery")  # fmt: skip


def test_kill_operator_robot_stops_and_a_new_operator_drives(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    cfg = str(_config(tmp_path, endpoint))
    procs.append(start("channel", "--config", cfg))
    procs.append(start("remote_site", "--config", cfg))
    session = zenoh_client(endpoint)
    try:
        truth = TruthProbe(session)
        t_start = time.monotonic()
        operator, _ = _operator(cfg, procs)
        wait_until(lambda: truth.moved_since(t_start) > 0.1, 30, "the robot to drive its path")
        t_kill = time.monotonic()
        operator.send_signal(signal.SIGKILL)
        operator.wait()
        wait_until(lambda: truth.stopped_at(t_kill) is not None, 10, "the robot at rest")
        _assert_stopped(truth, t_kill)
        # A new operator (a new sender) is obeyed at once.
        operator2, log2 = _operator(cfg, procs)
        t_drive = time.monotonic()
        time.sleep(2.0)  # the interval measured: 2 s of the new operator's path
        assert truth.moved_since(t_drive) > 0.2
        _stop_operator(operator2, log2)
    finally:
        session.close()


def test_burst_loss_30_percent_for_5_s_degrades_and_recovers(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    cfg = str(_config(tmp_path, endpoint, legs=8))
    procs.append(start("channel", "--config", cfg))
    procs.append(start("remote_site", "--config", cfg))
    session = zenoh_client(endpoint)
    # Gilbert-Elliott bursts: bad state 30 % of the time (p / (p + r)), everything
    # lost in it: 30 % loss in bursts of about 50 messages, both directions.
    burst = {"model": "gilbert_elliott", "p": 0.006, "r": 0.014, "h": 0.0, "k": 1.0}
    try:
        operator, log = _operator(cfg, procs)
        # The intervals measured: 3 s steady, 5 s of bursts, 2.5 s of recovery.
        time.sleep(3.0)
        for loss in (burst, {"model": "none"}):
            _query_channel(session, {"uplink": {"loss": loss}, "downlink": {"loss": loss}})
            if loss is burst:
                time.sleep(5.0)
        time.sleep(2.5)
        _stop_operator(operator, log)
    finally:
        session.close()
    run = _run_dir(tmp_path)
    t_loss, loss = _series(run / "operator.rrd", "/loss/downlink")
    assert loss.max() > 15.0  # the operator saw the bursts (percent)
    t, e = _series(run / "operator.rrd", "/errors/asekf")
    m = json.loads((run / "metrics.json").read_text())
    assert m["metrics"]["asekf"]["max_mm"] < 50.0  # degraded, never lost
    t_end = t_loss[loss > 15.0].max()
    steady = e[t < t_loss[loss > 15.0].min() - 1.0]
    after = e[t > t_end + 1.0]
    assert after.mean() < 2.0 * max(steady[-500:].mean(), 1.0)
