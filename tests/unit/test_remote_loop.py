"""The robot's loop without a network: commands offered to its gate, synthetic
times in, the messages it would send out."""

from __future__ import annotations

import ast
import dataclasses
import itertools
import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

import remote_site.loop
from remote_site.loop import SECTIONS, Outbox, RemoteLoop, make_sim
from remote_site.safety import CommandGate
from tp_common.config import RemoteConfig, RunConfig, load_config
from tp_common.wire import (
    BadMessages,
    CmdVel,
    EStop,
    decode_remote_stats,
    encode_remote_stats,
)

pytestmark = pytest.mark.unit

#: Monotonic time of the first step (s) and the wall clock then (ns).
T0_S = 1000.0
T0_NS = 1_800_000_000 * 1_000_000_000
#: Steps between two commands: 20 Hz, well within the watchdog's 0.25 s.
CMD_EVERY = 25


@dataclass
class FakePacing:
    """The pacing figures the statistics report, given."""

    deadline_misses: int = 0
    percentiles_ms: tuple[float, float] = (0.0, 0.0)

    def recent_percentiles_ms(
        self, n: int, q: tuple[float, ...] = (50.0, 99.0)
    ) -> tuple[float, ...]:
        return self.percentiles_ms

    def summary(self) -> str:
        return "fake pacing"


@dataclass
class FakeCamera:
    """A camera's counters, with no renderer process behind them."""

    frames: int = 0
    skipped: int = 0


class Robot:
    """A loop with its simulation and gate, driven on a synthetic clock."""

    def __init__(
        self,
        cfg: RunConfig,
        remote: RemoteConfig,
        *,
        pacing: FakePacing | None = None,
        camera: FakeCamera | None = None,
        perf_ns: Callable[[], int] = time.perf_counter_ns,
        cpu_s: Callable[[], float] = time.process_time,
    ) -> None:
        self.remote = remote
        self.sim = make_sim(cfg.robot, remote)
        self.bad = BadMessages(logging.getLogger("test"))
        self.gate = CommandGate(
            cfg.robot, remote.watchdog_timeout_s, self.bad, remote.max_command_age_s
        )
        self.loop = RemoteLoop(
            cfg.robot,
            remote,
            self.sim,
            self.gate,
            self.bad,
            pacing or FakePacing(),
            camera=camera,
            perf_ns=perf_ns,
            cpu_s=cpu_s,
        )
        self.ticks = 0
        self.seq = 0

    @property
    def now_s(self) -> float:
        return T0_S + self.ticks * self.remote.dt_s

    @property
    def wall_ns(self) -> int:
        return T0_NS + round(self.ticks * self.remote.dt_s * 1e9)

    def command(self, linear: float, angular: float = 0.0) -> int:
        """Offer a command stamped now, as the node's subscriber does; its seq."""
        seq, self.seq = self.seq, self.seq + 1
        cmd = CmdVel(seq, self.wall_ns, linear, angular, "test-operator")
        self.gate.offer(cmd, self.now_s, self.wall_ns)
        return seq

    def run(self, seconds: float, cmd: tuple[float, float] | None = None) -> list[Outbox]:
        """Tick for ``seconds``, offering ``cmd`` at 20 Hz if given."""
        outs = []
        for i in range(round(seconds * self.remote.rate_hz)):
            if cmd is not None and i % CMD_EVERY == 0:
                self.command(*cmd)
            outs.append(self.loop.tick(self.now_s, self.wall_ns))
            self.ticks += 1
        return outs


@pytest.fixture(scope="module")
def cfg() -> RunConfig:
    return load_config()


@pytest.fixture
def remote(cfg: RunConfig) -> RemoteConfig:
    """The configured robot with its camera off (the camera is a process), on the
    ideal plant: these tests are of the loop, whose figures (distance driven,
    odometry against truth) assume wheels that do what they are told;
    tests/unit/test_plant.py is the plant's."""
    return dataclasses.replace(cfg.remote, camera_rate_hz=0.0, plant="ideal")


@pytest.fixture
def robot(cfg: RunConfig, remote: RemoteConfig) -> Iterator[Robot]:
    r = Robot(cfg, remote)
    yield r
    r.sim.close()


def test_the_robot_drives_and_turns_as_commanded(robot: Robot) -> None:
    robot.run(2.0, (0.3, 0.0))
    x, y, yaw = robot.sim.pose()
    # 0.3 m/s for 2 s, less the 0.15 s ramp at 2 m/s^2.
    assert x == pytest.approx(0.3 * 2.0 - 0.3 * 0.15 / 2, abs=0.02)
    assert abs(y) < 0.01 and abs(yaw) < 0.02
    robot.run(2.0, (0.0, 0.5))
    # 0.5 rad/s for 2 s, less the 1 s ramp at 0.5 rad/s^2.
    assert math.remainder(robot.sim.pose()[2] - yaw, math.tau) == pytest.approx(0.75, abs=0.05)


