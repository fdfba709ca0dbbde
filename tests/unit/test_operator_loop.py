"""The operator's loop without a network: a synthetic robot at the far end of a
link with 0.1 s each way, synthetic times in, the commands and the display out."""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Sequence

import numpy as np
import pytest

from estimator import motion
from operator_site.loop import Arrival, DisplayFrame, OperatorLoop, TickInput, TickOutput
from operator_site.paths import raster_path
from operator_site.report import evaluate
from operator_site.sources import make_source
from tp_common.config import RunConfig, parse_config
from tp_common.model.drive import DriveLimiter
from tp_common.wire import CameraFrame, CmdVel, Pose

pytestmark = pytest.mark.unit

#: Wall clock of the first tick (ns), and the tick (500 Hz).
T0_NS = 1_800_000_000 * 1_000_000_000
DT_NS = 2_000_000
#: The link's delay each way (s), and in ticks.
DELAY_S = 0.1
DELAY_NS = 100_000_000
DELAY_TICKS = 50
SENDER = "operator-test"


def _config(**operator: object) -> RunConfig:
    """The default run with 0.1 s each way and a short raster (about 12 s)."""
    constant = {"model": "constant", "mean_s": DELAY_S}
    return parse_config(
        {
            "channel": {"uplink": {"delay": constant}, "downlink": {"delay": constant}},
            "operator": {
                "settle_s": 0.2,
                "raster": {"legs": 2, "leg_m": 0.6, "step_m": 0.3},
                **operator,
            },
        }
    )


def _config_with(run: tuple[str, ...]) -> RunConfig:
    """:func:`_config` running the estimators ``run``."""
    return dataclasses.replace(
        cfg := _config(), estimator=dataclasses.replace(cfg.estimator, run=run)
    )


class LateRobot:
    """A robot at the far end of the link, stepped in the operator's ticks as the
    real one steps: it applies the newest command that has reached it (sent
    ``DELAY_S`` earlier) through its driver's limits, and stamps the pose at the
    end of the step with the step's time. The truth reaches the operator at
    once; the measured pose (motion-capture noise) ``DELAY_S`` later, unless the
    downlink drops it. It was at rest at the origin before the operator started,
    so poses are already on their way then."""

    def __init__(self, cfg: RunConfig, seed: int = 3) -> None:
        self.dt_s = cfg.operator.dt_s
        self._limiter = DriveLimiter(cfg.robot)
        self._rng = np.random.default_rng(seed)
        self._sd = [math.sqrt(cfg.remote.pose_noise_var_m2)] * 2 + [
            math.sqrt(cfg.remote.yaw_noise_var_rad2)
        ]
        self.x = np.zeros(3)
        #: The robot's session (a restart starts a new one, and seq from 0).
        self.session = "remote-a"
        self._commands: deque[CmdVel] = deque()
        self._target = CmdVel(-1, 0, 0.0, 0.0)
        self.drop_downlink = False
        #: The command (linear, angular) applied in each step.
        self.applied: list[tuple[float, float]] = []
        #: The pose the operator first hears (before the start), then those on the link.
        stamp0 = T0_NS - DELAY_NS - DT_NS
        at_rest = Pose(0, stamp0, 0, 0.0, 0.0, 0.0, sender=self.session)
        self.first = Arrival(at_rest, stamp0 + DELAY_NS)
        self._seq = DELAY_TICKS
        self._downlink = deque(
            Arrival(
                dataclasses.replace(at_rest, seq=s, stamp_ns=stamp0 + s * DT_NS, step=s),
                stamp0 + s * DT_NS + DELAY_NS,
            )
            for s in range(1, DELAY_TICKS + 1)
        )
        #: Arrival time (ns) of the newest pose delivered.
        self.last_arrival_ns = self.first.arrived_ns

    def restart(self) -> None:
        """The robot's process restarts where it stands: a new session, whose
        poses count ``seq`` from 0 again."""
        self.session = "remote-b"
        self._seq = 0

    def arrived(self, by_ns: int) -> list[Arrival]:
        """The poses that reached the operator by ``by_ns``."""
        out = []
        while self._downlink and self._downlink[0].arrived_ns <= by_ns:
            out.append(self._downlink.popleft())
        if out:
            self.last_arrival_ns = out[-1].arrived_ns
        return out

    def send(self, cmd: CmdVel) -> None:
        self._commands.append(cmd)

    def step(self, now_ns: int) -> Pose:
        """The step due at ``now_ns``: its measured pose goes on the downlink; the
        true one is returned."""
        while self._commands and self._commands[0].stamp_ns + DELAY_NS <= now_ns:
            self._target = self._commands.popleft()
        u = self._limiter.step(self._target.linear, self._target.angular, self.dt_s)
        self.applied.append(u)
        self.x = motion.step(self.x, np.array(u), self.dt_s)
        self._seq += 1
        seq, applied = self._seq, self._target.seq
        x, y, yaw = (float(v) for v in self.x + self._rng.normal(0.0, self._sd))
        if not self.drop_downlink:
            pose = Pose(seq, now_ns, seq, x, y, yaw, applied, sender=self.session)
            self._downlink.append(Arrival(pose, now_ns + DELAY_NS))
        x, y, yaw = (float(v) for v in self.x)
        return Pose(seq, now_ns, seq, x, y, yaw, applied)


