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

Geometry is planar: the footprint is the base's rectangle (``[robot]
base_length_m`` x ``base_width_m``, centred on the pose), boxes their
rectangles, walls the slabs around the floor, people discs at their scripted
positions (:class:`~tp_common.model.room.ScriptedPath`) at the simulation time
of each sample.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tp_common.collisions import COLLISION_QUIET_S, CollisionCounter
from tp_common.config import (
    BoxConfig,
    ConfigError,
    RobotConfig,
    RoomConfig,
    _convert,
)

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
        or not all(math.isfinite(v) for v in value)
    ):
        raise ConfigError(key, value, f"must be [x, y], two finite numbers (m) (in {path})")
    return float(value[0]), float(value[1])


def read_task(path: Path) -> Task:
    """Read and check a task file.

    Raises
    ------
    ConfigError
        Naming the key of the first bad value (``operator.task.file`` for the
        file itself).
    """
    try:
        with path.open("rb") as f:
            raw = tomllib.load(f)
    except OSError as exc:
        reason = exc.strerror or "cannot be read"
        raise ConfigError("operator.task.file", str(path), reason) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("operator.task.file", str(path), f"not valid TOML: {exc}") from None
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
    points = [_point(w, f"task.waypoints[{i}]", path) for i, w in enumerate(wps)]
    start = _point(t.get("start_m", [0.0, 0.0]), "task.start_m", path)
    stop = t.get("stop", False)
    if not isinstance(stop, bool):
        raise ConfigError("task.stop", stop, f"must be true or false (in {path})")
    boxes_raw = raw.get("boxes", [])
    if not isinstance(boxes_raw, list):
        raise ConfigError("boxes", boxes_raw, f"must be an array of tables (in {path})")
    boxes = tuple(_convert(b, BoxConfig, f"boxes[{i}]") for i, b in enumerate(boxes_raw))
    return Task(
        name=str(t.get("name", path.stem)),
        description=str(t.get("description", "")),
        start_m=start,
        waypoints=np.array(points),
        stop=stop,
        boxes=boxes,
    )


# -- geometry ------------------------------------------------------------------------


def _rect_overlap(
    c: np.ndarray, yaw: np.ndarray, half: tuple[float, float],
    bc: np.ndarray, byaw: float, bhalf: tuple[float, float],
) -> np.ndarray:  # fmt: skip
    """Whether rectangles (centres ``c`` (k, 2), headings ``yaw`` (k,), half sizes
    ``half``) overlap the fixed rectangle ``bc``, ``byaw``, ``bhalf``: the
    separating axis test on the four edge normals, (k,) booleans."""
    ca, sa = np.cos(yaw), np.sin(yaw)
    a = (np.stack([ca, sa], axis=1), np.stack([-sa, ca], axis=1))  # robot axes (k, 2)
    cb, sb = math.cos(byaw), math.sin(byaw)
    b = (np.array([cb, sb]), np.array([-sb, cb]))
    d = bc[None, :] - c
    ok = np.ones(len(c), dtype=bool)
    for axis in (a[0], a[1], np.broadcast_to(b[0], c.shape), np.broadcast_to(b[1], c.shape)):
        pr = half[0] * np.abs(np.sum(a[0] * axis, 1)) + half[1] * np.abs(np.sum(a[1] * axis, 1))
        pb = bhalf[0] * np.abs(axis @ b[0]) + bhalf[1] * np.abs(axis @ b[1])
        ok &= np.abs(np.sum(d * axis, 1)) <= pr + pb
    return ok


def _disc_overlap(
    c: np.ndarray, yaw: np.ndarray, half: tuple[float, float], pc: np.ndarray, radius: float
) -> np.ndarray:
    """Whether rectangles (as :func:`_rect_overlap`) touch discs at ``pc`` (k, 2)."""
    d = pc - c
    ca, sa = np.cos(yaw), np.sin(yaw)
    lx, ly = ca * d[:, 0] + sa * d[:, 1], -sa * d[:, 0] + ca * d[:, 1]
    qx, qy = lx - np.clip(lx, -half[0], half[0]), ly - np.clip(ly, -half[1], half[1])
    return np.hypot(qx, qy) <= radius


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
    from tp_common.model.room import ScriptedPath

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


__all__ = [
    "REST_SPEED_MPS",
    "STOP_MIN_S",
    "TASK_METRICS",
    "Task",
    "contacts",
    "distance_to_polyline",
    "read_task",
    "task_metrics",
]
