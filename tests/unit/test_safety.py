"""The command gate keeps the simulated robot safe: watchdog, limits, ordering, refusal."""

from __future__ import annotations

import logging
import math
import tracemalloc
from collections.abc import Iterator

import numpy as np
import pytest

from remote_site.safety import MAX_SENDERS, CommandGate
from remote_site.sim import RobotSim
from tp_common.config import RobotConfig, load_config
from tp_common.wire import BadMessages, CmdVel, EStop

DT = 1.0 / 500.0
WATCHDOG_S = 0.25
SECOND_NS = 1_000_000_000
#: A wall clock reading for the e-stop tests (ns).
NOW_NS = 1_800_000_000 * SECOND_NS


@pytest.fixture
def robot() -> RobotConfig:
    return load_config().robot


@pytest.fixture
def sim(robot: RobotConfig) -> Iterator[RobotSim]:
    s = RobotSim(robot, DT)
    yield s
    s.close()


def _gate(robot: RobotConfig) -> tuple[CommandGate, BadMessages]:
    bad = BadMessages(logging.getLogger("test"))
    return CommandGate(robot, WATCHDOG_S, bad), bad


def test_watchdog_stops_a_moving_robot(robot: RobotConfig, sim: RobotSim) -> None:
    gate, _ = _gate(robot)
    t = 0.0
    seq = 0
    # Drive at 0.4 m/s for 1.5 s, a command every tick.
    while t < 1.5:
        gate.offer(CmdVel(seq, 0, 0.4, 0.0, "op"), t)
        m = gate.output(t, DT)
        sim.step(m.linear_mps, m.angular_radps)
        seq += 1
        t += DT
    assert m.linear_mps == pytest.approx(0.4)
    # The link dies: no more commands.
    last_cmd_t = t
    braking_s = 0.4 / robot.max_linear_accel_mps2
    x_prev = sim.pose()[0]
    stopped_at = math.inf
    while t < last_cmd_t + 2.0:
        m = gate.output(t, DT)
        sim.step(m.linear_mps, m.angular_radps)
        x = sim.pose()[0]
        if abs(x - x_prev) / DT < 1e-3 and stopped_at == math.inf:
            stopped_at = t
        x_prev = x
        t += DT
    assert gate.stopped_by_watchdog and gate.watchdog_trips == 1
    # Stopped within the watchdog timeout plus the braking time (and a little
    # for the wheels' own response).
    assert stopped_at - last_cmd_t <= WATCHDOG_S + braking_s + 0.1
    assert stopped_at - last_cmd_t >= WATCHDOG_S  # it did not stop before the timeout


@pytest.mark.parametrize(
    ("last", "ended"),
    [((0.0, 0.0, True), True), ((0.0, 0.0, False), False), ((0.3, 0.0, True), False)],
)
def test_an_ended_session_brakes_the_same_and_is_counted_apart(
    robot: RobotConfig, last: tuple[float, float, bool], ended: bool
) -> None:
    """The operator's last commands, zeros marked ``end``, then silence: the
    robot holds still exactly as for a lost link, and counts it as a session's
    end, not a watchdog trip. Unmarked zeros, or a moving command marked as an
    end, are a trip."""
    gate, _ = _gate(robot)
    t, seq = 0.0, 0
    while t < 0.5:
        gate.offer(CmdVel(seq, 0, 0.4, 0.0, "op"), t)
        gate.output(t, DT)
        seq, t = seq + 1, t + DT
    v, w, end = last
    for _ in range(3):
        gate.offer(CmdVel(seq, 0, v, w, "op", end), t)
        gate.output(t, DT)
        seq, t = seq + 1, t + DT
    speeds = []
    while t < 2.5:
        m = gate.output(t, DT)
        speeds.append(abs(m.linear_mps))
        t += DT
    assert speeds[-1] == 0.0 and gate.stopped_by_watchdog
    assert (gate.sessions_ended, gate.watchdog_trips) == ((1, 0) if ended else (0, 1))


