"""The room: walls, boxes and walking people in the robot's world, and collisions."""

from __future__ import annotations

import dataclasses
import math

import pybullet as p
import pytest

from operator_site.paths import raster_path
from remote_site.collisions import CollisionCounter
from remote_site.sim import PEOPLE_PERIOD_S, RobotSim
from tp_common.config import (
    BoxConfig,
    ConfigError,
    RoomConfig,
    RunConfig,
    load_config,
    parse_config,
)
from tp_common.model.people import ScriptedPath

DT_S = 1.0 / 500.0


@pytest.fixture(scope="module")
def cfg() -> RunConfig:
    return load_config()


def _room_with_box_ahead(room: RoomConfig) -> RoomConfig:
    """The default room with nobody in it and a crate 1 m ahead of the robot."""
    crate = BoxConfig("test crate", (1.0, 0.0), (0.4, 0.8, 0.5), 0.0, (0.5, 0.5, 0.5))
    return dataclasses.replace(room, boxes=(crate,), people=())


def test_path_walks_back_and_forth_and_stops_at_its_end() -> None:
    there_and_back = ScriptedPath([(0.0, 0.0), (2.0, 0.0)], 0.5, loop=True)
    assert there_and_back.length_m == pytest.approx(4.0)
    assert there_and_back.at(0.0) == pytest.approx((0.0, 0.0))
    assert there_and_back.at(2.0) == pytest.approx((1.0, 0.0))
    assert there_and_back.at(5.0) == pytest.approx((1.5, 0.0))  # on the way back
    assert there_and_back.at(8.0 + 2.0) == pytest.approx((1.0, 0.0))  # a lap later
    once = ScriptedPath([(0.0, 0.0), (1.0, 0.0), (1.0, 1.0)], 1.0, loop=False)
    assert once.at(1.5) == pytest.approx((1.0, 0.5))
    assert once.at(100.0) == pytest.approx((1.0, 1.0))
    assert ScriptedPath([(3.0, 4.0)], 1.0, loop=True).at(7.0) == (3.0, 4.0)


def test_collision_counter_counts_episodes_not_steps() -> None:
    c = CollisionCounter(quiet_steps=10)
    assert c.update(1, {"wall"}) == ["wall"]
    for step in range(2, 50):  # scraping along the wall, with gaps shorter than 10 steps
        c.update(step, {"wall"} if step % 7 else set())
    assert c.count == 1
    assert sorted(c.update(100, {"wall", "table"})) == ["table", "wall"]
    assert c.count == 3
    assert c.by_obstacle == {"wall": 2, "table": 1}


def test_room_is_built_with_names(cfg: RunConfig) -> None:
    with RobotSim(cfg.robot, DT_S, room=cfg.remote.room) as sim:
        assert sim.world is not None
        names = set(sim.world.obstacles.values())
    assert {"wall -x", "wall +x", "wall -y", "wall +y"} <= names
    assert {b.name for b in cfg.remote.room.boxes} <= names
    assert {q.name for q in cfg.remote.room.people} <= names


def test_people_walk_their_paths_in_simulated_time(cfg: RunConfig) -> None:
    with RobotSim(cfg.robot, DT_S, room=cfg.remote.room) as sim:
        assert sim.world is not None
        body = sim.world.people[0]
        person = cfg.remote.room.people[0]
        path = ScriptedPath(person.path_m, person.speed_mps, loop=person.loop)
        before = p.getBasePositionAndOrientation(body, physicsClientId=sim.client_id)[0]
        for _ in range(500):
            sim.step(0.0, 0.0)
        after = p.getBasePositionAndOrientation(body, physicsClientId=sim.client_id)[0]
        assert math.dist(before[:2], after[:2]) == pytest.approx(person.speed_mps * 1.0, rel=0.01)
        # Where the path says at this time, to within the people's update period.
        assert after[:2] == pytest.approx(
            path.at(sim.time_s), abs=person.speed_mps * PEOPLE_PERIOD_S
        )


