"""The room around the simulated robot: walls, fixed boxes and walking people.

A :class:`World` is built into an existing pybullet client from a
:class:`~tp_common.config.RoomConfig`. Everything in it has zero mass, so Bullet
treats it as static: the robot pushes against it and cannot move it. People are
kinematic: :meth:`World.place_people` puts them where their scripted paths say
they are at a given simulation time (a teleport, not a force), so their motion is
a pure function of time and two worlds built from one configuration show the
same scene at the same time (the camera renders in its own copy).

The one model of the room: the robot's simulation drives in it, and the
renderer (:mod:`tp_common.model.render`) builds its own copy for the robot's
camera and for the operator's predicted view.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import pybullet as p

from tp_common.config import BoxConfig, PersonConfig, RoomConfig
from tp_common.model.people import ScriptedPath


def _yaw_quaternion(yaw_rad: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(0.5 * yaw_rad), math.cos(0.5 * yaw_rad))


def _rgba(rgb: Iterable[float]) -> list[float]:
    return [*rgb, 1.0]


class World:
    """Walls, boxes and people of a room, built into the pybullet client ``client_id``.

    Parameters
    ----------
    room : RoomConfig
        What to build (m, rad).
    client_id : int
        The pybullet physics client to build it in (its floor is the caller's).

    Attributes
    ----------
    obstacles : dict of int to str
        Body id to name of everything built (walls are ``"wall -x"`` and so on).
    """

    def __init__(self, room: RoomConfig, client_id: int) -> None:
        self._cid = client_id
        self.obstacles: dict[int, str] = {}
        self._people: list[tuple[int, ScriptedPath, float]] = []
        ox, oy = room.origin_m
        sx, sy = room.size_m
        t, h = room.wall_thickness_m, room.wall_height_m
        # The walls stand outside the floor rectangle; the two along y run past the
        # corners so that the room is closed.
        walls = (
            ("wall -x", (ox - t / 2, oy + sy / 2), (t, sy + 2 * t)),
            ("wall +x", (ox + sx + t / 2, oy + sy / 2), (t, sy + 2 * t)),
            ("wall -y", (ox + sx / 2, oy - t / 2), (sx, t)),
            ("wall +y", (ox + sx / 2, oy + sy + t / 2), (sx, t)),
        )
        for name, (cx, cy), (lx, ly) in walls:
            self._box(name, (cx, cy, h / 2), (lx, ly, h), 0.0, room.wall_color_rgb)
        for box in room.boxes:
            self._add_box(box)
        for person in room.people:
            self._add_person(person)
        self.place_people(0.0)

    def _box(
        self,
        name: str,
        center: tuple[float, float, float],
        size: tuple[float, float, float],
        yaw_rad: float,
        rgb: Iterable[float],
    ) -> int:
        cid = self._cid
        half = [s / 2 for s in size]
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=half, rgbaColor=_rgba(rgb), physicsClientId=cid
        )
        body = p.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=col,
            baseVisualShapeIndex=vis,
            basePosition=center,
            baseOrientation=_yaw_quaternion(yaw_rad),
            physicsClientId=cid,
        )
        self.obstacles[body] = name
        return body

    def _add_box(self, box: BoxConfig) -> None:
        cx, cy = box.center_m
        lx, ly, lz = box.size_m
        self._box(box.name, (cx, cy, lz / 2), (lx, ly, lz), box.yaw_rad, box.color_rgb)

    def _add_person(self, person: PersonConfig) -> None:
        cid = self._cid
        r, h = person.radius_m, person.height_m
        col = p.createCollisionShape(p.GEOM_CYLINDER, radius=r, height=h, physicsClientId=cid)
        vis = p.createVisualShape(
            p.GEOM_CYLINDER, radius=r, length=h, rgbaColor=_rgba(person.color_rgb),
            physicsClientId=cid,
        )  # fmt: skip
        body = p.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=col,
            baseVisualShapeIndex=vis,
            basePosition=(0.0, 0.0, h / 2),
            physicsClientId=cid,
        )
        self.obstacles[body] = person.name
        path = ScriptedPath(person.path_m, person.speed_mps, loop=person.loop)
        self._people.append((body, path, h / 2))

    @property
    def people(self) -> list[int]:
        """Body ids of the people, in configuration order."""
        return [body for body, _, _ in self._people]

    def place_people(self, t_s: float) -> None:
        """Move every person to where their path puts them at simulation time ``t_s`` (s)."""
        for body, path, z in self._people:
            x, y = path.at(t_s)
            p.resetBasePositionAndOrientation(
                body, (x, y, z), (0.0, 0.0, 0.0, 1.0), physicsClientId=self._cid
            )


__all__ = ["World"]
