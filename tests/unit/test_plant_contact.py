"""The offline plant's contact response (tp_common.task.RoomContact in
tp_common.model.plant.Plant): it stops at what it hits, touching it, and
leaves when driven away."""

from __future__ import annotations

import dataclasses

import numpy as np

from tp_common.config import PersonConfig, parse_config
from tp_common.model.plant import INSTANT, Plant
from tp_common.task import CONTACT_SKIN_M, RoomContact, Task, contacts, task_metrics

CFG = parse_config({})
ROBOT = CFG.robot
HALF_L, HALF_W = 0.5 * ROBOT.base_length_m, 0.5 * ROBOT.base_width_m
DT = 0.002
# A room with walls only: the floor from (-1, -1) to (1.5, 1); the east wall's
# inner face is at x = 1.5.
WALLED = dataclasses.replace(CFG.remote.room, origin_m=(-1.0, -1.0), size_m=(2.5, 2.0),
                             boxes=(), people=())  # fmt: skip
OPEN = dataclasses.replace(WALLED, origin_m=(-10.0, -10.0), size_m=(20.0, 20.0))


def _plant(room, x0=(0.0, 0.0, 0.0), plant=INSTANT, seed: int = 0) -> Plant:
    return Plant(ROBOT, plant, DT, np.random.default_rng(seed), x0=np.array(x0),
                 contact=RoomContact(room, ROBOT))  # fmt: skip


def _drive(plant: Plant, v: float, w: float, seconds: float) -> np.ndarray:
    return np.array([plant.step(v, w).copy() for _ in range(round(seconds / DT))])


def test_driven_into_a_wall_it_stops_touching_it_and_stays_out() -> None:
    plant = _plant(WALLED)
    # 4 s at 0.5 m/s would take the centre to x = 2; the front reaches the wall
    # (x = 1.5) when the centre is at 1.5 - HALF_L.
    xs = _drive(plant, 0.5, 0.0, 4.0)
    front = xs[:, 0] + HALF_L
    assert front.max() <= 1.5 + CONTACT_SKIN_M + 1e-12  # never deeper than the skin
    assert front[-1] > 1.5  # resting on the wall: touching, so counted
    assert plant.blocked and plant.body == (0.0, 0.0)
    np.testing.assert_array_equal(xs[-500:], np.repeat(xs[-1:], 500, axis=0))  # held for 1 s
    # The wheels still turn at the commanded speed: they slip on the floor.
    assert abs(plant.drive.left * ROBOT.wheel_radius_m - 0.5) < 1e-9
    # The metrics see one collision, with the east wall.
    t = np.arange(len(xs)) * DT
    hits = contacts(WALLED, ROBOT, t, xs)
    assert list(hits) == ["wall east"]
    task = Task("t", "", (0.0, 0.0), np.array([[1.0, 0.0]]), True, ())
    assert task_metrics(task, WALLED, ROBOT, t, xs, completed=True)["collisions"] == 1


def test_driven_away_from_the_wall_it_leaves() -> None:
    plant, free = _plant(WALLED), _plant(OPEN)
    _drive(plant, 0.5, 0.0, 4.0)
    start = _drive(free, 0.5, 0.0, 4.0)[-1]
    held = plant.x.copy()
    back = _drive(plant, -0.5, 0.0, 2.0)
    free_back = np.diff(np.vstack([start, _drive(free, -0.5, 0.0, 2.0)])[:, 0])
    assert not plant.blocked
    # The wheels' speeds are the driver's throughout (slipping at the wall):
    # while they still turn forward the wall holds the robot, then it backs
    # off exactly as a robot in the open does, 0.8 m.
    np.testing.assert_allclose(back[-1, 0] - held[0], free_back[free_back < 0].sum(), atol=1e-9)
    assert held[0] - back[-1, 0] > 0.75


def test_it_may_turn_away_and_move_along_a_wall_it_touches_but_not_into_it() -> None:
    plant = _plant(WALLED)
    _drive(plant, 0.5, 0.0, 4.0)
    # Turning in place at the wall swings the front corners into it: refused.
    held = plant.x.copy()
    _drive(plant, 0.0, 0.5, 0.2)
    assert plant.blocked
    np.testing.assert_array_equal(plant.x, held)
    # Along the wall: a robot heading north with its left side on the west
    # wall (x = -1) drives on without sinking in.
    side = _plant(WALLED, x0=(-1.0 + HALF_W - 0.5 * CONTACT_SKIN_M, -0.3, np.pi / 2))
    alone = _plant(OPEN, x0=side.x)
    xs = _drive(side, 0.3, 0.0, 1.0)
    assert not side.blocked
    np.testing.assert_array_equal(xs, _drive(alone, 0.3, 0.0, 1.0))  # unhindered
    # Steering left (into that wall) while driving on is refused soon.
    _drive(side, 0.3, 0.3, 0.5)
    assert side.blocked
    ang = side.x[2]
    corner_x = side.x[0] - abs(np.cos(ang)) * HALF_L - abs(np.sin(ang)) * HALF_W
    assert corner_x >= -1.0 - CONTACT_SKIN_M - 1e-9


def _person(path, speed: float = 0.0, radius: float = 0.25) -> PersonConfig:
    return dataclasses.replace(CFG.remote.room.people[0], name="visitor", path_m=path,
                               speed_mps=speed, loop=False, radius_m=radius)  # fmt: skip


def test_it_stops_at_a_person_standing_in_its_way() -> None:
    room = dataclasses.replace(OPEN, people=(_person(((1.5, 0.0),)),))
    plant = _plant(room)
    xs = _drive(plant, 0.5, 0.0, 4.0)
    # The person's near edge is at x = 1.25: the front stops there, touching.
    front = xs[:, 0] + HALF_L
    assert 1.25 < front[-1] <= 1.25 + CONTACT_SKIN_M + 1e-12
    assert plant.blocked
    assert list(contacts(room, ROBOT, np.arange(len(xs)) * DT, xs)) == ["visitor"]


def test_it_waits_for_a_person_crossing_its_way_then_goes_on() -> None:
    # A person crossing the robot's line at x = 1.5 northwards at 0.5 m/s: in
    # its way (|y| < 0.525 m) from 0.75 s to 2.85 s; the robot's front reaches
    # them at about 2 s.
    room = dataclasses.replace(OPEN, people=(_person(((1.5, -0.9), (1.5, 3.0)), 0.5),))
    plant, alone = _plant(room), _plant(OPEN)
    xs = _drive(plant, 0.5, 0.0, 8.0)
    free = _drive(alone, 0.5, 0.0, 8.0)
    lost = free[-1, 0] - xs[-1, 0]
    assert 0.2 < lost < 0.5  # held up for about 0.9 s at 0.5 m/s
    assert not plant.blocked  # and went on once they had passed
    assert list(contacts(room, ROBOT, np.arange(len(xs)) * DT, xs)) == ["visitor"]


def test_the_plant_with_contact_is_deterministic_for_a_seed() -> None:
    plant_cfg = CFG.remote.plant_config  # the beam robot: lag and disturbance
    a = _drive(_plant(WALLED, plant=plant_cfg, seed=4), 0.5, 0.2, 5.0)
    b = _drive(_plant(WALLED, plant=plant_cfg, seed=4), 0.5, 0.2, 5.0)
    np.testing.assert_array_equal(a, b)
