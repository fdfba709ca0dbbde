"""A robot that restarts mid-run costs the figures only the time it was gone
(issue 31): the truth is not interpolated across a gap or from one session of
the robot to the next, the ticks of the gap are left out and reported as a
gap, and the estimators start again at the new robot's first pose instead of
gating it out as an outlier of the old one."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from test_operator_loop import DELAY_S, DT_NS, Harness, LateRobot, _config

from operator_site.loop import Arrival, TickInput
from operator_site.metrics import (
    MAX_TRUTH_GAP_S,
    TruthGap,
    interpolate_truth,
    truth_gaps,
    truth_segments,
)
from operator_site.report import evaluate, landing_rmse_mm, longest_run, recovery
from tp_common.config import RunConfig
from tp_common.model.drive import DriveLimiter
from tp_common.wire import CmdVel, Pose

pytestmark = pytest.mark.unit

GAP_NS = round(MAX_TRUTH_GAP_S * 1e9)


# -- the pure functions -----------------------------------------------------------------


def test_a_stretch_of_truth_ends_at_a_new_session_or_at_missing_samples() -> None:
    """Samples 2 ms apart: a change of session starts a new stretch; so does a
    pause longer than the gap with steps missing in it; a pause between two
    consecutive steps is a stalled robot, and a short pause is batching."""
    t = np.array([0, 2, 4, 4 + 300, 306, 306 + 300, 608, 610, 612], dtype=np.int64) * 1_000_000
    step = np.array([0, 1, 2, 3, 4, 150, 151, 152, 0])  # stall, lost truth, restart
    session = np.array([0, 0, 0, 0, 0, 0, 0, 0, 1])
    np.testing.assert_array_equal(truth_segments(t, session, step), [0, 0, 0, 0, 0, 1, 1, 1, 2])
    # Without the steps every long pause is a gap; without sessions none is a restart.
    np.testing.assert_array_equal(truth_segments(t, session), [0, 0, 0, 1, 1, 2, 2, 2, 3])
    np.testing.assert_array_equal(truth_segments(t[:3]), [0, 0, 0])
    assert truth_segments(np.zeros(0, dtype=np.int64)).shape == (0,)


def test_the_truth_is_not_interpolated_across_a_gap_but_is_on_either_side() -> None:
    """A robot at x = 1 m restarts at the origin: between the two stretches the
    truth is unknown (NaN), not a line from 1 m to 0; on their samples and
    within them it is interpolated as before."""
    t = np.array([0, 10, 20, 1020, 1030], dtype=np.int64) * 1_000_000
    truth = np.array([[0.9, 0, 0], [0.95, 0, 0], [1.0, 0, 0], [0, 0, 0], [0.01, 0, 0]])
    seg = truth_segments(t, np.array([0, 0, 0, 1, 1]))
    q = np.array([5, 20, 21, 500, 1019, 1020, 1025, 1031], dtype=np.int64) * 1_000_000
    ref = interpolate_truth(q, t, truth, seg)
    np.testing.assert_allclose(ref[:, 0], [0.925, 1.0, np.nan, np.nan, np.nan, 0.0, 0.005, np.nan])
    # Without the stretches, the line across the gap (what a restart was charged for).
    assert interpolate_truth(q, t, truth)[3, 0] == pytest.approx(0.52)


def test_a_restarts_gap_lasts_until_the_estimators_follow_the_new_session() -> None:
    """Ticks every 2 ms; the old robot's truth ends at 20 ms, the new one's
    begins at 60 ms and the estimators hear from it at the tick of 100 ms: the
    gap is the ticks of 22 to 98 ms. A gap of lost truth in one session (120
    to 400 ms) ends with its truth; one after the ticks holds none and is left
    out."""
    ticks = np.arange(0, 200, 2, dtype=np.int64) * 1_000_000
    t = np.array([0, 20, 60, 120, 400, 700], dtype=np.int64) * 1_000_000
    session = np.array([0, 0, 1, 1, 1, 1])
    step = np.array([0, 10, 0, 30, 200, 350])
    seg = truth_segments(t, session, step)
    gaps = truth_gaps(ticks, t, session, seg, followed_from=[50])
    assert gaps == [TruthGap(11, 50, True), TruthGap(61, 100, False)]
    # Not followed yet: the gap ends with the new truth's first sample.
    assert truth_gaps(ticks, t, session, seg)[0] == TruthGap(11, 30, True)
    # A follow of a later stretch does not extend this one.
    assert truth_gaps(ticks, t, session, seg, followed_from=[80])[0] == TruthGap(11, 30, True)
    # Gaps before the first tick or after the last hold none.
    late = ticks + 10**9
    assert truth_gaps(late, t, session, seg) == []


def test_recovery_is_the_first_half_second_back_within_twice_the_steady_error() -> None:
    """2 mm steady; after the restart's gap (tick 1000) 100 mm for 1 s, then 2 mm:
    back 0.99 s after the gap (the first 0.5 s window whose mean is within 4 mm)."""
    dt = 0.002
    e = np.full(4000, 2.0)
    e[1000:1500] = 100.0
    e[900:1000] = np.nan  # the gap itself
    steady = np.ones(len(e), dtype=bool)
    steady[1000:3500] = False
    r = recovery(e, 1000, steady, dt)
    assert r["steady_mean_mm"] == pytest.approx(2.0)
    assert r["recovered_s"] == pytest.approx(0.99, abs=dt)
    assert r["mean_mm_after"] == pytest.approx((500 * 100 + 2000 * 2) / 2500)
    # A window with a tick without truth is no window; never back: NaN.
    e[1500:1510] = np.nan
    assert r["recovered_s"] < recovery(e, 1000, steady, dt)["recovered_s"]
    e[1000:] = 100.0
    assert math.isnan(recovery(e, 1000, steady, dt)["recovered_s"])


def test_longest_run() -> None:
    ok = np.array([0, 1, 1, 0, 1, 1, 1, 0, 1], dtype=bool)
    assert longest_run(ok) == (4, 7)
    assert longest_run(np.ones(5, dtype=bool)) == (0, 5)
    assert longest_run(np.zeros(3, dtype=bool)) == (0, 0)


def test_a_landing_is_not_scored_against_the_truth_of_another_stretch() -> None:
    """The command 5 is first applied by the restarted robot: the truth just
    before that is the old robot's, and is no measure of the landing."""
    truth = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 0, 0], [0.1, 0, 0]])
    cmd = np.array([3, 4, 5, 6])
    landings = [(4, 0.0, 0.0), (5, 0.0, 0.0), (6, 0.0, 0.0)]
    seg = np.array([0, 0, 1, 1])
    assert landing_rmse_mm(landings, truth, cmd) == pytest.approx(
        math.sqrt((0.0 + 1.0 + 0.0) / 3) * 1e3
    )
    assert landing_rmse_mm(landings, truth, cmd, seg) == pytest.approx(0.0)


