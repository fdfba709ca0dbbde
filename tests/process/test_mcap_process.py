"""run.mcap from a real run (robot, channel and operator as processes): read back with the
project's reader and rosbags' rosbag2 reader, checked against metrics.json and the truth,
converted by rerun's own MCAP support; a killed operator's file finished by its writer, and
a file whose writer was killed too read to its last chunk."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import start
from rosbags.rosbag2 import Reader
from test_operator_process import _config

from operator_site.mcap_record import (
    CAMERA_TOPIC,
    CMD_VEL_TOPIC,
    POSE_TOPIC,
    TRUTH_TOPIC,
    Frames,
    McapRecord,
    estimate_topic,
    read_messages,
)
from tp_common.ros2 import messages as m

ESTIMATORS = ("measured", "ekf", "asekf")
TOPICS = {TRUTH_TOPIC, POSE_TOPIC, CMD_VEL_TOPIC, CAMERA_TOPIC, *map(estimate_topic, ESTIMATORS)}


def _rerun() -> str:
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else shutil.which("rerun") or "rerun"


def _rmse_mm(est: list[tuple[int, float, float]], truth: list[tuple[int, float, float]]) -> float:
    """Position RMSE (mm) of estimates against the truth interpolated at their stamps."""
    t = np.array([r[0] for r in truth], dtype=float)
    e = np.array(est, dtype=float)
    inside = (e[:, 0] >= t[0]) & (e[:, 0] <= t[-1])
    e = e[inside]
    tx = np.interp(e[:, 0], t, [r[1] for r in truth])
    ty = np.interp(e[:, 0], t, [r[2] for r in truth])
    return float(np.sqrt(np.mean((e[:, 1] - tx) ** 2 + (e[:, 2] - ty) ** 2)) * 1e3)


def test_a_run_writes_run_mcap_beside_its_rrd(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    cfg = str(_config(tmp_path, endpoint, legs=2, leg_m=0.6))
    procs.append(start("channel", "--config", cfg))
    procs.append(start("remote_site", "--config", cfg))
    operator = start("operator_site", "--config", cfg)
    procs.append(operator)
    out, err = operator.communicate(timeout=120)
    assert operator.returncode == 0, err
    run_dir = next((tmp_path / "runs").iterdir())
    path = run_dir / "run.mcap"
    assert (run_dir / "operator.rrd").exists() and path.exists()
    assert f"ros 2 bag: {path}" in out  # where it is, printed beside the recording's line
    metrics = json.loads((run_dir / "metrics.json").read_text())
    summary = metrics["mcap"]
    assert summary["complete"] and summary["dropped_queue_full"] == 0, summary

    res = read_messages(path)
    assert res.complete, res.truncated_reason
    by: dict[str, list[tuple[int, object]]] = {t: [] for t in TOPICS}
    for topic, log_ns, msg in res.messages:
        by[topic].append((log_ns, msg))
    counts = {t: len(v) for t, v in by.items()}
    assert counts == summary["messages"]
    assert all(counts[t] > 0 for t in TOPICS), counts

    # The truth and the delayed pose at the display rate (30 Hz) by stamp.
    truth = [m.pose_from_msg(msg, m.POSE_STAMPED)[:3] for _, msg in by[TRUTH_TOPIC]]
    t_truth = np.array([r[0] for r in truth])
    assert np.all(np.diff(t_truth) >= 1e9 / 30 - 1)
    duration_s = (t_truth[-1] - t_truth[0]) * 1e-9
    assert abs(len(truth) - 30 * duration_s) <= 0.1 * 30 * duration_s + 2
    # The delayed pose: logged on arrival, stamped at the measurement, 0.1 s apart.
    lags_ms = [
        (log_ns - m.pose_from_msg(msg, m.POSE_STAMPED)[0]) * 1e-6 for log_ns, msg in by[POSE_TOPIC]
    ]
    assert 95.0 <= float(np.median(lags_ms)) <= 115.0, np.median(lags_ms)

    # Each estimator's recorded poses score against the truth as metrics.json says.
    rmse = {}
    for name in ESTIMATORS:
        poses = [m.pose_from_msg(msg, m.POSE_WITH_COVARIANCE_STAMPED) for _, msg in by[
            estimate_topic(name)]]  # fmt: skip
        if name == "measured":  # the delayed pose shown as it is: no covariance of its own
            assert all(p[4] is None for p in poses)
        else:
            assert all(p[4] is not None and np.all(np.linalg.eigvalsh(p[4]) > 0) for p in poses)
        rmse[name] = _rmse_mm([p[:3] for p in poses], truth)
        want = metrics["metrics"][name]["rmse_mm"]
        assert abs(rmse[name] - want) <= max(1.5, 0.35 * want), (name, rmse[name], want)
    assert rmse["asekf"] < 0.5 * rmse["ekf"], rmse

    # Every command sent, stamped at its sending: the raster's speeds.
    cmds = [m.twist_from_msg(msg, m.TWIST_STAMPED) for _, msg in by[CMD_VEL_TOPIC]]
    stamps = [m.stamp_ns(msg.header.stamp) for _, msg in by[CMD_VEL_TOPIC]]  # type: ignore[attr-defined]
    assert np.all(np.diff(stamps) >= 0)  # the halt's zero commands share their stamp
    assert cmds[-3:] == [(0.0, 0.0)] * 3
    # The raster's speeds (0.3 m/s, 0.5 rad/s), reached through its ramps.
    assert min(v for v, _ in cmds) >= 0.0
    assert max(v for v, _ in cmds) == pytest.approx(0.3, abs=1e-3)
    assert max(abs(w) for _, w in cmds) == pytest.approx(0.5, abs=1e-3)
    # The camera as the operator took it (the newest of what arrived each wake-up).
    assert counts[CAMERA_TOPIC] <= metrics["received"]["camera"]
    assert counts[CAMERA_TOPIC] >= 0.8 * metrics["received"]["camera"]
    frame = m.image_from_msg(by[CAMERA_TOPIC][-1][1])
    assert frame.shape == (120, 160, 3) and frame.std() > 1.0  # a rendered view, not blank

    # rosbag2's reading of the bare file (through rosbags, which checks what rosbag2 does).
    with Reader(path) as bag:
        seen = {c.topic: (c.msgtype, c.msgcount) for c in bag.connections}
    assert seen[TRUTH_TOPIC] == (m.POSE_STAMPED, counts[TRUTH_TOPIC])
    assert seen[estimate_topic("asekf")] == (
        m.POSE_WITH_COVARIANCE_STAMPED,
        counts[estimate_topic("asekf")],
    )
    assert seen[CAMERA_TOPIC] == (m.IMAGE, counts[CAMERA_TOPIC])

    # rerun's own MCAP support: the converted recording holds every topic, the
    # PoseStamped topics as rerun's transforms, the image as an image, the estimates and
    # the commands as their ROS 2 reflection (the message's fields), with the recorded values.
    rrd = tmp_path / "from_mcap.rrd"
    conv = subprocess.run(
        [_rerun(), "mcap", "convert", str(path), "-o", str(rrd)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert conv.returncode == 0, conv.stderr
    from rerun.chunk import RrdReader

    data_columns = {
        "InstancePoses3D:translations",
        "Image:buffer",
        "geometry_msgs.msg.PoseWithCovarianceStamped:message",
        "geometry_msgs.msg.TwistStamped:message",
    }
    rows: dict[str, int] = {}
    first: dict[str, Any] = {}
    for chunk in RrdReader(rrd).stream():
        batch = chunk.to_record_batch()
        for column in data_columns & set(batch.schema.names):
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
            first.setdefault(chunk.entity_path, batch.column(column).to_pylist()[0][0])
    assert rows == counts, (rows, counts)
    np.testing.assert_allclose(first[TRUTH_TOPIC][:2], truth[0][1:3], atol=1e-6)
    reflected = first[estimate_topic("asekf")]
    t0, x0, y0, _, cov0 = m.pose_from_msg(
        by[estimate_topic("asekf")][0][1], m.POSE_WITH_COVARIANCE_STAMPED
    )
    assert reflected["pose"]["pose"]["position"]["x"] == x0
    assert reflected["pose"]["pose"]["position"]["y"] == y0
    assert cov0 is not None and reflected["pose"]["covariance"][35] == cov0[2, 2]
    stamp = reflected["header"]["stamp"]
    assert stamp["sec"] * 1_000_000_000 + stamp["nanosec"] == t0


def _writer_pid(operator_pid: int) -> int:
    """The operator's run.mcap writer process (``python -m operator_site.mcap_record``)."""
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text().rsplit(")", 1)[1].split()
                cmdline = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            if int(stat[1]) == operator_pid and b"operator_site.mcap_record" in cmdline:
                return int(entry.name)
    raise AssertionError("no run.mcap writer process")


