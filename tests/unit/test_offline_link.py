"""One model of the link: the offline lab drives the channel's own impairer and
release order and the robot's own command gate, so every setting of a link
(loss, duplication, delay, reordering or FIFO, bandwidth) acts offline as it
does live, and the results stay deterministic for a seed."""

from __future__ import annotations

import itertools
import logging

import numpy as np
import pytest

from channel.link import Impairer, SimulatedLink, priority_of
from channel.scheduler import ReleaseQueue
from tp_common.config import LinkConfig, RunConfig, parse_config
from tp_common.model.delays import make_delay
from tp_common.trajectory import Trajectory
from tp_common.wire import BadMessages
from tp_lab.offline import (
    applied_commands,
    late_measurements,
    robot_gate,
    simulate_trajectory,
)
from tp_lab.task import run_task_offline, task_config

DT = 0.002


def _cfg(downlink: dict | None = None, uplink: dict | None = None) -> RunConfig:
    return parse_config({"channel": {"downlink": downlink or {}, "uplink": uplink or {}}})


def _link(**over: object) -> LinkConfig:
    table: dict[str, object] = {"delay": {"model": "gamma", "mean_s": 0.05, "std_s": 0.02}}
    table.update(over)
    return _cfg(downlink=table).channel.downlink


def _traj(k: int = 1500) -> Trajectory:
    commands = np.column_stack([np.full(k, 0.3), 0.5 * np.sin(np.arange(k) / 40)])
    return simulate_trajectory(commands, DT, np.random.default_rng(0))


def test_the_release_queue_orders_by_time_then_priority_then_arrival() -> None:
    q: ReleaseQueue[str] = ReleaseQueue()
    assert q.push(0.3, 1, "late")
    assert q.push(0.1, 5, "bulk")
    assert q.push(0.1, 0, "command")  # due with it, a lower priority number: first
    assert not q.push(0.1, 5, "bulk again")  # a tie in both: after the one before it
    q.push(0.2, 1, "pose")
    assert q.next_target_s() == 0.1
    assert q.pop_due(0.05) == []
    assert q.pop_due(0.1, max_n=2) == [(0.1, "command"), (0.1, "bulk")]
    assert q.pop_due(0.25) == [(0.1, "bulk again"), (0.2, "pose")]
    assert len(q) == 1 and q.pop_due(1.0) == [(0.3, "late")] and q.next_target_s() == np.inf


def test_a_simulated_link_releases_the_impairers_copies_in_time_order() -> None:
    """Loss, duplication, reordering and the bandwidth cap are all the impairer's:
    the simulated link releases exactly its targets, sorted as the scheduler would."""
    cfg = _link(
        loss={"model": "bernoulli", "prob": 0.2},
        duplicate_prob=0.3,
        bandwidth_bytes_per_s=200_000.0,
    )
    sim: SimulatedLink[tuple[str, int]] = SimulatedLink(Impairer(cfg, np.random.default_rng(4)))
    twin = Impairer(cfg, np.random.default_rng(4))
    expected = []
    for i in range(600):
        topic = "camera" if i % 3 == 0 else "pose"
        now = i * 0.005
        targets = sim.send(now, topic, 4000, (topic, i))
        assert targets == twin.admit(now, topic, 4000, priority_of(topic))
        expected += [(t, priority_of(topic), (topic, i)) for t in targets]
    out = sim.release(1.0) + sim.release(np.inf)
    assert out == [(t, item) for t, _, item in sorted(expected, key=lambda e: (e[0], e[1]))]
    assert sim.in_flight == 0
    s = sim.impairer.stats
    assert s.lost > 50 and s.duplicated > 80 and s.release.released == len(out)
    # Reordered, duplicated, and the camera frames serialised at 20 ms each.
    items = [item for _, item in out]
    assert len(items) > len(set(items))
    assert any(a[1] > b[1] for a, b in itertools.pairwise(items))
    frames = sorted(t for t, item in out if item[0] == "camera")
    assert frames[-1] > 200 * 0.02


def test_late_measurements_honour_duplication_and_fifo() -> None:
    """``duplicate_prob`` and ``reorder`` were never read offline: now a duplicating
    link delivers copies, and a FIFO one never lets a measurement overtake."""
    traj = _traj()
    rng = np.random.default_rng(1)
    dup = late_measurements(traj, _link(duplicate_prob=0.5), rng)
    seqs = [a.seq for tick in dup for a in tick]
    assert 0.35 < (len(seqs) - len(set(seqs))) / len(set(seqs)) < 0.65
    for reorder in (True, False):
        arrivals = late_measurements(traj, _link(reorder=reorder), np.random.default_rng(1))
        seqs = [a.seq for tick in arrivals for a in tick]
        overtaken = int(np.sum(np.diff(seqs) < 0))
        assert (overtaken > 50) if reorder else (overtaken == 0)
        for t, tick in enumerate(arrivals):
            assert all(a.arrival_tick == t and a.taken_tick <= t for a in tick)