class Harness:
    """The loop and the robot on synthetic time: the loop is woken at every tick
    (as the node does at most), the robot steps at every tick.

    ``between``: poses are handed over as they arrive between ticks (a wake-up
    for poses only, no tick due), not with the tick's inputs.
    """

    def __init__(
        self,
        cfg: RunConfig,
        *,
        between: bool = False,
        wakes: set[int] | None = None,
        poses_at: set[int] | None = None,
    ) -> None:
        self.cfg = cfg
        #: Ticks at which the loop is woken (None: every tick), and at which
        #: the poses that arrived are handed over (None: at every wake-up).
        self.wakes = wakes
        self.poses_at = poses_at
        self.robot = LateRobot(cfg)
        source = make_source(cfg.operator, cfg.robot, cfg.operator.command_dt_s)
        self.loop = OperatorLoop(cfg, source, self.robot.first, SENDER, start_ns=T0_NS)
        self.between = between
        self.outputs: list[TickOutput] = []
        #: The true pose at the end of each tick (stamped with the tick's time).
        self.truth: list[np.ndarray] = []
        self._truth_out: list[Pose] = []
        #: Ticks of wall time so far (the loop's own count lags it in a stall).
        self.k = 0

    @property
    def now_ns(self) -> int:
        return T0_NS + self.k * DT_NS

    def tick(
        self, presence: Sequence[bool] = (), frame: CameraFrame | None = None,
        predicted_view: bytes | None = None,
    ) -> TickOutput:  # fmt: skip
        now = self.now_ns
        robot = self.robot
        if self.wakes is not None and self.k not in self.wakes:
            self.stall(1)  # not woken: the robot steps on
            return self.outputs[-1]
        hand = not self.between and (self.poses_at is None or self.k in self.poses_at)
        poses = robot.arrived(now) if hand else []
        inputs = TickInput(poses, self._truth_out, frame, predicted_view, presence)
        out = self.loop.advance(inputs, now)
        for c in out.commands:
            robot.send(c)
        truth = robot.step(now)  # None: a robot that is down publishes none
        self._truth_out = [truth] if truth is not None else []
        self.truth.append(robot.x.copy())
        if self.between:
            self.loop.advance(TickInput(robot.arrived(now + DT_NS - 1)), now + DT_NS - 1)
        self.outputs.append(out)
        self.k += 1
        return out

    def run(self, ticks: int) -> list[TickOutput]:
        return [self.tick() for _ in range(ticks)]

    def stall(self, ticks: int) -> None:
        """The operator is not woken for ``ticks`` ticks (the robot steps on)."""
        for _ in range(ticks):
            truth = self.robot.step(self.now_ns)
            self._truth_out += [truth] if truth is not None else []
            self.truth.append(self.robot.x.copy())
            self.k += 1

    def run_to_end(self, max_ticks: int = 20_000) -> None:
        for _ in range(max_ticks):
            if self.tick().finished:
                return
        raise AssertionError("the loop never finished")

    def sent(self, outs: Sequence[TickOutput] | None = None) -> list[CmdVel]:
        """The commands sent in ``outs`` (all so far by default)."""
        outs = self.outputs if outs is None else outs
        return [c for o in outs for c in o.commands]

    def commands(self, outs: Sequence[TickOutput] | None = None) -> np.ndarray:
        return np.array([(c.linear, c.angular) for c in self.sent(outs)]).reshape(-1, 2)