# -- the loop with a robot that crashes and starts again at its start pose -------------------


class CrashingRobot(LateRobot):
    """:class:`LateRobot` that can go down (no poses, no truth, the commands
    sent to it lost) and start again as the simulated robot does: a new
    session, ``seq`` from 0, at rest at its start pose (the origin)."""

    def __init__(self, cfg: RunConfig) -> None:
        super().__init__(cfg)
        self._cfg = cfg
        self.down = False

    def crash(self) -> None:
        self.down = True

    def start_again(self) -> None:
        self.restart()
        self.down = False
        self.x = np.zeros(3)
        self._limiter = DriveLimiter(self._cfg.robot)
        self._commands.clear()
        self._target = CmdVel(-1, 0, 0.0, 0.0)

    def step(self, now_ns: int) -> Pose | None:  # type: ignore[override]
        if self.down:
            self._commands.clear()  # nobody there to take them
            self.applied.append((0.0, 0.0))
            return None
        # The truth carries the robot's session, as the real robot's does.
        return dataclasses.replace(super().step(now_ns), sender=self.session)


#: Ticks before the crash (the robot is then about 0.5 m from the origin) and down.
BEFORE_TICKS = 2500
DOWN_TICKS = 1000


def _restarted_run() -> Harness:
    h = Harness(_config())
    # The same robot as the harness's (same seed, same first poses), that can crash.
    h.robot = robot = CrashingRobot(h.cfg)
    h.run(BEFORE_TICKS)
    assert np.hypot(*robot.x[:2]) > 0.3
    robot.crash()
    h.tick(presence=(False,))  # its liveliness token goes with it
    h.run(DOWN_TICKS - 1)
    robot.start_again()
    h.tick(presence=(True,))
    h.run_to_end()
    return h