def test_late_measurements_are_deterministic_for_a_seed_and_a_bare_delay_still_works() -> None:
    traj = _traj()
    cfg = _link(loss={"model": "bernoulli", "prob": 0.1}, duplicate_prob=0.2, reorder=False)
    a = late_measurements(traj, cfg, np.random.default_rng(7))
    b = late_measurements(traj, cfg, np.random.default_rng(7))
    assert [[(x.seq, x.arrival_tick) for x in t] for t in a] == [
        [(x.seq, x.arrival_tick) for x in t] for t in b
    ]
    # A bare delay model is a link with that delay alone: 50 ticks for every one.
    plain = late_measurements(traj, make_delay("constant", 0.1), np.random.default_rng(7))
    assert [len(t) for t in plain] == [0] * 50 + [1] * (len(traj.truth) - 50)
    assert all(a.arrival_tick - a.taken_tick == 50 for t in plain for a in t)


def test_the_robot_applies_its_commands_through_its_own_gate() -> None:
    """A constant uplink delay: still before the first arrival, then each tick the
    command sent 25 ticks before, through the driver's acceleration limit."""
    cfg = _cfg(uplink={"delay": {"model": "constant", "mean_s": 0.05}})
    sent = np.tile([1.0, 0.0], (200, 1))
    out, seqs = applied_commands(sent, DT, cfg.channel.uplink, np.random.default_rng(0),
                                 robot_gate(cfg))  # fmt: skip
    assert np.all(seqs[:25] == -1) and np.all(out[:25] == 0.0)
    np.testing.assert_array_equal(seqs[25:], np.arange(175))
    accel = cfg.robot.max_linear_accel_mps2
    np.testing.assert_allclose(out[25:30, 0], accel * DT * np.arange(1, 6))


def test_reordered_and_duplicated_commands_never_take_the_robot_back_to_an_older_one() -> None:
    cfg = _cfg(uplink={"delay": {"model": "gamma", "mean_s": 0.05, "std_s": 0.03},
                       "duplicate_prob": 0.3, "reorder": True})  # fmt: skip
    sent = np.column_stack([np.linspace(0, 0.5, 2000), np.zeros(2000)])
    bad = BadMessages(logging.getLogger("test"))
    gate = robot_gate(cfg, bad)
    _, seqs = applied_commands(sent, DT, cfg.channel.uplink, np.random.default_rng(2), gate)
    assert np.all(np.diff(seqs) >= 0) and seqs[-1] > 1900
    # The gate refused the overtaken and duplicated copies, and said why.
    assert bad.counts[("cmd_vel", "out of order")] > 500


def test_a_silent_uplink_trips_the_robots_watchdog_offline_as_live() -> None:
    """A link losing 99.5 % of the commands leaves gaps longer than the watchdog's
    timeout: the gate brakes the robot in them (the old offline rule drove on
    the last command that arrived)."""
    cfg = _cfg(uplink={"loss": {"model": "bernoulli", "prob": 0.995}})
    sent = np.tile([0.3, 0.0], (5000, 1))
    gate = robot_gate(cfg)
    out, seqs = applied_commands(sent, DT, cfg.channel.uplink, np.random.default_rng(0), gate)
    assert gate.watchdog_trips > 0
    braked = (seqs >= 0) & (out[:, 0] == 0.0)
    assert braked.any()


def _task_cfg(link: dict) -> RunConfig:
    cfg = parse_config({
        "operator": {"source": "move_and_wait", "settle_s": 2.5,
                     "task": {"file": "config/tasks/stop.toml"}},
        "estimator": {"run": ["measured"]},
        "channel": {"uplink": link, "downlink": link},
    })  # fmt: skip
    return task_config(cfg, "delayed", "move_and_wait")


def test_an_offline_task_over_a_reordering_duplicating_lossy_link_is_deterministic() -> None:
    link = {"delay": {"model": "gamma", "mean_s": 0.05, "std_s": 0.02}, "reorder": True,
            "duplicate_prob": 0.2, "loss": {"model": "bernoulli", "prob": 0.1}}  # fmt: skip
    a = run_task_offline(_task_cfg(link), np.random.default_rng(3))
    b = run_task_offline(_task_cfg(link), np.random.default_rng(3))
    np.testing.assert_array_equal(a.truth, b.truth)
    assert a.metrics == b.metrics and a.metrics["completed"] == 1.0
    plain = run_task_offline(
        _task_cfg({**link, "duplicate_prob": 0.0}), np.random.default_rng(3)
    ).metrics
    assert plain != a.metrics  # duplication is read offline: it changes the run


@pytest.mark.parametrize("reorder", [True, False])
def test_fifo_holds_offline_for_every_topic_of_the_link(reorder: bool) -> None:
    sim: SimulatedLink[int] = SimulatedLink(
        Impairer(_link(reorder=reorder), np.random.default_rng(9))
    )
    for i in range(1000):
        sim.send(i * 0.001, "pose", 80, i)
    order = [i for _, i in sim.release(np.inf)]
    assert (order != sorted(order)) == reorder
