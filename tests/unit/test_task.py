"""The task study's parts: the task metrics against hand-made trajectories, the
operator models on a synthetic plant, the task files."""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from estimator import motion
from operator_site.names import check_names
from operator_site.shown import DISPLAYS, Shown, unseen_motion_m
from operator_site.sources import SOURCES, MoveAndWaitDriver, PursuitDriver, make_source
from tp_common.config import (
    BoxConfig,
    ConfigError,
    PersonConfig,
    parse_config,
)
from tp_common.task import Task, read_task, task_metrics, with_task_room

CFG = parse_config({})
ROBOT = CFG.robot
# An empty room, big enough that no wall is near.
ROOM = dataclasses.replace(CFG.remote.room, origin_m=(-10.0, -10.0), size_m=(20.0, 20.0),
                           boxes=(), people=())  # fmt: skip
DT = 0.01


def _task(waypoints: list[list[float]], stop: bool = True) -> Task:
    return Task("t", "", (0.0, 0.0), np.array(waypoints, dtype=float), stop, ())


def _line(x0: float, x1: float, speed: float, y: float = 0.0) -> np.ndarray:
    """Poses along y = const from x0 to x1 at ``speed`` (m/s), one each DT."""
    n = round(abs(x1 - x0) / speed / DT)
    xs = np.linspace(x0, x1, n + 1)
    return np.column_stack([xs, np.full(n + 1, y), np.zeros(n + 1)])


def _rest(pose: np.ndarray, seconds: float) -> np.ndarray:
    return np.tile(pose, (round(seconds / DT), 1))


def _metrics(task: Task, poses: np.ndarray, room=ROOM, completed: bool = True) -> dict:
    t = np.arange(len(poses)) * DT
    return task_metrics(task, room, ROBOT, t, poses, completed=completed)


# -- the metrics ------------------------------------------------------------------------


def test_a_clean_run_along_the_centre_line_has_no_error_no_stop_no_collision() -> None:
    poses = np.vstack([_line(0.0, 2.0, 0.5), _rest(np.array([2.0, 0.0, 0.0]), 1.0)])
    m = _metrics(_task([[2.0, 0.0]]), poses)
    assert m["completion_time_s"] == pytest.approx(4.0, abs=2 * DT)  # 2 m at 0.5 m/s
    assert m["path_error_rmse_mm"] == pytest.approx(0.0, abs=1e-9)
    assert m["final_error_mm"] == pytest.approx(0.0, abs=1e-9)
    assert m["stops"] == 0 and m["collisions"] == 0 and m["completed"] == 1.0


def test_path_error_is_the_distance_from_the_centre_line() -> None:
    # 0.1 m to the side of the line all along: 100 mm; the final error is to the mark.
    poses = _line(0.0, 2.0, 0.5, y=0.1)
    m = _metrics(_task([[2.0, 0.0]]), poses)
    assert m["path_error_rmse_mm"] == pytest.approx(100.0, rel=1e-6)
    assert m["final_error_mm"] == pytest.approx(100.0, rel=1e-6)


def test_path_error_of_a_corner_cut_is_measured_to_the_nearest_segment() -> None:
    # An L-shaped course, driven exactly on the line: no error anywhere.
    poses = np.vstack([_line(0.0, 1.0, 0.5), np.column_stack(
        [np.ones(101), np.linspace(0.0, 1.0, 101), np.full(101, math.pi / 2)])])  # fmt: skip
    m = _metrics(_task([[1.0, 0.0], [1.0, 1.0]]), poses)
    assert m["path_error_rmse_mm"] == pytest.approx(0.0, abs=1e-9)


def test_a_pause_of_a_second_is_a_stop_a_hesitation_is_not() -> None:
    task = _task([[2.0, 0.0]])
    mid = np.array([1.0, 0.0, 0.0])
    one = np.vstack([_line(0.0, 1.0, 0.5), _rest(mid, 1.0), _line(1.0, 2.0, 0.5)])
    assert _metrics(task, one)["stops"] == 1
    two = np.vstack([_line(0.0, 0.5, 0.5), _rest(np.array([0.5, 0, 0]), 1.0),
                     _line(0.5, 1.0, 0.5), _rest(mid, 0.5), _line(1.0, 2.0, 0.5)])  # fmt: skip
    assert _metrics(task, two)["stops"] == 2
    brief = np.vstack([_line(0.0, 1.0, 0.5), _rest(mid, 0.05), _line(1.0, 2.0, 0.5)])
    assert _metrics(task, brief)["stops"] == 0
    # The completion time counts the pause (the robot arrives 1 s later).
    assert _metrics(task, one)["completion_time_s"] == pytest.approx(5.0, abs=3 * DT)


