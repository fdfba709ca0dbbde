"""The operator's parts on their own: the command timeline of the round-trip
compensation, the waypoint and keyboard sources."""

from __future__ import annotations

import math
import os
import pty
import time
from pathlib import Path

import numpy as np
import pytest

from estimator import motion
from operator_site.roundtrip import MEDIAN_EVERY, MIN_ECHOES, CommandTimeline
from operator_site.sources import KeyboardSource, WaypointSource, read_waypoints
from tp_common.config import ConfigError, load_config
from tp_common.model.delays import ConstantDelay
from tp_common.model.drive import DriveLimiter

DT = 0.002


def _robot_applies(sent: np.ndarray, delay_ticks: int, robot: object) -> np.ndarray:
    """What the robot's driver does with commands arriving ``delay_ticks`` late."""
    limiter = DriveLimiter(robot)  # type: ignore[arg-type]
    out = np.zeros_like(sent)
    for t in range(len(sent)):
        target = sent[t - delay_ticks] if t >= delay_ticks else (0.0, 0.0)
        out[t] = limiter.step(*target, DT)
    return out


def test_timeline_predicts_what_the_robot_applies_and_where_a_command_lands() -> None:
    cfg = load_config(None)
    d = 50
    # A step in speed faster than the robot may accelerate, then a turn.
    sent = np.zeros((1500, 2))
    sent[100:700, 0] = 0.4
    sent[700:1200, 1] = 0.5
    applied = _robot_applies(sent, d, cfg.robot)
    truth = np.zeros((len(sent) + 1, 3))
    for t, u in enumerate(applied):
        truth[t + 1] = motion.step(truth[t], u, DT)
    tl = CommandTimeline(cfg.robot, DT, ConstantDelay(d * DT))
    worst = 0.0
    for t, u in enumerate(sent):
        tl.sent(t, t, 0, (float(u[0]), float(u[1])))
        np.testing.assert_allclose(tl.applied(t), applied[t], atol=1e-12)
        if t + d < len(sent):
            # The command sent in t first acts in tick t + d, from truth[t + d].
            landing = tl.landing(truth[t + 1])
            worst = max(worst, float(np.hypot(*(landing[:2] - truth[t + d, :2]))))
    assert worst < 1e-9


def test_timeline_learns_the_uplink_delay_from_cmd_seq_echoes() -> None:
    cfg = load_config(None)
    tl = CommandTimeline(cfg.robot, DT, ConstantDelay(0.0))
    assert tl.delay_ticks == 0
    t_ns = 1_000_000_000
    for seq in range(MIN_ECHOES + MEDIAN_EVERY):
        tl.sent(seq, seq, t_ns + seq * 2_000_000, (0.1, 0.0))
    for seq in range(MIN_ECHOES + MEDIAN_EVERY):
        # Applied 80 ms after it was sent; a second pose with the same cmd_seq is no echo.
        assert tl.echo(seq, t_ns + seq * 2_000_000 + 80_000_000) == pytest.approx(0.08)
        assert tl.echo(seq, t_ns + seq * 2_000_000 + 82_000_000) is None
    assert tl.echo(10_000, t_ns) is None  # never sent: no echo
    assert tl.delay_ticks == 40


def test_waypoint_source_reaches_every_waypoint_closed_loop() -> None:
    cfg = load_config(None)
    pts = np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    src = WaypointSource(pts, 0.3, 0.5, 0.05, 2.0, 1.0)
    limiter = DriveLimiter(cfg.robot)
    x = np.zeros(3)
    closest = [math.inf] * len(pts)
    for _ in range(round(60 / DT)):
        if src.done:
            break
        u = limiter.step(*src.next(x), DT)
        x = motion.step(x, np.array(u), DT)
        for i, p in enumerate(pts):
            closest[i] = min(closest[i], float(np.hypot(*(x[:2] - p))))
    assert src.done
    assert max(closest) <= 0.05
    assert src.next(x) == (0.0, 0.0)