def _path(cfg: RunConfig) -> np.ndarray:
    """The raster's commands, one per command tick."""
    path = raster_path(cfg.operator.raster, cfg.robot, cfg.operator.command_dt_s)
    return np.array([path.command(i) for i in range(path.ticks)])


#: Ticks between commands (the default 50 Hz of a 500 Hz loop).
EVERY = 10


def _frames(outs: Sequence[TickOutput]) -> list[DisplayFrame]:
    """The display frames among ``outs``."""
    return [o.frame for o in outs if o.frame is not None]


def _events(outs: Sequence[TickOutput], text: str) -> list[int]:
    """Ticks (indices into ``outs``) with an event containing ``text``."""
    return [i for i, o in enumerate(outs) if any(text in e.text for e in o.events)]


# -- estimation and round-trip compensation ------------------------------------------


@pytest.fixture(scope="module")
def whole_run() -> Harness:
    """A whole raster run, to its end (shared: it takes a few seconds)."""
    h = Harness(_config())
    h.run_to_end()
    return h


def test_asekf_tracks_the_robot_through_the_delay_where_the_ekf_lags_behind(
    whole_run: Harness,
) -> None:
    """0.1 s each way: the AS-EKF (each pose with its lag, driven by the commands
    as the robot applies them) is within a few mm of the truth, the EKF that
    takes late poses as current is tens of mm behind, and the command landing
    pose is where the robot is when the command starts to act."""
    h = whole_run
    ev = evaluate(h.loop)
    asekf, ekf = ev.metrics["asekf"]["rmse_mm"], ev.metrics["ekf"]["rmse_mm"]
    assert ekf > 10.0, ev.metrics  # the lag is visible without compensation
    assert asekf < 0.2 * ekf, ev.metrics
    assert asekf < 3.0, ev.metrics
    # The landing pose is of the next command, sent at the next command tick.
    assert ev.landing_rmse_mm < 1.5, ev.landing_rmse_mm
    # The uplink delay the loop learns from the cmd_seq echoes is the link's.
    assert h.loop.timeline.delay_ticks == DELAY_TICKS
    assert np.median(h.loop.link.downlink_s) == pytest.approx(DELAY_S, abs=1e-9)
    # The run is a trajectory of the truth at each tick, to replay offline.
    assert ev.trajectory is not None and ev.trajectory_t0_s == 0.0
    n = len(ev.trajectory.truth)
    assert n >= h.loop.ticks - 2
    np.testing.assert_allclose(ev.trajectory.truth, h.truth[:n], atol=1e-12)


def test_poses_handed_over_between_ticks_are_fused_at_once() -> None:
    """A pose is fused when it arrives, not at the next tick: the estimate moves
    before the loop ticks again, and tracks as well as when fused in the tick."""
    h = Harness(_config(), between=True)
    h.run(1000)
    asekf = h.loop.estimators["asekf"]
    updates, x = asekf.stats.updates, asekf.x.copy()
    assert updates >= 1000 - DELAY_TICKS - 2
    arriving = h.robot.arrived(h.now_ns)  # due just before the next tick
    assert len(arriving) == 1
    out = h.loop.advance(TickInput(arriving), h.now_ns - 1)
    assert out.ticks == 0 and not out.commands
    assert asekf.stats.updates == updates + 1
    assert not np.array_equal(asekf.x, x)
    h.run(1000)
    m = evaluate(h.loop).metrics
    assert m["asekf"]["rmse_mm"] < 3.0, m
    assert m["asekf"]["rmse_mm"] < 0.2 * m["ekf"]["rmse_mm"], m