def test_turning_in_place_is_motion_not_a_stop() -> None:
    task = _task([[1.0, 0.0], [1.0, 1.0]])
    turn = np.column_stack([np.ones(200), np.zeros(200), np.linspace(0, math.pi / 2, 200)])
    poses = np.vstack([_line(0.0, 1.0, 0.5), turn])
    assert _metrics(task, poses)["stops"] == 0


def test_a_run_given_up_has_no_completion_time() -> None:
    m = _metrics(_task([[2.0, 0.0]]), _line(0.0, 1.0, 0.5), completed=False)
    assert math.isnan(m["completion_time_s"]) and m["completed"] == 0.0
    assert m["final_error_mm"] == pytest.approx(1000.0, rel=1e-6)


def test_a_course_without_a_stop_mark_has_no_final_error() -> None:
    m = _metrics(_task([[2.0, 0.0]], stop=False), _line(0.0, 2.0, 0.5))
    assert math.isnan(m["final_error_mm"])


def _box(x: float, y: float) -> BoxConfig:
    return BoxConfig("box", (x, y), (0.2, 0.2, 0.5), 0.0, (0.5, 0.5, 0.5))


def test_driving_through_a_box_is_one_collision_touching_again_later_another() -> None:
    room = dataclasses.replace(ROOM, boxes=(_box(1.0, 0.0),))
    poses = _line(0.0, 2.0, 0.5)
    assert _metrics(_task([[2.0, 0.0]]), poses, room)["collisions"] == 1
    # Just clear of it: the footprint's half width (0.275 m) plus the box's 0.1 m.
    clear = _line(0.0, 2.0, 0.5, y=0.38)
    assert _metrics(_task([[2.0, 0.0]]), clear, room)["collisions"] == 0
    grazing = _line(0.0, 2.0, 0.5, y=0.37)
    assert _metrics(_task([[2.0, 0.0]]), grazing, room)["collisions"] == 1
    # In, out for 1 s (longer than an episode's quiet time), in again: two.
    back = np.vstack([_line(0.0, 1.0, 0.5), _line(1.0, 0.2, 0.5), _rest(np.array([0.2, 0, 0]),
                      1.0), _line(0.2, 1.0, 0.5)])  # fmt: skip
    assert _metrics(_task([[2.0, 0.0]]), back, room)["collisions"] == 2


def test_a_turning_footprint_hits_a_box_at_its_corner() -> None:
    # At rest 0.5 m from a box's edge ... the base's half diagonal is 0.43 m:
    # turning 45 degrees swings a corner 0.43 m out, not into a box 0.45 m away.
    room = dataclasses.replace(ROOM, boxes=(_box(0.0, 0.275 + 0.17 + 0.1),))
    turn = np.column_stack([np.zeros(100), np.zeros(100), np.linspace(0, math.pi / 4, 100)])
    assert _metrics(_task([[0.0, 0.0]]), turn, room)["collisions"] == 0
    room = dataclasses.replace(ROOM, boxes=(_box(0.0, 0.275 + 0.1 + 0.1),))
    assert _metrics(_task([[0.0, 0.0]]), turn, room)["collisions"] == 1


def test_a_walking_person_who_walks_into_the_robot_is_a_collision() -> None:
    # The robot at rest; a person walks along y = 0.4 (clear: 0.275 + 0.2 > 0.4
    # fails), and one along y = 0.6 (clear).
    def walker(y: float) -> PersonConfig:
        return PersonConfig("p", ((-2.0, y), (2.0, y)), 1.0, False, 0.2, 1.7, (1, 0, 0))

    still = _rest(np.zeros(3), 4.0)
    near = dataclasses.replace(ROOM, people=(walker(0.4),))
    far = dataclasses.replace(ROOM, people=(walker(0.6),))
    assert _metrics(_task([[0.0, 0.0]]), still, near)["collisions"] == 1
    assert _metrics(_task([[0.0, 0.0]]), still, far)["collisions"] == 0


def test_the_walls_are_obstacles() -> None:
    room = dataclasses.replace(ROOM, origin_m=(-1.0, -1.0), size_m=(2.5, 2.0))
    assert _metrics(_task([[2.0, 0.0]]), _line(0.0, 1.0, 0.5), room)["collisions"] == 0
    assert _metrics(_task([[2.0, 0.0]]), _line(0.0, 1.5, 0.5), room)["collisions"] == 1


# -- task files -------------------------------------------------------------------------