def test_absurd_and_out_of_order_commands_never_move_it(robot: RobotConfig) -> None:
    gate, bad = _gate(robot)
    assert not gate.offer(CmdVel(0, 0, 1000.0, 0.0, "op"), 0.0)
    assert not gate.offer(CmdVel(1, 0, 0.0, -500.0, "op"), 0.0)
    assert gate.output(0.0, DT).linear_mps == 0.0
    assert gate.offer(CmdVel(10, 0, 0.3, 0.0, "op"), 0.0)
    assert not gate.offer(CmdVel(9, 0, -0.3, 0.0, "op"), 0.001)  # overtaken on the link
    assert not gate.offer(CmdVel(10, 0, -0.3, 0.0, "op"), 0.001)  # duplicate
    for k in range(1000):
        m = gate.output(k * DT, DT)
        assert m.linear_mps >= 0.0 and m.cmd_seq == 10
    assert bad.summary() == {"cmd_vel: absurd speed": 2, "cmd_vel: out of order": 2}


def test_a_restarted_operator_is_obeyed_at_once(robot: RobotConfig) -> None:
    gate, _ = _gate(robot)
    assert gate.offer(CmdVel(5000, 0, 0.3, 0.0, "op-old"), 0.0)
    assert gate.offer(CmdVel(0, 0, -0.2, 0.0, "op-new"), 0.01)
    assert gate.output(0.01, DT).cmd_seq == 0


