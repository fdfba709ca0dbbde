"""Tasks an operator drives, and what it achieved: the task metrics.

A task file (``config/tasks/*.toml``) describes a course in the room:

```toml
[task]
name = "course"
description = "..."
start_m = [0.0, 0.0]        # where the robot starts (the course's centre line begins here)
waypoints = [[1.0, -0.45], [2.5, -0.45]]   # the centre line, in order (m)
stop = true                 # the last waypoint is a mark to stop at

[[boxes]]                   # obstacles the task adds to the room (as [[remote.room.boxes]])
name = "door_west"
center_m = [1.19, 1.3]
size_m = [0.375, 0.1, 2.0]
yaw_rad = 0.0
color_rgb = [0.6, 0.6, 0.6]
```

:func:`task_metrics` is the one place the task metrics are computed, a pure
function over a trajectory (the truth, sampled evenly), live and offline:

* ``completion_time_s``: from the start to the end of the robot's last motion,
  when the operator finished the course (NaN when it gave up);
* ``collisions``: contact episodes of the robot's footprint with a box, a wall or
  a walking person (:class:`~tp_common.collisions.CollisionCounter`);
* ``path_error_rmse_mm``: RMS distance of the robot's centre from the course's
  centre line, over the run up to its completion;
* ``stops``: pauses of the robot (at rest for at least :data:`STOP_MIN_S`)
  between its first and its last motion (move-and-wait's waits);
* ``final_error_mm``: distance from the robot's final position to the stop mark
  (NaN for a course without one).

:class:`RoomContact` is the offline plant's contact response on the same
geometry: what the metrics count as a contact is what stops the robot.

Geometry is planar: the footprint is the base's rectangle (``[robot]
base_length_m`` x ``base_width_m``, centred on the pose), boxes their
rectangles, walls the slabs around the floor, people discs at their scripted
positions (:class:`~tp_common.model.people.ScriptedPath`) at the simulation time
of each sample.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tp_common.collisions import COLLISION_QUIET_S, CollisionCounter
from tp_common.config import (
    MAX_ARRAY_ITEMS,
    MAX_EXTENT_M,
    BoxConfig,
    ConfigError,
    RobotConfig,
    RoomConfig,
    RunConfig,
    convert,
    read_toml,
)
from tp_common.model.people import ScriptedPath

#: A robot slower than this (m/s, a tenth of its top speed) and turning slower
#: than :data:`REST_YAW_RATE_RADPS` is at rest: a driver who stops waits
#: while the wheels run down (their lag, 0.15 s), and a robot creeping at the
#: end of that is not driving.
REST_SPEED_MPS = 0.05
REST_YAW_RATE_RADPS = 0.05
#: A rest this long (s) between motions is a stop (a pause of the driver:
#: move-and-wait's waits last a round trip of the delay and a reaction time;
#: a reversal of the command passes through rest in a few tens of ms).
STOP_MIN_S = 0.1
#: The metrics :func:`task_metrics` returns, in order.
TASK_METRICS = (
    "completion_time_s",
    "collisions",
    "path_error_rmse_mm",
    "stops",
    "final_error_mm",
)


@dataclass(frozen=True)
class Task:
    """A task: a course's centre line from ``start_m`` through ``waypoints``
    ((k, 2), m), a stop mark at its end if ``stop``, and the boxes it adds to the
    room."""

    name: str
    description: str
    start_m: tuple[float, float]
    waypoints: np.ndarray
    stop: bool
    boxes: tuple[BoxConfig, ...]

    @property
    def centre_line(self) -> np.ndarray:
        """The centre line (k + 1, 2): the start, then the waypoints (m)."""
        return np.vstack([np.asarray(self.start_m)[None, :], self.waypoints])

    @property
    def mark(self) -> np.ndarray | None:
        """The stop mark (2,) (m), if the course ends at one."""
        return np.array(self.waypoints[-1]) if self.stop else None


def _point(value: Any, key: str, path: Path) -> tuple[float, float]:
    if (
        not isinstance(value, list)
        or len(value) != 2
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        or not all(math.isfinite(v) and abs(v) <= MAX_EXTENT_M for v in value)
    ):
        raise ConfigError(key, value, f"must be [x, y], two numbers within {MAX_EXTENT_M:g} m "
                          f"(in {path})")  # fmt: skip
    return float(value[0]), float(value[1])


def read_task(path: Path) -> Task:
    """Read and check a task file.

    Raises
    ------
    ConfigError
        Naming the key of the first bad value (``operator.task.file`` for the
        file itself).
    """
    raw = read_toml(path, "operator.task.file")
    for k, v in raw.items():
        if k not in {"task", "boxes"}:
            raise ConfigError(f"task {path}: {k}", v, "unknown section (task, boxes)")
    t = raw.get("task")
    if not isinstance(t, dict):
        raise ConfigError("operator.task.file", str(path), "has no [task] table")
    for k, v in t.items():
        if k not in {"name", "description", "start_m", "waypoints", "stop"}:
            raise ConfigError(f"task.{k}", v, f"unknown key (in {path})")
    wps = t.get("waypoints")
    if not isinstance(wps, list) or not wps:
        raise ConfigError("task.waypoints", wps, f"must be a non-empty list of [x, y] (in {path})")
    if len(wps) > MAX_ARRAY_ITEMS:
        raise ConfigError("task.waypoints", f"{len(wps)} items", f"at most {MAX_ARRAY_ITEMS}")
    points = [_point(w, f"task.waypoints[{i}]", path) for i, w in enumerate(wps)]
    start = _point(t.get("start_m", [0.0, 0.0]), "task.start_m", path)
    stop = t.get("stop", False)
    if not isinstance(stop, bool):
        raise ConfigError("task.stop", stop, f"must be true or false (in {path})")
    boxes_raw = raw.get("boxes", [])
    if not isinstance(boxes_raw, list):
        raise ConfigError("boxes", boxes_raw, f"must be an array of tables (in {path})")
    if len(boxes_raw) > MAX_ARRAY_ITEMS:
        raise ConfigError("boxes", f"{len(boxes_raw)} items", f"at most {MAX_ARRAY_ITEMS}")
    boxes = tuple(convert(b, BoxConfig, f"boxes[{i}]") for i, b in enumerate(boxes_raw))
    return Task(
        name=str(t.get("name", path.stem)),
        description=str(t.get("description", "")),
        start_m=start,
        waypoints=np.array(points),
        stop=stop,
        boxes=boxes,
    )


# -- geometry ------------------------------------------------------------------------

#: How far (m) the footprint may sink into an obstacle before the contact
#: response refuses a step (:class:`RoomContact`): a robot held at an obstacle
#: rests touching it, as contacts in a physics engine rest at a small
#: penetration, so the contact is seen (and counted) by :func:`contacts`; a
#: millimetre is a step at the top speed at 500 Hz.
CONTACT_SKIN_M = 0.001


def _rect_depth(
    c: np.ndarray, yaw: np.ndarray, half: tuple[float, float],
    bc: np.ndarray, byaw: np.ndarray | float, bhalf: np.ndarray,
) -> np.ndarray:  # fmt: skip
    """Penetration depth (m) of rectangles (centres ``c`` (k, 2), headings ``yaw``
    (k,), half sizes ``half``) into rectangles ``bc`` (2,) or (k, 2), ``byaw``
    (scalar or (k,)), ``bhalf`` (2,) or (k, 2): the least overlap over the four
    edge normals of the separating axis test, (k,). At least 0 where they
    overlap or touch, negative where an axis separates them."""
    bc, bhalf = np.asarray(bc, dtype=float), np.asarray(bhalf, dtype=float)
    dx, dy = bc[..., 0] - c[:, 0], bc[..., 1] - c[:, 1]
    ca, sa = np.cos(yaw), np.sin(yaw)
    cb, sb = np.cos(byaw), np.sin(byaw)
    # The axes' dot products: a0.b0 = a1.b1 = cos(yaw - byaw), a0.b1 = -a1.b0 = sin.
    C, S = np.abs(ca * cb + sa * sb), np.abs(sa * cb - ca * sb)
    hx, hy, bx, by = half[0], half[1], bhalf[..., 0], bhalf[..., 1]
    # On each axis: the two half widths projected, less the centres' distance.
    depth = hx + bx * C + by * S - np.abs(dx * ca + dy * sa)  # the robot's axes
    depth = np.minimum(depth, hy + bx * S + by * C - np.abs(-dx * sa + dy * ca))
    depth = np.minimum(depth, bx + hx * C + hy * S - np.abs(dx * cb + dy * sb))  # the box's
    return np.minimum(depth, by + hx * S + hy * C - np.abs(-dx * sb + dy * cb))


def _disc_depth(
    c: np.ndarray, yaw: np.ndarray, half: tuple[float, float],
    pc: np.ndarray, radius: np.ndarray | float,
) -> np.ndarray:  # fmt: skip
    """Penetration depth (m) of rectangles (as :func:`_rect_depth`) and discs at
    ``pc`` (k, 2) of ``radius`` (scalar or (k,)), (k,): the radius less the
    distance from the rectangle, more the deeper the disc's centre is inside it."""
    d = pc - c
    ca, sa = np.cos(yaw), np.sin(yaw)
    lx, ly = ca * d[:, 0] + sa * d[:, 1], -sa * d[:, 0] + ca * d[:, 1]
    qx, qy = lx - np.clip(lx, -half[0], half[0]), ly - np.clip(ly, -half[1], half[1])
    inside = np.minimum(half[0] - np.abs(lx), half[1] - np.abs(ly))
    return radius + np.where((qx == 0) & (qy == 0), inside, -np.hypot(qx, qy))