def test_waypoint_file_errors_name_row_and_column(tmp_path: Path) -> None:
    good = tmp_path / "good.csv"
    good.write_text("x,y\n1.0,0.0\n1.0,1.0\n")
    np.testing.assert_allclose(read_waypoints(good), [[1.0, 0.0], [1.0, 1.0]])
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y\n1.0,0.0\n1.0,abc\n")
    with pytest.raises(ConfigError, match="row 3, column y"):
        read_waypoints(bad)
    nocol = tmp_path / "nocol.csv"
    nocol.write_text("x,z\n1,2\n")
    with pytest.raises(ConfigError, match="no column 'y'"):
        read_waypoints(nocol)
    with pytest.raises(ConfigError, match=r"operator\.waypoints\.file"):
        read_waypoints(tmp_path / "missing.csv")


def test_keyboard_source_keys_of_teleop_twist_keyboard() -> None:
    master, slave = pty.openpty()
    term = os.fdopen(slave, "r")
    try:
        kb = KeyboardSource(0.2, 0.4, 0.5, 0.5, terminal=term)  # type: ignore[arg-type]

        def after(keys: bytes) -> tuple[float, float]:
            n = kb.keys + len(keys)
            os.write(master, keys)
            deadline = time.monotonic() + 5
            while kb.keys < n and time.monotonic() < deadline:
                time.sleep(0.01)
            return kb.next(np.zeros(3))

        assert kb.next(np.zeros(3)) == (0.0, 0.0)
        assert after(b"i") == pytest.approx((0.2, 0.0))
        assert after(b"j") == pytest.approx((0.0, 0.4))
        assert after(b"o") == pytest.approx((0.2, -0.4))
        assert after(b"k") == (0.0, 0.0)
        assert after(b"qi") == pytest.approx((0.22, 0.0))
        assert after(b",") == pytest.approx((-0.22, 0.0))
        assert after(b" ") == (0.0, 0.0)  # any other key stops
        for _ in range(20):
            after(b"q")
        assert after(b"u") == pytest.approx((0.5, 0.5))  # never beyond the robot's limits
        kb.close()
    finally:
        term.close()
        os.close(master)


def test_timeline_takes_a_measured_delay_until_echoes_come() -> None:
    """A ROS 2 robot echoes no cmd_seq: a measured delay replaces the configured one, and
    echoes, once enough are heard, take over again."""
    cfg = load_config(None)
    tl = CommandTimeline(cfg.robot, DT, ConstantDelay(0.0))
    tl.assume(0.1)
    assert tl.delay_ticks == 50
    tl.assume(float("nan"))  # nothing measured yet: no change
    assert tl.delay_ticks == 50
    t_ns = 1_000_000_000
    for seq in range(MIN_ECHOES + MEDIAN_EVERY):
        tl.sent(seq, seq, t_ns + seq * 2_000_000, (0.1, 0.0))
        tl.echo(seq, t_ns + seq * 2_000_000 + 80_000_000)
    assert tl.delay_ticks == 40
    tl.assume(0.1)
    assert tl.delay_ticks == 40


def test_the_truth_record_built_a_chunk_at_a_time_is_the_whole_one_sorted() -> None:
    """``OperatorLoop.truth_record`` converts only the rows new since its last
    call (the snapshots of metrics.json): it must equal the record of all rows
    sorted by stamp, whatever the chunks and their order."""
    from operator_site.loop import _TruthArrays

    rng = np.random.default_rng(5)
    rows: list[tuple[int, float, float, float, int, str, int]] = []
    arrays = _TruthArrays()
    stamp = 10**18
    for chunk in range(40):
        n = int(rng.integers(0, 30))
        late = chunk % 7 == 3  # a batch stamped before the newest already kept
        for k in range(n):
            stamp += int(rng.integers(1, 3_000_000))
            s = stamp - 50_000_000 if late else stamp
            session = "a" if chunk < 20 else "b"
            rows.append((s, *rng.normal(size=3).tolist(), chunk, session, chunk * 100 + k))
        got = arrays.update(rows)
        want = sorted(rows, key=lambda r: r[0])
        np.testing.assert_array_equal(got.stamp_ns, [r[0] for r in want])
        np.testing.assert_array_equal(got.pose, np.array([r[1:4] for r in want]).reshape(-1, 3))
        np.testing.assert_array_equal(got.cmd_seq, [r[4] for r in want])
        np.testing.assert_array_equal(got.session, [0 if r[5] == "a" else 1 for r in want])
        np.testing.assert_array_equal(got.step, [r[6] for r in want])