def test_the_shipped_tasks_read_and_their_obstacles_join_the_room() -> None:
    for f in sorted(Path("config/tasks").glob("*.toml")):
        task = read_task(f)
        assert len(task.waypoints) >= 1
    cfg = with_task_room(parse_config({"operator": {"source": "move_and_wait",
                                     "task": {"file": "config/tasks/course.toml"}}}))  # fmt: skip
    names = [b.name for b in cfg.remote.room.boxes]
    assert "door_wall_west" in names and "table" in names
    # The course at rest at its start touches nothing.
    course = read_task(Path("config/tasks/course.toml"))
    m = task_metrics(course, cfg.remote.room, cfg.robot, np.arange(2) * 0.1,
                     np.zeros((2, 3)), completed=False)  # fmt: skip
    assert m["collisions"] == 0


def test_a_bad_task_file_is_refused_naming_the_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[task]\nwaypoints = [[1.0, "x"]]\n')
    with pytest.raises(ConfigError, match=r"task\.waypoints\[0\]"):
        read_task(bad)
    bad.write_text("[task]\nwaypoints = [[1.0, 0.0]]\nspeed = 3\n")
    with pytest.raises(ConfigError, match=r"task\.speed"):
        read_task(bad)
    with pytest.raises(ConfigError, match=r"operator\.task\.file"):
        read_task(tmp_path / "missing.toml")
    # The loader knows no source or display names: the operator checks them at its start.
    with pytest.raises(ConfigError, match=r"operator\.source"):
        check_names(parse_config({"operator": {"source": "pursuit"}}))  # no task file
    with pytest.raises(ConfigError, match=r"operator\.task\.display"):
        check_names(parse_config({"operator": {"task": {"display": "psychic"}}}))


def test_every_command_source_and_display_mode_is_registered() -> None:
    assert {"raster", "waypoints", "keyboard", "web", "pursuit", "move_and_wait"} <= set(SOURCES)
    assert {"delayed", "ekf", "asekf", "asekf_dyn", "landing"} <= set(DISPLAYS)
    cfg = parse_config({"operator": {"source": "move_and_wait",
                                     "task": {"file": "config/tasks/stop.toml"}}})  # fmt: skip
    src = make_source(cfg.operator, cfg.robot, cfg.operator.command_dt_s)
    assert isinstance(src, MoveAndWaitDriver) and src.display_mode == "landing"


# -- the operator models on a synthetic plant ------------------------------------------------

CMD_DT = 0.02


def _driver(cls: type[PursuitDriver], waypoints: list[list[float]], **kw: float) -> PursuitDriver:
    args = (np.array(waypoints, dtype=float), "delayed", kw.pop("reaction_time_s", 0.25),
            0.5, 0.5, 0.05, 2.0, 1.0, kw.pop("timeout_s", 120.0))  # fmt: skip
    if cls is MoveAndWaitDriver:
        return MoveAndWaitDriver(*args, wait_uncertainty_m=0.1, resume_fraction=0.5,
                                 wait_feedback_age_s=0.5)  # fmt: skip
    return cls(*args)


def _drive(driver: PursuitDriver, delay_s: float, delayed: bool, seconds: float = 60.0):
    """Drive a unicycle plant (the motion model, commands applied at once) with
    ``driver`` steering on its pose ``delay_s`` old (``delayed``: shown as it
    is, with the motion since as its uncertainty) or on the true pose, certain.
    Returns the poses and the commands, one a command tick."""
    x = np.zeros(3)
    lag = round(delay_s / CMD_DT)
    history: deque[np.ndarray] = deque([x.copy()] * (lag + 1), maxlen=lag + 1)
    sent: deque[np.ndarray] = deque([np.zeros(2)] * max(lag, 1), maxlen=max(lag, 1))
    poses, cmds = [x.copy()], []
    for k in range(round(seconds / CMD_DT)):
        if delayed:
            unseen = unseen_motion_m(np.array(sent)[-lag:] if lag else np.zeros((0, 2)),
                                     CMD_DT, 0.325)  # fmt: skip
            shown = Shown(history[0].copy(), k * CMD_DT, 0.0, unseen)
        else:
            shown = Shown(x.copy(), k * CMD_DT, 0.0, 0.0)
        u = np.array(driver.next(shown.pose, shown))
        x = motion.step(x, u, CMD_DT)
        history.append(x.copy())
        sent.append(u)
        poses.append(x.copy())
        cmds.append(u)
        if driver.done:
            break
    return np.array(poses), np.array(cmds)