def _rect_overlap(
    c: np.ndarray, yaw: np.ndarray, half: tuple[float, float],
    bc: np.ndarray, byaw: float, bhalf: tuple[float, float],
) -> np.ndarray:  # fmt: skip
    """Whether rectangles (as :func:`_rect_depth`) overlap or touch the fixed
    rectangle ``bc``, ``byaw``, ``bhalf``, (k,) booleans."""
    return _rect_depth(c, yaw, half, bc, byaw, np.asarray(bhalf)) >= 0.0


def _disc_overlap(
    c: np.ndarray, yaw: np.ndarray, half: tuple[float, float], pc: np.ndarray, radius: float
) -> np.ndarray:
    """Whether rectangles (as :func:`_rect_depth`) touch discs at ``pc`` (k, 2)."""
    return _disc_depth(c, yaw, half, pc, radius) >= 0.0


def _walls(room: RoomConfig) -> list[tuple[str, np.ndarray, tuple[float, float]]]:
    """The four walls as (name, centre, half sizes) of axis-aligned slabs outside
    the floor rectangle."""
    (x0, y0), (sx, sy), t = room.origin_m, room.size_m, room.wall_thickness_m
    h = 0.5 * t
    return [
        ("wall south", np.array([x0 + sx / 2, y0 - h]), (sx / 2 + t, h)),
        ("wall north", np.array([x0 + sx / 2, y0 + sy + h]), (sx / 2 + t, h)),
        ("wall west", np.array([x0 - h, y0 + sy / 2]), (h, sy / 2 + t)),
        ("wall east", np.array([x0 + sx + h, y0 + sy / 2]), (h, sy / 2 + t)),
    ]