def test_speed_and_acceleration_limits_hold(robot: RobotConfig) -> None:
    gate, _ = _gate(robot)
    prev_v = prev_w = 0.0
    for k in range(2000):
        t = k * DT
        sign = 1.0 if (k // 400) % 2 == 0 else -1.0
        gate.offer(CmdVel(k, 0, sign * 50.0, -sign * 20.0, "op"), t)
        m = gate.output(t, DT)
        assert abs(m.linear_mps) <= robot.max_linear_mps + 1e-12
        assert abs(m.angular_radps) <= robot.max_angular_radps + 1e-12
        assert abs(m.linear_mps - prev_v) <= robot.max_linear_accel_mps2 * DT + 1e-12
        assert abs(m.angular_radps - prev_w) <= robot.max_angular_accel_radps2 * DT + 1e-12
        prev_v, prev_w = m.linear_mps, m.angular_radps
    assert max(abs(prev_v), 0.0) > 0.0  # it did move


def test_nothing_received_means_standing_still(robot: RobotConfig) -> None:
    gate, _ = _gate(robot)
    for k in range(100):
        m = gate.output(k * DT, DT)
        assert (m.linear_mps, m.angular_radps, m.cmd_seq) == (0.0, 0.0, -1)


def test_estop_latches_until_cleared(robot: RobotConfig) -> None:
    gate, _ = _gate(robot)
    t, seq = 0.0, 0
    for _ in range(500):
        gate.offer(CmdVel(seq, NOW_NS, 0.4, 0.0, "op"), t)
        gate.output(t, DT)
        seq, t = seq + 1, t + DT
    assert gate.estop(EStop(0, NOW_NS, True, "op"), NOW_NS)
    for _ in range(500):  # commands keep coming: the latch holds
        gate.offer(CmdVel(seq, NOW_NS, 0.4, 0.0, "op"), t)
        m = gate.output(t, DT)
        seq, t = seq + 1, t + DT
    assert m.linear_mps == 0.0 and gate.estopped
    assert gate.estop(EStop(1, NOW_NS + 1, False, "op"), NOW_NS)
    assert gate.output(t, DT).linear_mps == 0.0  # clearing alone does not resume motion
    gate.offer(CmdVel(seq, NOW_NS + 2, 0.4, 0.0, "op"), t)
    assert gate.output(t, DT).linear_mps > 0.0
    assert gate.estop_engagements == 1


def _latched_gate(robot: RobotConfig, max_age_s: float = 1.0) -> tuple[CommandGate, BadMessages]:
    bad = BadMessages(logging.getLogger("test"))
    gate = CommandGate(robot, WATCHDOG_S, bad, max_command_age_s=max_age_s)
    assert gate.estop(EStop(10, NOW_NS, True, "op"), NOW_NS)
    return gate, bad


def test_a_clear_overtaken_by_its_engage_releases_nothing(robot: RobotConfig) -> None:
    """The operator sends CLEAR then ENGAGE; the link delivers ENGAGE first."""
    gate, bad = _latched_gate(robot)
    assert gate.estop(EStop(12, NOW_NS + 2_000_000, True, "op"), NOW_NS + 3_000_000)
    assert not gate.estop(EStop(11, NOW_NS + 1_000_000, False, "op"), NOW_NS + 4_000_000)
    assert gate.estopped
    assert bad.summary() == {"estop: clear out of order": 1}


def test_a_replayed_clear_releases_nothing(robot: RobotConfig) -> None:
    gate, bad = _latched_gate(robot)
    assert gate.estop(EStop(11, NOW_NS + 1, False, "op"), NOW_NS + 1)
    assert not gate.estopped
    assert gate.estop(EStop(12, NOW_NS + 2, True, "op"), NOW_NS + 2)
    # The old CLEAR again, at once (seq) and much later (age), and from a sender
    # id the robot has never seen (a replay cannot pass for a new sender's).
    assert not gate.estop(EStop(11, NOW_NS + 1, False, "op"), NOW_NS + 3)
    assert not gate.estop(EStop(11, NOW_NS + 1, False, "op"), NOW_NS + 5 * SECOND_NS)
    assert not gate.estop(EStop(11, NOW_NS + 1, False, "other"), NOW_NS + 3)
    assert gate.estopped
    assert bad.summary() == {
        "estop: clear older than an engage": 1,
        "estop: clear out of order": 1,
        "estop: stale clear": 1,
    }


def test_an_engage_always_latches(robot: RobotConfig) -> None:
    """Stale, overtaken or from a sender with a lower seq: a stop is a stop."""
    gate, _ = _latched_gate(robot)
    assert gate.estop(EStop(11, NOW_NS + 1, False, "op"), NOW_NS + 1)
    assert gate.estop(EStop(3, NOW_NS - 60 * SECOND_NS, True, "op"), NOW_NS + 2)
    assert gate.estopped
    assert gate.estop(EStop(12, NOW_NS + 3, False, "op"), NOW_NS + 3)
    assert not gate.estopped
    assert gate.estop(EStop(0, NOW_NS + 4, True, ""), NOW_NS + 4)
    assert gate.estopped and gate.estop_engagements == 3


def test_a_clear_must_be_newer_than_every_engage(robot: RobotConfig) -> None:
    gate, bad = _latched_gate(robot)  # "op" engaged at NOW_NS
    assert gate.estop(EStop(0, NOW_NS + 5_000, True, "safety-monitor"), NOW_NS + 5_000)
    # Newer than op's own engage, older than the monitor's: still latched.
    assert not gate.estop(EStop(11, NOW_NS + 4_000, False, "op"), NOW_NS + 6_000)
    assert gate.estopped
    # Newer than both.
    assert gate.estop(EStop(12, NOW_NS + 6_000, False, "op"), NOW_NS + 7_000)
    assert not gate.estopped
    assert bad.summary() == {"estop: clear older than an engage": 1}


def test_a_clear_that_cannot_be_checked_keeps_the_latch(robot: RobotConfig) -> None:
    gate, bad = _latched_gate(robot)
    assert not gate.estop(EStop(11, NOW_NS, False, "op"), None)  # no wall clock
    assert not gate.estop(EStop(12, NOW_NS + 5 * SECOND_NS, False, "op"), NOW_NS)  # future
    assert not gate.estop(EStop(13, NOW_NS - 2 * SECOND_NS, False, "op"), NOW_NS)  # stale
    assert gate.estopped
    assert bad.summary() == {
        "estop: clear without a clock to check it": 1,
        "estop: clear stamped in the future": 1,
        "estop: stale clear": 1,
    }
    # With the age check off (unsynchronised clocks) the order alone decides.
    off, _ = _latched_gate(robot, max_age_s=0.0)
    assert not off.estop(EStop(9, NOW_NS + 1, False, "op"), None)
    assert off.estop(EStop(11, NOW_NS + 1, False, "op"), None)
    assert not off.estopped


def test_commands_sent_while_latched_do_not_move_it_after_the_clear(robot: RobotConfig) -> None:
    gate, bad = _latched_gate(robot)
    sent_latched = CmdVel(0, NOW_NS + 1_000, 0.4, 0.0, "op")
    assert gate.estop(EStop(11, NOW_NS + 2_000, False, "op"), NOW_NS + 2_000)
    assert not gate.offer(sent_latched, 0.0, NOW_NS + 3_000)  # overtaken by the clear
    assert gate.output(0.0, DT).linear_mps == 0.0
    assert gate.offer(CmdVel(1, NOW_NS + 4_000, 0.4, 0.0, "op"), 0.0, NOW_NS + 4_000)
    assert gate.output(0.0, DT).linear_mps > 0.0
    assert bad.summary() == {"cmd_vel: sent while e-stopped": 1}


def test_estop_rules_hold_through_any_reordering(robot: RobotConfig) -> None:
    """Random ENGAGE/CLEAR sequences from two senders, delivered shuffled, with
    duplicates and replays: every ENGAGE latches, the robot is released only by
    a CLEAR newer than every ENGAGE delivered since the last release, and it
    ends latched whenever the newest message sent is an ENGAGE."""
    rng = np.random.default_rng(7)
    for _ in range(300):
        bad = BadMessages(logging.getLogger("test"))
        gate = CommandGate(robot, WATCHDOG_S, bad, max_command_age_s=1.0)
        sent: list[EStop] = []
        seqs = {"a": 0, "b": 0}
        for k in range(int(rng.integers(1, 12))):
            who = "a" if rng.random() < 0.7 else "b"
            sent.append(EStop(seqs[who], NOW_NS + k * 1_000_000, bool(rng.random() < 0.5), who))
            seqs[who] += 1
        order = list(rng.permutation(len(sent)))
        order += list(rng.choice(len(sent), size=int(rng.integers(0, 4))))  # dups, replays
        engages: list[EStop] = []
        for i in order:
            e = sent[i]
            was = gate.estopped
            gate.estop(e, NOW_NS + 20_000_000)
            if e.engage:
                engages.append(e)
                assert gate.estopped
            elif was and not gate.estopped:
                for g in engages:  # it may release only if newer than each that holds
                    newer = e.seq > g.seq if g.sender == e.sender else e.stamp_ns > g.stamp_ns
                    assert newer, (sent, order)
                engages.clear()
        newest = sent[-1]
        if newest.engage:
            assert gate.estopped, (sent, order)


def test_per_sender_state_stays_bounded(robot: RobotConfig) -> None:
    """Floods of 10k sender ids (commands, CLEARs, ENGAGEs; 150 times the
    :data:`MAX_SENDERS` kept) leave memory bounded, and forgetting senders never
    releases the latch."""
    gate, _ = _gate(robot)
    n = 10_000
    tracemalloc.start()
    try:
        for k in range(2_000):  # warm up the allocator and the maps
            gate.offer(CmdVel(k, NOW_NS, 0.1, 0.0, f"warm-{k}"), 0.0)
            gate.estop(EStop(k, NOW_NS, False, f"warm-{k}"), NOW_NS)
        before, _ = tracemalloc.get_traced_memory()
        for k in range(n):
            gate.offer(CmdVel(k, NOW_NS, 0.1, 0.0, f"cmd-{k}"), 0.0)
            gate.estop(EStop(k, NOW_NS, False, f"clear-{k}"), NOW_NS)
            gate.estop(EStop(k, NOW_NS + k, True, f"engage-{k}"), NOW_NS)
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert gate.senders_tracked <= 3 * MAX_SENDERS
    # Bounded, the traced memory moves by about 20 kB either way; kept per sender
    # (even one small int each, 28 B), it grows by 280 kB or more (~4 MB unbounded).
    assert after - before < 64 * 1024, after - before
    # Most holders were forgotten; a CLEAR older than any of them still releases nothing.
    assert gate.estopped
    assert not gate.estop(EStop(1, NOW_NS + n // 2, False, "op"), NOW_NS)
    assert gate.estopped
    assert gate.estop(EStop(2, NOW_NS + n, False, "op"), NOW_NS)
    assert not gate.estopped


def test_a_robot_that_starts_latched_is_released_only_by_a_clear_after_its_start(
    robot: RobotConfig,
) -> None:
    """``hold_since``: the latch of a restarted robot. No CLEAR stamped before the
    restart (a replay, one delayed by the link, one of a sender the new process
    has never seen) releases it; a fresh CLEAR stamped after the start does."""
    gate, bad = _gate_with_age(robot)
    gate.hold_since(NOW_NS)
    assert gate.estopped and gate.estop_engagements == 1
    for k, stamp in enumerate((NOW_NS - 500_000_000, NOW_NS - 1, NOW_NS)):
        assert not gate.estop(EStop(100 + k, stamp, False, "op"), NOW_NS + 1_000)
    assert gate.offer(CmdVel(0, NOW_NS + 2_000, 0.4, 0.0, "op"), 0.0, NOW_NS + 2_000)
    assert gate.output(0.0, DT).linear_mps == 0.0
    assert gate.estopped
    assert bad.summary() == {"estop: clear older than an engage": 3}
    assert gate.estop(EStop(0, NOW_NS + 3_000, False, "op2"), NOW_NS + 3_000)
    assert not gate.estopped


def _gate_with_age(
    robot: RobotConfig, saved: list[bool] | None = None
) -> tuple[CommandGate, BadMessages]:
    bad = BadMessages(logging.getLogger("test"))
    on_latch = None if saved is None else saved.append
    return CommandGate(robot, WATCHDOG_S, bad, 1.0, on_latch=on_latch), bad


def test_every_change_of_the_latch_is_saved_and_nothing_else(robot: RobotConfig) -> None:
    saved: list[bool] = []
    gate, _ = _gate_with_age(robot, saved)
    gate.estop(EStop(0, NOW_NS, True, "op"), NOW_NS)
    gate.estop(EStop(1, NOW_NS + 1, True, "op"), NOW_NS + 1)  # already latched
    gate.estop(EStop(0, NOW_NS - 1, False, "op"), NOW_NS + 2)  # refused
    gate.estop(EStop(2, NOW_NS + 3, False, "op"), NOW_NS + 3)
    gate.hold_since(NOW_NS + 4)
    assert saved == [True, False, True]


def test_a_command_stamped_in_the_future_is_dropped_and_counted(robot: RobotConfig) -> None:
    """A stamp 1e18 ns ahead once drove the robot; one 10 s ahead, sent while the
    robot was latched, survived the CLEAR (it was "newer" than it)."""
    gate, bad = _gate_with_age(robot)
    for seq, ahead_ns in enumerate((10**18, 10 * SECOND_NS, 1_000_000_001)):
        assert not gate.offer(CmdVel(seq, NOW_NS + ahead_ns, 0.4, 0.0, "op"), 0.0, NOW_NS)
    assert gate.output(0.0, DT).linear_mps == 0.0
    assert bad.summary() == {"cmd_vel: stamped in the future": 3}
    # Within the bound (clocks synchronised to well under a second) it drives.
    assert gate.offer(CmdVel(9, NOW_NS + 900_000_000, 0.4, 0.0, "op"), 0.0, NOW_NS)
    assert gate.output(0.0, DT).linear_mps > 0.0
    # Latched, then commands from 10 s ahead, then a CLEAR: they do not resume motion.
    gate.estop(EStop(0, NOW_NS, True, "op"), NOW_NS)
    assert not gate.offer(CmdVel(10, NOW_NS + 10 * SECOND_NS, 0.4, 0.0, "op"), 0.0, NOW_NS)
    assert gate.estop(EStop(1, NOW_NS + 1, False, "op"), NOW_NS + 1)
    assert gate.output(0.0, DT).linear_mps == 0.0


def test_an_estop_and_its_clear_are_no_watchdog_trip(robot: RobotConfig) -> None:
    """The normal procedure (drive, e-stop, clear, drive) must not look like a fault."""
    gate, _ = _gate_with_age(robot)
    t, seq = 0.0, 0

    def drive(seconds: float, stamp_ns: int) -> None:
        nonlocal t, seq
        for _ in range(round(seconds / DT)):
            gate.offer(CmdVel(seq, stamp_ns, 0.3, 0.0, "op"), t, stamp_ns)
            gate.output(t, DT)
            seq, t = seq + 1, t + DT

    drive(0.5, NOW_NS)
    gate.estop(EStop(0, NOW_NS, True, "op"), NOW_NS)
    for _ in range(round(1.0 / DT)):  # latched for a second, no commands
        gate.output(t, DT)
        t += DT
    gate.estop(EStop(1, NOW_NS + 1, False, "op"), NOW_NS + 1)
    for _ in range(round(1.0 / DT)):  # cleared; the operator takes a second to drive
        gate.output(t, DT)
        t += DT
    drive(0.5, NOW_NS + 2)
    assert gate.watchdog_trips == 0
    # The watchdog still counts a link that dies while driving.
    for _ in range(round(1.0 / DT)):
        gate.output(t, DT)
        t += DT
    assert gate.watchdog_trips == 1