@pytest.fixture(scope="module")
def runs() -> tuple[Harness, Harness]:
    """The same raster uninterrupted and with a crash and restart (a few seconds)."""
    plain = Harness(_config())
    plain.run_to_end()
    return plain, _restarted_run()


def test_a_restart_costs_the_figures_only_its_gap(runs: tuple[Harness, Harness]) -> None:
    """Each estimator's figures with a robot that crashed 0.5 m from its start
    pose, was down 2 s and started again there are those of the run without:
    the gap is left out (before, the truth drawn from 0.5 m to the origin across
    it charged every estimator, ``measured`` too); it is reported, with the
    estimators' recovery after it."""
    plain, restarted = runs
    base, ev = evaluate(plain.loop), evaluate(restarted.loop)
    assert restarted.loop.restarts == 1
    for name, m in ev.metrics.items():
        b = base.metrics[name]
        assert m["rmse_mm"] < 1.5 * b["rmse_mm"] + 2.0, (name, m, b)
        assert m["max_mm"] < 2.0 * b["max_mm"] + 10.0, (name, m, b)
    gaps = ev.gaps
    assert gaps["count"] == 1, gaps
    (gap,) = gaps["gaps"]  # type: ignore[misc]
    assert gap["restart"] is True
    # Down 2 s, then the delay of the first pose of the new session.
    assert DOWN_TICKS * 2e-3 <= gap["seconds"] <= DOWN_TICKS * 2e-3 + DELAY_S + 0.01, gap
    assert gap["start_s"] == pytest.approx(BEFORE_TICKS * 2e-3, abs=0.03)
    n = restarted.loop.recorder.n
    assert ev.metrics["asekf"]["n"] >= n - gap["ticks"] - 2
    for name, r in gap["after"].items():
        assert r["recovered_s"] < 0.5, (name, r)
    # The trajectory to replay is the longest stretch of truth: after the restart.
    assert ev.trajectory is not None
    assert ev.trajectory_t0_s == pytest.approx(gap["end_s"], abs=1e-9)


def test_the_estimators_start_again_at_the_new_robots_first_pose(
    runs: tuple[Harness, Harness],
) -> None:
    """The first pose of the new session is no outlier of the old robot: the
    estimators start again there (the AS-EKF's gate refuses nothing, where it
    refused the new robot's poses until its lockout gave way), their counters
    go on, and the estimate is on the new robot at once."""
    _, h = runs
    loop = h.loop
    assert len(loop.followed_from) == 1
    restart_tick = BEFORE_TICKS + DOWN_TICKS
    assert restart_tick <= loop.followed_from[0] <= restart_tick + round(DELAY_S / 2e-3) + 2
    asekf = loop.estimators["asekf"]
    assert asekf.stats.rejected_gate == 0 and asekf.stats.gate_recoveries == 0
    assert asekf.stats.predicts == loop.ticks  # counted over the whole run
    assert asekf is loop.asekf is loop.ctl
    i = loop.followed_from[0]
    truth_then = h.truth[i]
    assert np.hypot(*(loop.recorder.tracks["asekf"][i, :2] - truth_then[:2])) < 0.01


def test_a_late_pose_of_the_old_session_is_counted_not_fused() -> None:
    """A pose of the old robot that arrives after the new one was heard from
    (a reordering link) is of a robot that is no more: counted, not fused, and
    not counted in the new session's loss."""
    h = Harness(_config())
    h.run(200)
    h.robot.restart()
    h.run(200)
    loop = h.loop
    asekf = loop.estimators["asekf"]
    updates = asekf.stats.updates
    old = Pose(10**6, h.now_ns - DT_NS, 10**6, 5.0, 5.0, 0.0, -1, sender="remote-a")
    loop.advance(TickInput([Arrival(old, h.now_ns)]), h.now_ns)
    assert loop.stale_session_poses == 1
    assert asekf.stats.updates == updates
    assert loop.link.newest_seq < 10**6