def contacts(
    room: RoomConfig, robot: RobotConfig, sim_t_s: np.ndarray, poses: np.ndarray
) -> dict[str, np.ndarray]:
    """For each obstacle of the room (box, wall, person) that the footprint at
    ``poses`` (k, 3) ever touches, the samples (k,) at which it does; people are
    where their scripts put them at ``sim_t_s`` (k,) (s)."""
    c, yaw = poses[:, :2], poses[:, 2]
    half = (0.5 * robot.base_length_m, 0.5 * robot.base_width_m)
    out: dict[str, np.ndarray] = {}
    for box in room.boxes:
        bhalf = (0.5 * box.size_m[0], 0.5 * box.size_m[1])
        hit = _rect_overlap(c, yaw, half, np.asarray(box.center_m[:2]), box.yaw_rad, bhalf)
        if hit.any():
            out[box.name] = hit
    for name, wc, whalf in _walls(room):
        hit = _rect_overlap(c, yaw, half, wc, 0.0, whalf)
        if hit.any():
            out[name] = hit
    for person in room.people:
        path = ScriptedPath(person.path_m, person.speed_mps, loop=person.loop)
        pc = np.array([path.at(float(t)) for t in sim_t_s])
        hit = _disc_overlap(c, yaw, half, pc, person.radius_m)
        if hit.any():
            out[person.name] = hit
    return out