# -- commands --------------------------------------------------------------------------


def test_commands_follow_the_source_then_zero_until_settled_and_halt(whole_run: Harness) -> None:
    h = whole_run
    cfg = h.cfg
    path = _path(cfg)
    sent = h.commands()
    np.testing.assert_array_equal(sent[: len(path)], path)
    assert not np.any(sent[len(path) :])
    # One command a command period; the run ends settle_s after the source is done.
    assert cfg.operator.command_every == EVERY
    assert len(sent) == len(path) + round(cfg.operator.settle_s * cfg.operator.command_rate_hz)
    cmds = h.sent()
    assert [c.seq for c in cmds] == list(range(len(cmds)))
    assert [c.stamp_ns for c in cmds] == [T0_NS + i * EVERY * DT_NS for i in range(len(cmds))]
    assert h.loop.skipped_commands == 0 and h.loop.late_ticks == 0
    assert {c.sender for c in cmds} == {SENDER}
    halt = h.loop.halt(h.now_ns)
    assert [c.seq for c in halt] == [len(cmds), len(cmds) + 1, len(cmds) + 2]
    assert all(c.linear == 0.0 and c.angular == 0.0 for c in halt)


def test_ticks_caught_up_are_predicted_and_a_scripted_source_moves_on() -> None:
    """The operator is not woken for 20 ticks mid-acceleration: the next wake-up
    runs them all in one batch, predicted with the command the robot holds (the
    last one sent); the raster moves on through them as time does, and only the
    newest command due is sent."""
    cfg = _config()
    h = Harness(cfg)
    h.run(150)
    h.stall(20)
    assert h.loop.ticks == 150
    out = h.tick()
    assert h.loop.ticks == 171 and h.loop.recorder.n == 171 and out.ticks == 21
    path = _path(cfg)
    assert not np.array_equal(path[17], path[15])  # accelerating: the commands differ
    assert len(out.commands) == 1
    np.testing.assert_array_equal((out.commands[0].linear, out.commands[0].angular), path[17])
    assert out.commands[0].seq == 15  # nothing was sent for ticks 150 and 160
    assert h.loop.skipped_commands == 2
    assert h.loop.late_ticks == 10  # ticks 150..159: more than a command period late
    h.run(300)
    # The estimators were driven, tick by tick, by what the robot applied.
    n = h.loop.recorder.n
    np.testing.assert_allclose(h.loop.recorder.applied[:n], h.robot.applied[:n], atol=1e-12)
    assert evaluate(h.loop).metrics["asekf"]["max_mm"] < 3.0


def test_a_batch_of_ticks_estimates_exactly_what_one_tick_at_a_time_does() -> None:
    """Woken only at some ticks (every command and display tick, as the node
    wakes at least, and at random ones between, as poses arrive), the loop runs
    the same 500 Hz steps in batches as it does woken at every tick: the same
    commands, and the same estimate at every tick, the poses being handed over
    at the same wake-ups."""
    cfg = _config()
    rng = np.random.default_rng(5)
    n = 1500
    display_every = round(cfg.operator.rate_hz / cfg.operator.display_rate_hz)
    wakes = {k for k in range(n) if k % EVERY == 0 or k % display_every == 0}
    wakes |= {int(k) for k in rng.choice(n, 150, replace=False)}
    every_tick, batched = Harness(cfg, poses_at=wakes), Harness(cfg, wakes=wakes)
    every_tick.run(n)
    batched.run(n)
    assert len(batched.outputs) == len(wakes) < n / 3
    assert max(o.ticks for o in batched.outputs) >= 9  # batches of many ticks
    a, b = every_tick.loop.recorder, batched.loop.recorder
    m = b.n  # up to the last wake-up
    assert a.n == n and n - EVERY < m <= n
    assert every_tick.loop.estimators["asekf"].stats.updates > 1000
    for name in ("measured", "ekf", "asekf"):
        np.testing.assert_array_equal(a.tracks[name][:m], b.tracks[name][:m])
    np.testing.assert_array_equal(a.applied[:m], b.applied[:m])
    np.testing.assert_array_equal(every_tick.commands(), batched.commands())
    assert [c.stamp_ns for c in every_tick.sent()] == [c.stamp_ns for c in batched.sent()]