def test_pose_and_truth_go_out_every_step_with_the_applied_cmd_seq(robot: Robot) -> None:
    idle = robot.run(0.1)
    outs = robot.run(0.5, (0.2, 0.0))
    rc = robot.remote
    for i, out in enumerate(idle + outs):
        step = i + 1
        stamp = T0_NS + round(i * rc.dt_s * 1e9)
        for p in (out.truth, out.pose):
            assert (p.seq, p.step, p.stamp_ns) == (step, step, stamp)
        assert out.truth.cov is None
        assert out.pose.cov == (rc.pose_noise_var_m2, 0, 0, 0, rc.pose_noise_var_m2, 0,
                                0, 0, rc.yaw_noise_var_rad2)  # fmt: skip
        # Motion-capture noise: about 2 mm.
        assert math.hypot(out.pose.x - out.truth.x, out.pose.y - out.truth.y) < 0.015
    assert {o.truth.cmd_seq for o in idle} == {-1}
    # The truth goes out in batches at truth_rate_hz, each with every step since
    # the last: all of them, once, in order.
    every = round(rc.rate_hz / rc.truth_rate_hz)
    batches = [(i, o.truth_batch) for i, o in enumerate(idle + outs) if o.truth_batch]
    assert [i + 1 for i, _ in batches] == list(range(every, len(idle + outs) + 1, every))
    sent = [p for _, b in batches for p in b]
    assert sent == [o.truth for o in (idle + outs)[: len(sent)]]
    # A command offered before a step is the one that step applies, until the next.
    assert [o.pose.cmd_seq for o in outs] == [i // CMD_EVERY for i in range(len(outs))]


def test_odometry_goes_out_at_its_rate_and_follows_the_robot(
    cfg: RunConfig, remote: RemoteConfig
) -> None:
    r = Robot(cfg, dataclasses.replace(remote, odom_rate_hz=100.0))
    try:
        outs = r.run(1.0, (0.3, 0.0))
    finally:
        r.sim.close()
    odoms = [o.odom for o in outs if o.odom is not None]
    assert [m.step for m in odoms] == list(range(5, 501, 5))
    assert all(m.seq == m.step and m.stamp_ns == o.truth.stamp_ns
               for o in outs if (m := o.odom) is not None)  # fmt: skip
    assert r.loop.odom_sent == 100 and outs[-1].stats is not None
    assert outs[-1].stats.odom_sent == 100
    last, truth = odoms[-1], outs[-1].truth
    assert last.x > 0.2 and math.hypot(last.x - truth.x, last.y - truth.y) < 0.01
    assert last.wheel_left == pytest.approx(0.3 / cfg.robot.wheel_radius_m, rel=0.05)


def test_stats_go_out_once_a_second_with_the_counters(cfg: RunConfig, remote: RemoteConfig) -> None:
    perf = iter(range(0, 10**12, 1000))  # every reading 1 µs after the last
    r = Robot(
        cfg,
        remote,
        pacing=FakePacing(3, (0.02, 0.4)),
        perf_ns=lambda: next(perf),
        cpu_s=lambda: 0.25 * (r.now_s - T0_S),  # a quarter of a core
    )
    try:
        outs = r.run(0.5, (0.3, 0.0))  # then silence: the watchdog trips at 0.7 s
        r.gate.offer(CmdVel(99, r.wall_ns, 1e3, 0.0, "x"), r.now_s, r.wall_ns)  # absurd
        r.gate.offer(CmdVel(98, T0_NS - 10**10, 0.1, 0.0, "x"), r.now_s, r.wall_ns)  # stale
        outs += r.run(1.5)
        r.gate.estop(EStop(0, r.wall_ns, True, "test-operator"), r.wall_ns)
        outs += r.run(1.0)
    finally:
        r.sim.close()
    stats = [(i + 1, o.stats) for i, o in enumerate(outs) if o.stats is not None]
    assert [step for step, _ in stats] == [500, 1000, 1500]
    first, second, third = (s for _, s in stats)
    assert [s.seq for s in (first, second, third)] == [0, 1, 2]
    assert all(s.step == step and s.stamp_ns == outs[step - 1].pose.stamp_ns for step, s in stats)
    assert (first.watchdog_trips, first.bad_messages, first.estop_latched) == (1, 2, False)
    assert (second.watchdog_trips, second.bad_messages, second.estop_latched) == (1, 2, False)
    assert (third.watchdog_trips, third.bad_messages, third.estop_latched) == (1, 2, True)
    assert remote.odom_rate_hz == 50.0  # the default
    assert first.odom_sent == 50 and third.odom_sent == 150
    assert (first.deadline_misses, first.period_p50_ms, first.period_p99_ms) == (3, 0.02, 0.4)
    assert first.cpu_share == pytest.approx(0.25) and third.cpu_share == pytest.approx(0.25)
    assert (first.camera_frames, first.camera_skipped, first.collisions) == (0, 0, 0)
    # Each section took one reading of the counter: 1 µs a step, over each second.
    assert first.section_us == dict.fromkeys(SECTIONS, 1.0)
    assert third.section_us == dict.fromkeys(SECTIONS, 1.0)
    assert decode_remote_stats(encode_remote_stats(third)) == third


def test_without_commands_the_watchdog_stops_the_robot(robot: Robot) -> None:
    robot.run(1.0)
    assert math.hypot(*robot.sim.pose()[:2]) < 1e-3  # nothing received: stands still
    assert robot.gate.watchdog_trips == 0
    last = robot.run(1.0, (0.4, 0.0))[-1].truth.cmd_seq
    moving = robot.sim.pose()
    outs = robot.run(1.0)
    assert robot.gate.stopped_by_watchdog and robot.gate.watchdog_trips == 1
    # It braked: moved on a little, rocked back on its casters and came to rest.
    x_stop = outs[-1].truth.x
    assert moving[0] + 0.05 < x_stop < moving[0] + 0.3
    assert all(abs(o.truth.x - x_stop) < 1e-4 for o in outs[-100:])
    assert {o.truth.cmd_seq for o in outs} == {last}  # the last command applied
    assert outs[-1].stats is not None and outs[-1].stats.watchdog_trips == 1


def test_an_estop_stops_the_robot_whatever_arrives(robot: Robot) -> None:
    robot.run(1.0, (0.4, 0.0))
    robot.gate.estop(EStop(0, robot.wall_ns, True, "test-operator"), robot.wall_ns)
    outs = robot.run(1.0, (0.4, 0.0))
    x_stop = outs[-1].truth.x
    assert all(abs(o.truth.x - x_stop) < 1e-4 for o in outs[-100:])
    assert outs[-1].stats is not None and outs[-1].stats.estop_latched
    assert robot.bad.total == 0  # commands stamped after the engage are not refused


def test_a_collision_goes_out_once_per_contact(robot: Robot) -> None:
    # Backwards into the wall 1.5 m behind the start; it keeps pushing against it.
    outs = robot.run(5.0, (-0.5, 0.0))
    hits = [(i + 1, c) for i, o in enumerate(outs) for c in o.collisions]
    assert len(hits) == 1
    step, hit = hits[0]
    assert (hit.seq, hit.count, hit.obstacle, hit.step) == (1, 1, "wall -x", step)
    assert hit.stamp_ns == outs[step - 1].truth.stamp_ns
    assert outs[-1].stats is not None and outs[-1].stats.collisions == 1
    assert robot.loop.collisions.by_obstacle == {"wall -x": 1}
    assert "tp-remote: collisions by obstacle: {'wall -x': 1}" in robot.loop.report()


def test_camera_requests_at_the_camera_rate(cfg: RunConfig, remote: RemoteConfig) -> None:
    camera = FakeCamera(frames=3, skipped=1)
    r = Robot(cfg, dataclasses.replace(remote, camera_rate_hz=10.0), camera=camera)
    try:
        outs = r.run(1.0, (0.3, 0.0))
    finally:
        r.sim.close()
    frames = [(o.truth, o.frame) for o in outs if o.frame is not None]
    assert [f.step for _, f in frames] == list(range(50, 501, 50))
    for truth, f in frames:
        assert f.stamp_ns == truth.stamp_ns
        # The camera rides on the robot, above its base.
        assert math.hypot(f.position_m[0] - truth.x, f.position_m[1] - truth.y) < 0.5
        assert f.position_m[2] > 0.5
    times = [f.time_s for _, f in frames]
    assert [b - a for a, b in itertools.pairwise(times)] == pytest.approx([0.1] * 9)
    stats = outs[-1].stats
    assert stats is not None and (stats.camera_frames, stats.camera_skipped) == (3, 1)
    assert "tp-remote: sensors: odom 50 messages, camera 3 frames (1 skipped)" in r.loop.report()


def test_the_noise_is_the_seed_s(cfg: RunConfig, remote: RemoteConfig) -> None:
    def noise(seed: int) -> list[tuple[float, float, float]]:
        r = Robot(cfg, dataclasses.replace(remote, seed=seed))
        try:
            outs = r.run(0.2, (0.2, 0.1))
        finally:
            r.sim.close()
        return [(o.pose.x - o.truth.x, o.pose.y - o.truth.y, o.odom.x if o.odom else 0.0)
                for o in outs]  # fmt: skip

    assert noise(1) == noise(1)
    assert noise(1) != noise(2)


def test_the_exit_report(robot: Robot) -> None:
    robot.run(0.04)
    robot.gate.offer(CmdVel(0, robot.wall_ns, 1e3, 0.0, "x"), robot.now_s, robot.wall_ns)
    assert robot.loop.report() == [
        "tp-remote: 20 steps; fake pacing; watchdog trips 0; sessions ended 0; collisions 0",
        "tp-remote: sensors: odom 2 messages, camera off",
        "tp-remote: dropped commands: {'cmd_vel: absurd speed': 1}",
    ]


def test_the_loop_knows_no_network() -> None:
    tree = ast.parse(Path(remote_site.loop.__file__).read_text())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not {m.split(".")[0] for m in imported} & {"zenoh", "socket", "multiprocessing"}
    assert not imported & {"tp_common.session", "remote_site.camera"}