class RoomContact:
    """The contact response of a robot without a physics engine (the offline
    plant's, :class:`~tp_common.model.plant.Plant`): which of its steps the room
    lets it take.

    A step from pose ``x_from`` to ``x_to`` is refused when it would make the
    footprint penetrate an obstacle (a box, a wall, a walking person where its
    script puts it at the step's end) deeper than it already is and deeper than
    :data:`CONTACT_SKIN_M`. Any other step is allowed: backing out, turning
    away, moving along while touching without sinking in. A person who walks
    into a robot at rest is not pushed away by it (nor it by them); the robot
    may then move only so as not to sink deeper.

    The geometry is :func:`contacts`' (the footprint's rectangle, the boxes' and
    walls' rectangles, the people's discs), so what stops the robot is what the
    task metrics count as a contact.

    Parameters
    ----------
    room, robot : the room (its boxes, walls and people) and the footprint.
    """

    def __init__(self, room: RoomConfig, robot: RobotConfig) -> None:
        self._half = (0.5 * robot.base_length_m, 0.5 * robot.base_width_m)
        #: The footprint's circumscribed radius (m): the broad phase.
        self._reach = math.hypot(*self._half)
        rects = [(np.asarray(b.center_m[:2], dtype=float), b.yaw_rad,
                  (0.5 * b.size_m[0], 0.5 * b.size_m[1])) for b in room.boxes]  # fmt: skip
        rects += [(c, 0.0, h) for _, c, h in _walls(room)]
        self._centre = np.array([r[0] for r in rects]).reshape(-1, 2)
        self._yaw = np.array([r[1] for r in rects])
        self._bhalf = np.array([r[2] for r in rects]).reshape(-1, 2)
        # Axis-aligned bounds of each rectangle, grown by the footprint's reach
        # and a centimetre: a pose outside all of them touches no rectangle.
        c, s = np.abs(np.cos(self._yaw)), np.abs(np.sin(self._yaw))
        ext = np.stack([c * self._bhalf[:, 0] + s * self._bhalf[:, 1],
                        s * self._bhalf[:, 0] + c * self._bhalf[:, 1]], axis=1)  # fmt: skip
        grow = ext + self._reach + 0.01
        self._lo, self._hi = self._centre - grow, self._centre + grow
        self._people = [
            (ScriptedPath(p.path_m, p.speed_mps, loop=p.loop), p.radius_m) for p in room.people
        ]

    def allows(self, x_from: np.ndarray, x_to: np.ndarray, sim_t_s: float) -> bool:
        """Whether the room lets the robot step from ``x_from`` to ``x_to`` (3,)
        (m, m, rad), the step ending at simulation time ``sim_t_s`` (s)."""
        return bool(self.allowed(x_from, np.asarray(x_to, dtype=float)[None, :], sim_t_s)[0])

    def allowed(self, x_from: np.ndarray, x_to: np.ndarray, sim_t_s: float) -> np.ndarray:
        """:meth:`allows` for several candidate ends ``x_to`` (k, 3) of a step
        from ``x_from`` (3,): (k,) booleans."""
        poses = np.vstack([np.asarray(x_from, dtype=float)[None, :], x_to])  # (1 + k, 3)
        ok = np.ones(len(x_to), dtype=bool)
        p = poses[:, :2]
        near = np.flatnonzero(
            ((p.max(0) >= self._lo) & (p.min(0) <= self._hi)).all(axis=1)
            if len(self._centre)
            else np.zeros(0, dtype=int)
        )
        if len(near):
            # Every near rectangle against every pose at once: (n near, 1 + k).
            n, m = len(near), len(poses)
            depth = _rect_depth(
                np.tile(p, (n, 1)), np.tile(poses[:, 2], n), self._half,
                np.repeat(self._centre[near], m, axis=0), np.repeat(self._yaw[near], m),
                np.repeat(self._bhalf[near], m, axis=0),
            ).reshape(n, m)  # fmt: skip
            bound = np.maximum(depth[:, :1], CONTACT_SKIN_M)
            ok &= (depth[:, 1:] <= bound).all(axis=0)
        for path, radius in self._people:
            px, py = path.at(sim_t_s)
            if math.hypot(px - poses[0, 0], py - poses[0, 1]) > self._reach + radius + 0.05:
                continue  # a step is a millimetre or two: nowhere near this person
            depth = _disc_depth(p, poses[:, 2], self._half, np.array([[px, py]]), radius)
            ok &= depth[1:] <= max(float(depth[0]), CONTACT_SKIN_M)
        return ok