def test_a_restarted_robot_is_fused_at_once_not_taken_for_duplicates() -> None:
    """The robot's process restarts (its poses count seq from 0 again, under a
    new session): every pose of the new session is fused at once, none is taken
    for a duplicate of the old session's, the display says so once, and the
    estimate keeps tracking."""
    cfg = _config()
    h = Harness(cfg)
    h.run(1000)
    asekf = h.loop.estimators["asekf"]
    updates = asekf.stats.updates
    h.robot.restart()
    outs = h.run(1000)
    # Every pose taken since the restart that has arrived (all but a delay's).
    assert asekf.stats.updates - updates >= 1000 - 1
    assert asekf.stats.duplicates == 0
    assert h.loop.estimators["ekf"].stats.duplicates == 0
    assert h.loop.restarts == 1
    assert len(_events(outs, "robot restarted")) == 1
    assert evaluate(h.loop).metrics["asekf"]["rmse_mm"] < 3.0


# -- faults ----------------------------------------------------------------------------


def test_no_pose_for_the_feedback_timeout_is_feedback_lost_then_back() -> None:
    """The downlink drops everything for 0.4 s: "feedback lost" once, at the
    first tick more than feedback_timeout_s after the last pose arrived; the
    estimate keeps predicting (its covariance grows) and the commands keep
    following the source; the first pose back is "feedback back"."""
    cfg = _config()
    timeout_s = cfg.operator.feedback_timeout_s
    h = Harness(cfg)
    h.run(1000)
    assert not _events(h.outputs, "feedback")
    h.robot.drop_downlink = True
    cut = h.run(200)
    last_ns = h.robot.last_arrival_ns
    h.robot.drop_downlink = False
    back = h.run(200)
    lost = _events(cut, "feedback lost")
    assert len(lost) == 1
    t_lost_ns = T0_NS + (1000 + lost[0]) * DT_NS
    assert timeout_s < (t_lost_ns - last_ns) * 1e-9 <= timeout_s + cfg.operator.dt_s + 1e-9
    frames = _frames(cut[lost[0] :])
    assert frames and all("FEEDBACK LOST" in f.status for f in frames)
    # Poses on the link when it was cut still arrive for its delay, then none.
    assert lost[0] * cfg.operator.dt_s == pytest.approx(DELAY_S + timeout_s, abs=0.005)
    p_trace = [float(np.trace(f.cov_xy)) for f in frames if f.cov_xy is not None]
    assert p_trace[-1] > 2.0 * p_trace[0]
    np.testing.assert_array_equal(h.commands(cut), _path(cfg)[100:120])
    # The first pose taken after the cut arrives a delay later.
    assert _events(back, "feedback back") == [DELAY_TICKS]
    assert not _events(back, "feedback lost")
    assert h.loop.link.feedback_losses == 1