def _start_and_wait_for_recording(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> tuple[subprocess.Popen[str], Path]:
    """A long run, once a few seconds of it are in run.mcap."""
    cfg_path = _config(tmp_path, endpoint, legs=3, leg_m=1.5)
    cfg_path.write_text(cfg_path.read_text() + "[operator.record]\nmcap_flush_period_s = 0.5\n")
    cfg = str(cfg_path)
    procs.append(start("channel", "--config", cfg))
    procs.append(start("remote_site", "--config", cfg))
    operator = start("operator_site", "--config", cfg)
    procs.append(operator)
    deadline = time.monotonic() + 90.0
    while time.monotonic() < deadline and operator.poll() is None:
        runs = list((tmp_path / "runs").glob("*/run.mcap"))
        if runs and runs[0].stat().st_size > 100_000:  # a few seconds of the run on disk
            time.sleep(1.0)
            return operator, runs[0]
        time.sleep(0.2)
    raise AssertionError(f"the run did not get going: {operator.poll()}")


def test_a_killed_operator_still_gets_a_finished_file(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    """SIGKILL the operator (no handler runs): its writer process sees the socket close,
    writes what it was sent and finishes the file with its summary, then ends."""
    operator, path = _start_and_wait_for_recording(tmp_path, endpoint, procs)
    writer = _writer_pid(operator.pid)
    operator.send_signal(signal.SIGKILL)
    operator.wait(timeout=10)
    killed_at_ns = time.time_ns()
    deadline = time.monotonic() + 30.0
    while Path(f"/proc/{writer}").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not Path(f"/proc/{writer}").exists(), "the writer outlived its operator"
    # The operator really died mid-run: no final figures (a snapshot at most, which
    # the run guard marks as a crashed run's).
    metrics = path.parent / "metrics.json"
    assert not metrics.exists() or json.loads(metrics.read_text())["ended"] in (
        "running",
        "crashed",
    )
    res = read_messages(path)
    assert res.complete, res.truncated_reason
    topics = {t for t, _, _ in res.messages}
    assert {TRUTH_TOPIC, POSE_TOPIC, CMD_VEL_TOPIC, estimate_topic("asekf")} <= topics
    # What the sender had handed over: all but the last 0.1 s (its period) before the kill.
    last_log_ns = max(log_ns for _, log_ns, _ in res.messages)
    assert (killed_at_ns - last_log_ns) * 1e-9 < 2.0


def test_a_writer_killed_with_its_operator_leaves_a_file_read_to_its_last_chunk(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    """Both killed (a power loss, the process group killed): run.mcap has no summary and
    is read to its last flushed chunk, at most mcap_flush_period_s before the kill."""
    operator, path = _start_and_wait_for_recording(tmp_path, endpoint, procs)
    writer = _writer_pid(operator.pid)
    os.kill(writer, signal.SIGKILL)
    operator.send_signal(signal.SIGKILL)
    operator.wait(timeout=10)
    killed_at_ns = time.time_ns()
    res = read_messages(path)
    assert not res.complete and res.truncated_reason.startswith("truncated")
    topics = {t for t, _, _ in res.messages}
    assert {TRUTH_TOPIC, POSE_TOPIC, CMD_VEL_TOPIC, estimate_topic("asekf")} <= topics
    last_log_ns = max(log_ns for _, log_ns, _ in res.messages)
    # The flush period (0.5 s), the sender's (0.1 s), the time the kills took: generous.
    assert (killed_at_ns - last_log_ns) * 1e-9 < 3.0


def test_a_file_that_cannot_be_created_is_a_run_without_it(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The writer process cannot create the file: one error, no recorder, no process left."""
    missing = tmp_path / "no such directory" / "run.mcap"
    rec = McapRecord.open(missing, ["asekf"], Frames(), pose_period_s=0.1, flush_period_s=1.0)
    assert rec is None
    assert "run.mcap: not recorded (FileNotFoundError" in caplog.text