def distance_to_polyline(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance (k,) (m) of ``points`` (k, 2) from the polyline ``line`` (n, 2)."""
    if len(line) == 1:
        return np.hypot(*(points - line[0]).T)
    best = np.full(len(points), np.inf)
    for a, b in itertools.pairwise(line):
        ab = b - a
        L2 = float(ab @ ab)
        s = np.clip((points - a) @ ab / L2, 0.0, 1.0) if L2 > 0 else np.zeros(len(points))
        q = a + s[:, None] * ab
        best = np.minimum(best, np.hypot(*(points - q).T))
    return best


def task_metrics(
    task: Task,
    room: RoomConfig,
    robot: RobotConfig,
    t_s: np.ndarray,
    poses: np.ndarray,
    *,
    completed: bool,
    sim_t_s: np.ndarray | None = None,
) -> dict[str, float]:
    """The task metrics (:data:`TASK_METRICS`, and ``completed`` 1/0) of one run.

    Parameters
    ----------
    task, room, robot : the course, the room it is in (its boxes included) and the
        robot's footprint.
    t_s : (k,) times of the samples since the task started (s), increasing.
    poses : (k, 3) the robot's true poses then (m, m, rad).
    completed : whether the operator finished the course (not given up).
    sim_t_s : (k,) the robot simulation's times of the samples (s), where the
        walking people are; default ``t_s``.
    """
    t_s = np.asarray(t_s, dtype=float)
    poses = np.asarray(poses, dtype=float)
    nan = math.nan
    if len(t_s) < 2:
        return {**dict.fromkeys(TASK_METRICS, nan), "collisions": 0.0, "stops": 0.0,
                "completed": float(completed)}  # fmt: skip
    dt = np.diff(t_s)
    dt = np.where(dt > 0, dt, np.inf)
    speed = np.hypot(*np.diff(poses[:, :2], axis=0).T) / dt
    turn = np.abs(np.angle(np.exp(1j * np.diff(poses[:, 2])))) / dt
    moving = (speed > REST_SPEED_MPS) | (turn > REST_YAW_RATE_RADPS)  # (k - 1,) intervals
    idx = np.flatnonzero(moving)
    last = int(idx[-1]) + 1 if len(idx) else 0  # the sample at which motion ends
    end = last if completed else len(t_s) - 1
    completion = float(t_s[last] - t_s[0]) if completed else nan
    # Stops: rests of at least STOP_MIN_S between the first and the last motion.
    stops = 0
    if len(idx) > 1:
        gaps = np.flatnonzero(np.diff(idx) > 1)
        for g in gaps:
            rest_from, rest_to = idx[g] + 1, idx[g + 1]  # samples at rest between them
            if t_s[rest_to] - t_s[rest_from] >= STOP_MIN_S:
                stops += 1
    dist = distance_to_polyline(poses[: end + 1, :2], task.centre_line)
    path_rmse = float(np.sqrt(np.mean(dist**2))) * 1e3
    mark = task.mark
    final = float(np.hypot(*(poses[-1, :2] - mark))) * 1e3 if mark is not None else nan
    sim = t_s if sim_t_s is None else np.asarray(sim_t_s, dtype=float)
    touching = contacts(room, robot, sim, poses)
    step_s = float(np.median(np.diff(t_s)))
    counter = CollisionCounter(max(1, round(COLLISION_QUIET_S / step_s)))
    if touching:
        names = list(touching)
        hits = np.stack([touching[n] for n in names])
        for i in np.flatnonzero(hits.any(axis=0)):
            counter.update(int(i), [n for n, h in zip(names, hits[:, i], strict=True) if h])
    return {
        "completion_time_s": completion,
        "collisions": float(counter.count),
        "path_error_rmse_mm": path_rmse,
        "stops": float(stops),
        "final_error_mm": final,
        "completed": float(completed),
    }


def with_task_room(cfg: RunConfig) -> RunConfig:
    """``cfg`` with the obstacles of its task file (``[operator.task] file``)
    added to the room, so that every process of a run (the robot, the operator,
    the offline lab) has the same room. Boxes whose name is in the room already
    are not added again (a configuration written out and read back is the same).

    The loader's callers apply it (:func:`tp_common.cli.load_run_config`, the
    lab, the calibration tools): the loader cannot read a task file without
    importing this module, which builds on it.

    Raises
    ------
    ConfigError
        Naming ``operator.task.file`` when the file is missing or bad.
    """
    if not cfg.operator.task.file:
        return cfg
    task = read_task(Path(cfg.operator.task.file))
    room = cfg.remote.room
    names = {b.name for b in room.boxes}
    extra = tuple(b for b in task.boxes if b.name not in names)
    if not extra:
        return cfg
    room = dataclasses.replace(room, boxes=room.boxes + extra)
    return dataclasses.replace(cfg, remote=dataclasses.replace(cfg.remote, room=room))


__all__ = [
    "CONTACT_SKIN_M",
    "REST_SPEED_MPS",
    "STOP_MIN_S",
    "TASK_METRICS",
    "RoomContact",
    "Task",
    "contacts",
    "distance_to_polyline",
    "read_task",
    "task_metrics",
    "with_task_room",
]