def test_robot_gone_means_only_zero_commands_and_the_source_pauses_until_it_is_back() -> None:
    cfg = _config()
    h = Harness(cfg)
    h.tick(presence=[True])
    h.run(799)
    gone = [h.tick(presence=[False]), *h.run(499)]
    # A second loss reported while it is gone is the same loss.
    gone += [h.tick(presence=[False]), *h.run(199)]
    back = [h.tick(presence=[True]), *h.run(699)]
    assert not np.any(h.commands(gone))
    assert np.any(h.commands(back))
    # The source paused where it was: the commands sent while the robot was
    # there are the raster's, in order, with nothing skipped.
    there = np.concatenate([h.commands(h.outputs[:800]), h.commands(back)])
    np.testing.assert_array_equal(there, _path(cfg)[: len(there)])
    assert _events(h.outputs, "robot gone") == [800]
    assert _events(h.outputs, "robot back") == [1500]
    assert h.loop.link.robot_losses == 1
    statuses = [f.status for f in _frames(gone)]
    assert statuses and all("ROBOT GONE" in s for s in statuses)
    statuses = [f.status for f in _frames(back)]
    assert statuses and all("robot: alive" in s for s in statuses)


# -- the display -----------------------------------------------------------------------


def test_display_frames_at_the_display_rate_with_every_pose_the_display_draws() -> None:
    cfg = _config()
    h = Harness(cfg)
    outs = h.run(1000)
    every = round(cfg.operator.rate_hz / cfg.operator.display_rate_hz)
    drawn = [i for i, o in enumerate(outs) if o.frame is not None]
    assert drawn == list(range(0, 1000, every))
    f = outs[drawn[-1]].frame
    assert f is not None
    assert set(f.poses) == {"measured", "ekf", "asekf", "truth", "landing"}
    assert f.cov_xy is not None and f.cov_xy.shape == (2, 2)
    assert f.people_xy is not None and f.people_xy.shape == (len(cfg.remote.room.people), 2)
    scalars = dict(f.scalars)
    for name in ("delays/uplink", "delays/downlink", "delays/feedback_age", "loss/downlink"):
        assert name in scalars
    assert scalars["delays/downlink"] == pytest.approx(DELAY_S * 1e3)
    assert scalars["loss/downlink"] == 0.0
    # The delayed measurement shown is the newest pose, DELAY_S old; the truth is now.
    i = drawn[-1]
    np.testing.assert_allclose(f.poses["truth"], h.truth[i - 1])
    assert np.hypot(*(f.poses["measured"][:2] - h.truth[i - DELAY_TICKS][:2])) < 0.01
    # The errors plotted are each estimate's distance to the truth of its time
    # (the newest truth is of the tick before: its estimate then).
    for name in ("measured", "ekf", "asekf"):
        then = h.loop.recorder.tracks[name][i - 1]
        expected = np.hypot(*(then[:2] - f.poses["truth"][:2])) * 1e3
        assert scalars[f"errors/{name}"] == pytest.approx(expected)


@pytest.mark.parametrize("run", [("measured", "ekf", "asekf"), ("ekf", "asekf")])
def test_the_delayed_measurement_shown_is_the_newest_by_stamp_whatever_the_order(
    run: tuple[str, ...],
) -> None:
    """Drawn whether or not ``measured`` is an estimator of the run."""
    h = Harness(_config_with(run))
    h.run(200)
    newer = Pose(10_001, h.now_ns - DT_NS, 10_001, 1.0, 2.0, 0.5)
    older = Pose(10_000, h.now_ns - 2 * DT_NS, 10_000, -1.0, -2.0, -0.5)
    h.loop.advance(TickInput([Arrival(newer, h.now_ns), Arrival(older, h.now_ns)]), h.now_ns - 1)
    frames = _frames(h.run(40))
    assert frames
    for f in frames:
        np.testing.assert_array_equal(f.poses["measured"], [1.0, 2.0, 0.5])