@pytest.mark.parametrize("cls", [PursuitDriver, MoveAndWaitDriver])
def test_an_operator_model_drives_a_course_it_sees_now_without_stopping(cls) -> None:
    course = [[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
    d = _driver(cls, course)
    poses, cmds = _drive(d, 0.0, delayed=False)
    assert d.done and not d.gave_up
    # On the mark within its tolerance (0.05 m) plus what a reaction time late adds.
    assert np.hypot(*(poses[-1, :2] - [0.0, 1.0])) < 0.1
    assert np.all(np.abs(cmds[:, 0]) <= 0.5 + 1e-12) and np.all(np.abs(cmds[:, 1]) <= 0.5 + 1e-12)
    # It reacted a reaction time late: nothing for the first 0.25 s.
    assert np.all(cmds[: round(0.24 / CMD_DT)] == 0.0) and np.any(cmds[round(0.3 / CMD_DT)])
    if isinstance(d, MoveAndWaitDriver):
        assert d.stops == 0  # a certain display: never waits
    # Within a few seconds of the ideal (3 m at 0.5 m/s plus two 90-degree turns).
    assert len(cmds) * CMD_DT < 3.0 / 0.5 + 2 * (math.pi / 2) / 0.5 + 3.0


def test_the_move_and_wait_driver_waits_on_a_delayed_display_and_gets_there() -> None:
    course = [[2.0, 0.0]]
    d = _driver(MoveAndWaitDriver, course)
    poses, cmds = _drive(d, 0.5, delayed=True)
    assert isinstance(d, MoveAndWaitDriver)
    assert d.done and d.stops >= 3  # 2 m in moves of about 0.1 m of uncertainty each
    assert np.hypot(*(poses[-1, :2] - [2.0, 0.0])) < 0.1
    # Moves and waits: stretches of zero command between stretches of motion.
    moving = cmds[:, 0] > 0
    assert np.count_nonzero(np.diff(moving.astype(int)) == 1) >= 3


def test_the_pursuit_driver_on_a_delayed_display_overshoots_the_mark() -> None:
    # It does not wait: the delayed pose reaches the mark 0.5 s after the robot
    # did, and the robot has gone on: what move-and-wait avoids.
    course = [[2.0, 0.0]]
    pursuit = _driver(PursuitDriver, course)
    poses, _ = _drive(pursuit, 0.5, delayed=True)
    waiter = _driver(MoveAndWaitDriver, course)
    poses_w, _ = _drive(waiter, 0.5, delayed=True)
    over = np.hypot(*(poses[-1, :2] - [2.0, 0.0]))
    over_w = np.hypot(*(poses_w[-1, :2] - [2.0, 0.0]))
    assert over > 2 * over_w and over > 0.05


def test_an_operator_model_gives_up_at_its_timeout() -> None:
    d = _driver(PursuitDriver, [[50.0, 0.0]], timeout_s=5.0)
    _, cmds = _drive(d, 0.0, delayed=False, seconds=20.0)
    assert d.gave_up and d.done
    assert len(cmds) * CMD_DT == pytest.approx(5.0, abs=3 * CMD_DT)
    assert d.next(np.zeros(3), Shown(np.zeros(3), 6.0, 0.0, 0.0)) == (0.0, 0.0)


def test_the_move_and_wait_driver_waits_for_a_frozen_display() -> None:
    d = _driver(MoveAndWaitDriver, [[2.0, 0.0]], reaction_time_s=0.0)
    assert d.next(np.zeros(3), Shown(np.zeros(3), 0.0, 0.0, 0.0))[0] > 0
    assert d.next(np.zeros(3), Shown(np.zeros(3), 0.02, 0.6, 0.0)) == (0.0, 0.0)
    assert isinstance(d, MoveAndWaitDriver) and d.stops == 1
    assert d.next(np.zeros(3), Shown(np.zeros(3), 0.04, 0.0, 0.0))[0] > 0


def test_a_task_file_is_read_bounded_and_its_sizes_are_too(tmp_path: Path) -> None:
    """A task file of /dev/zero read until memory ran out (issue 31)."""
    for path in (Path("/dev/zero"), tmp_path):
        with pytest.raises(ConfigError) as info:
            read_task(path)
        assert (info.value.key, info.value.value) == ("operator.task.file", str(path))
    bad = tmp_path / "far.toml"
    bad.write_text("[task]\nwaypoints = [[1.0, 0.0], [1e12, 0.0]]\n")
    with pytest.raises(ConfigError, match=r"task\.waypoints\[1\]"):
        read_task(bad)
    box = ('{ name = "b", center_m = [1.0, 1.0], size_m = [0.1, 0.1, 0.1], yaw_rad = 0.0, '
           "color_rgb = [0.5, 0.5, 0.5] }")  # fmt: skip
    bad.write_text(f"boxes = [{', '.join([box] * 1001)}]\n[task]\nwaypoints = [[1.0, 0.0]]\n")
    with pytest.raises(ConfigError, match=r"boxes = '1001 items': at most 1000"):
        read_task(bad)