def test_driving_into_a_box_is_one_collision(cfg: RunConfig) -> None:
    room = _room_with_box_ahead(cfg.remote.room)
    counter = CollisionCounter(quiet_steps=round(0.5 / DT_S))
    with RobotSim(cfg.robot, DT_S, room=room) as sim:
        hits: list[str] = []
        step = 0

        def drive(v: float, seconds: float) -> None:
            nonlocal step
            for _ in range(round(seconds / DT_S)):
                sim.step(v, 0.0)
                step += 1
                hits.extend(counter.update(step, sim.touching()))

        drive(0.3, 1.0)
        assert hits == []  # the floor is not an obstacle
        drive(0.3, 2.5)  # the front reaches the crate after about 1.5 s and keeps pushing
        assert hits == ["test crate"]
        x, _, _ = sim.pose()
        # The crate does not give way: the base's front (half of 0.65 m ahead) is at it.
        assert x == pytest.approx(1.0 - 0.2 - cfg.robot.base_length_m / 2, abs=0.03)
        drive(-0.3, 1.5)
        drive(0.3, 2.0)
    assert hits == ["test crate", "test crate"]
    assert counter.count == 2


def test_the_operators_raster_scan_clears_the_default_room(cfg: RunConfig) -> None:
    # The real path, with the robot's default geometry errors and the people walking:
    # a default run never touches anything.
    path = raster_path(cfg.operator.raster, cfg.robot, DT_S)
    counter = CollisionCounter(quiet_steps=1)
    rc = cfg.remote
    with RobotSim(
        cfg.robot,
        DT_S,
        wheel_diameter_ratio=rc.wheel_diameter_ratio,
        wheelbase_scale=rc.wheelbase_scale,
        room=rc.room,
    ) as sim:
        xs, ys = [], []
        for tick in range(path.ticks):
            sim.step(*path.command(tick))
            if tick % 10 == 0:
                counter.update(tick, sim.touching())
                x, y, _ = sim.pose()
                xs.append(x)
                ys.append(y)
    assert counter.count == 0
    # It did drive the raster: about 2 m by 1.5 m.
    assert max(xs) - min(xs) == pytest.approx(2.0, abs=0.15)
    assert max(ys) - min(ys) == pytest.approx(1.5, abs=0.15)


@pytest.mark.parametrize(
    ("room", "key"),
    [
        ({"size_m": [5.0]}, "remote.room.size_m"),
        ({"wall_height_m": 0.0}, "remote.room.wall_height_m"),
        ({"boxes": [{"name": "b", "center_m": [0, 0], "size_m": [1, -1, 1], "yaw_rad": 0,
                     "color_rgb": [0, 0, 0]}]}, "remote.room.boxes[0].size_m"),
        ({"boxes": [{"name": "b", "center_m": [0, 0], "size_m": [1, 1, 1], "yaw_rad": 0,
                     "color_rgb": [0, 0, 2]}]}, "remote.room.boxes[0].color_rgb"),
        ({"people": [{"name": "p", "path_m": [[0, 0, 0]], "speed_mps": 1, "loop": True,
                      "radius_m": 0.2, "height_m": 1.7, "color_rgb": [0, 0, 0]}]},
         "remote.room.people[0].path_m"),
        ({"people": [{"name": "p", "path_m": [[0, 0]], "speed_mps": 1, "loop": "yes",
                      "radius_m": 0.2, "height_m": 1.7, "color_rgb": [0, 0, 0]}]},
         "remote.room.people[0].loop"),
    ],
)  # fmt: skip
def test_bad_room_names_the_key(room: dict, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config({"remote": {"room": room}})
    assert info.value.key == key
    assert "\n" not in str(info.value)


def test_a_users_boxes_replace_the_default_ones() -> None:
    box = {"name": "only", "center_m": [2, 2], "size_m": [1, 1, 1], "yaw_rad": 0.5,
           "color_rgb": [1, 0, 0]}  # fmt: skip
    cfg = parse_config({"remote": {"room": {"boxes": [box], "people": []}}})
    assert [b.name for b in cfg.remote.room.boxes] == ["only"]
    assert cfg.remote.room.people == ()
    assert cfg.remote.room.size_m == (5.0, 4.5)  # the rest from the default