def test_at_most_one_image_a_tick_the_delayed_camera_first() -> None:
    cfg = _config()
    h = Harness(cfg)
    w, hgt = cfg.remote.camera_width_px, cfg.remote.camera_height_px
    frame = CameraFrame(1, T0_NS, 1, w, hgt, bytes(w * hgt * 3))
    view = bytes([7]) * (w * hgt * 3)
    both = h.tick(frame=frame, predicted_view=view)
    only_view = h.tick(predicted_view=view)
    nothing = h.tick()
    assert both.image is not None and both.image.entity == "camera/delayed"
    assert both.image.rgb is frame.data
    assert only_view.image is not None and only_view.image.entity == "camera/predicted"
    assert (only_view.image.width, only_view.image.height) == (w, hgt)
    assert nothing.image is None


def test_views_are_asked_for_at_the_view_rate_with_the_view_error_views_at_its_rate() -> None:
    cfg = _config(view_rate_hz=10.0, view_error_rate_hz=2.0)
    h = Harness(cfg)
    outs = h.run(1000)
    asked = {i: o.view_request for i, o in enumerate(outs) if o.view_request is not None}
    assert list(asked) == list(range(0, 1000, 50))
    with_error = [i for i, r in asked.items() if r.truth is not None and r.delayed is not None]
    assert with_error == [250, 500, 750]  # not at 0: no truth has arrived yet
    r = asked[250]
    assert r.truth is not None and r.delayed is not None
    np.testing.assert_allclose(r.truth, h.truth[249])  # the newest truth then
    assert np.hypot(*(r.delayed[:2] - h.truth[250 - DELAY_TICKS][:2])) < 0.01
    # Three views of one instant, the truth's: the AS-EKF's estimate for it.
    np.testing.assert_array_equal(r.asekf, h.loop.recorder.tracks["asekf"][249])
    plain = asked[300]  # no view error: the view from the estimate now
    np.testing.assert_array_equal(plain.asekf, h.loop.recorder.tracks["asekf"][300])
    assert [o.view_request for o in Harness(_config(view_rate_hz=0.0)).run(300)] == [None] * 300


class RosRobot(LateRobot):
    """A ROS 2 robot: its poses echo no ``cmd_seq``."""

    def step(self, now_ns: int) -> Pose:
        truth = super().step(now_ns)
        if self._downlink:
            a = self._downlink[-1]
            self._downlink[-1] = Arrival(dataclasses.replace(a.pose, cmd_seq=-1), a.arrived_ns)
        return truth


def _ros_run(source: str) -> tuple[Harness, float]:
    """A raster run against a ROS 2 robot (no echoes) whose uplink is 0.1 s though
    configured as 0; the loop and the AS-EKF's RMSE (mm)."""
    cfg = parse_config(
        {
            "channel": {
                "uplink": {"delay": {"model": "constant", "mean_s": 0.0}},
                "downlink": {"delay": {"model": "constant", "mean_s": DELAY_S}},
            },
            "operator": {
                "interface": "ros2",
                "settle_s": 0.2,
                "raster": {"legs": 2, "leg_m": 0.6, "step_m": 0.3},
            },
            "ros2": {"uplink_delay": source},
        }
    )
    h = Harness(cfg)
    h.robot = RosRobot(cfg)
    h.loop = OperatorLoop(cfg, h.loop.source, h.robot.first, SENDER, start_ns=T0_NS)
    h.run_to_end()
    assert h.loop.timeline.echoes == 0
    return h, float(evaluate(h.loop).metrics["asekf"]["rmse_mm"])


def test_without_echoes_the_uplink_delay_is_the_configured_or_the_measured_one() -> None:
    """With no cmd_seq echoes (a ROS 2 robot) the loop keeps the configured uplink delay
    (0 here, the link's being 0.1 s), or, with ``[ros2] uplink_delay = "downlink"``, takes
    the measured downlink delay's median, and then predicts far better."""
    configured, rmse_configured = _ros_run("configured")
    measured, rmse_measured = _ros_run("downlink")
    assert configured.loop.timeline.delay_ticks == 0
    assert measured.loop.timeline.delay_ticks == DELAY_TICKS
    assert rmse_measured < 3.0
    assert rmse_measured < 0.5 * rmse_configured, (rmse_measured, rmse_configured)
