"""What a console page may say, who drives, and what a page is told: no
sockets, no threads, so every rule here is tested alone.

Decisions made here:

* A page's message is one JSON object of at most :data:`MAX_MESSAGE_BYTES`
  with a known ``type`` and exactly the fields of that type, each of its type
  and range (an axis is a finite number in [-1, 1]). Anything else is refused
  with a reason (:class:`~tp_common.wire.WireError`, as a bad message off the
  network is); the server drops it, counts it and
  warns at most once a second. Nothing refused ever reaches the command source.
* One driver at a time (:class:`DriverSeat`): the first page to connect when
  nobody drives holds the controls; later pages watch until one takes control;
  the driver leaving leaves nobody driving (a page that watches takes control
  explicitly: nobody is handed the robot without asking). Every change of
  driver is logged, at most one line of each kind a second
  (:data:`SEAT_LOG_INTERVAL_S`) with the count of those held back, and counted:
  a page that takes control again and again cannot flood the log.
* A request reaches the console only by one of its names
  (:func:`host_allowed`): its ``Host`` is an IP address, ``localhost``, the
  bind address or one of ``[operator.ui] allowed_hosts``. A page of another
  site whose name the attacker points at the console's address (DNS
  rebinding) sends its own name and is refused; no such page can send an IP
  address as its host, so addresses need no list.
* What a page is told is JSON with finite numbers only (a NaN, e.g. the loss
  before its window fills, goes as ``null``: JSON has no NaN), positions in
  metres to 0.1 mm, angles in radians, delays in ms.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import math
import re
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from operator_site.loop import DisplayFrame
from operator_site.shown import pose_styles
from tp_common.config import RunConfig
from tp_common.ratelimit import LogThrottle
from tp_common.wire import WireError

log = logging.getLogger("tp-operator")

#: Longest message a page may send (bytes).
MAX_MESSAGE_BYTES = 1024
#: At most one log line of each kind of driver change this often (s).
SEAT_LOG_INTERVAL_S = 1.0
#: A ``Host`` header: a name or a bracketed IPv6 address, and a port.
_HOST = re.compile(r"(?:\[([0-9A-Fa-f:.]+)\]|([A-Za-z0-9.-]+))(?::[0-9]{1,5})?")
#: Image kinds of the binary frames (their first byte).
IMAGE_KINDS = {"camera/delayed": 1, "camera/predicted": 2}


@dataclass(frozen=True)
class Drive:
    """The drive axes the page holds: each in [-1, 1] (a key is ±1)."""

    linear: float
    angular: float


@dataclass(frozen=True)
class Speed:
    """Move the speed step up (+1) or down (-1)."""

    delta: int


@dataclass(frozen=True)
class EStopRequest:
    """Engage (latch) or clear the e-stop."""

    engage: bool


@dataclass(frozen=True)
class Take:
    """A watching page takes control."""


@dataclass(frozen=True)
class Resume:
    """Let a scripted source go on after an e-stop was cleared."""


Message = Drive | Speed | EStopRequest | Take | Resume
#: The fields of each message type besides ``type``.
_FIELDS: dict[str, tuple[str, ...]] = {
    "drive": ("linear", "angular"),
    "speed": ("delta",),
    "estop": ("engage",),
    "take": (),
    "resume": (),
}


def _axis(m: Mapping[str, Any], name: str) -> float:
    v = m[name]
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise WireError(f"{name} is not a number")
    if not math.isfinite(v) or not -1.0 <= v <= 1.0:
        raise WireError(f"{name} is not in [-1, 1]")
    return float(v)


def parse_message(data: str | bytes) -> Message:
    """A page's message, checked.

    Raises
    ------
    WireError
        Naming what is wrong with it.
    """
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError("too long")
    try:
        m = json.loads(data)
    except (ValueError, RecursionError):
        raise WireError("not JSON") from None
    if not isinstance(m, dict):
        raise WireError("not a JSON object")
    kind = m.get("type")
    if not isinstance(kind, str) or kind not in _FIELDS:
        raise WireError("unknown type")
    fields = _FIELDS[kind]
    if set(m) != {"type", *fields}:
        raise WireError(f"{kind}: fields must be {', '.join(fields) or 'none'}")
    if kind == "drive":
        return Drive(_axis(m, "linear"), _axis(m, "angular"))
    if kind == "speed":
        if type(m["delta"]) is not int or m["delta"] not in (-1, 1):
            raise WireError("speed: delta must be 1 or -1")
        return Speed(m["delta"])
    if kind == "estop":
        if type(m["engage"]) is not bool:
            raise WireError("estop: engage must be true or false")
        return EStopRequest(m["engage"])
    return Take() if kind == "take" else Resume()


def host_names(bind_host: str, allowed: Iterable[str]) -> frozenset[str]:
    """The names a console bound to ``bind_host`` answers to besides IP addresses and
    ``localhost``: the bind host and ``allowed`` (``[operator.ui] allowed_hosts``),
    as :func:`host_allowed` compares them."""
    return frozenset(n.lower().rstrip(".") for n in (bind_host, *allowed))


def host_allowed(host: str, names: frozenset[str]) -> bool:
    """Whether a request whose ``Host`` header is ``host`` (``name[:port]``) may reach
    the console: an IP address, ``localhost``, or one of ``names``
    (:func:`host_names`), case-insensitively, a trailing dot ignored."""
    m = _HOST.fullmatch(host)
    if m is None:
        return False
    try:
        if m[1] is not None:  # [IPv6]
            return ipaddress.ip_address(m[1]).version == 6
        ipaddress.ip_address(m[2])
        return True
    except ValueError:
        name = (m[2] or "").lower().rstrip(".")
        return name == "localhost" or name in names


class DriverSeat:
    """Who drives: one page at a time, by page id; every change is logged (at most
    one line of each kind every :data:`SEAT_LOG_INTERVAL_S`) and counted.

    Parameters
    ----------
    clock : monotonic time (s), for the log's throttle.
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        #: The driving page's id, if any.
        self.driver: int | None = None
        self._names: dict[int, str] = {}
        #: Changes of driver so far.
        self.changes = 0
        self._clock = clock
        self._lines = LogThrottle(log, SEAT_LOG_INTERVAL_S)

    def name(self, page: int | None) -> str:
        """A page's name for logs and pages (``"nobody"`` for none)."""
        return self._names.get(page, "nobody") if page is not None else "nobody"

    def join(self, page: int, name: str) -> bool:
        """A page connected; whether it drives (nobody did)."""
        self._names[page] = name
        if self.driver is None:
            self._set(page, "drives", f"console: {name} drives (the first page)")
            return True
        self._say("watches", f"console: {name} watches ({self.name(self.driver)} drives)")
        return False

    def leave(self, page: int) -> bool:
        """A page went away; whether it was the driver (nobody drives now)."""
        was = self.driver == page
        if was:
            text = f"console: {self.name(page)}, the driver, left: nobody drives"
            self._set(None, "left", text)
        self._names.pop(page, None)
        return was

    def take(self, page: int) -> bool:
        """``page`` takes control; whether the driver changed."""
        if self.driver == page or page not in self._names:
            return False
        text = f"console: {self.name(page)} took control from {self.name(self.driver)}"
        self._set(page, "took", text)
        return True

    def _set(self, page: int | None, kind: str, text: str) -> None:
        self.driver = page
        self.changes += 1
        self._say(kind, text)

    def _say(self, kind: str, text: str) -> None:
        self._lines.log(logging.INFO, kind, self._clock(), "%s", text)


def _num(v: float, digits: int) -> float | None:
    """``v`` rounded for a page; ``None`` if it is not finite."""
    return round(float(v), digits) if math.isfinite(v) else None


def _pose(p: np.ndarray) -> list[float | None]:
    return [_num(p[0], 4), _num(p[1], 4), _num(p[2], 4)]


def state_message(
    frame: DisplayFrame,
    t_s: float,
    cmd: tuple[float, float],
    extra: Mapping[str, Any],
) -> str:
    """The state a page shows, as one JSON text.

    Parameters
    ----------
    frame : the display frame (poses (3,) m, m, rad; covariance (2, 2) m²;
        people (k, 2) m; plot points; link status).
    t_s : run time of the frame (s).
    cmd : the last command sent (m/s, rad/s).
    extra : more of the state, as it is (the drive controls, what the robot
        last reported of itself, the rerun viewer's address).
    """
    cov = frame.cov_xy
    people = frame.people_xy
    link = frame.link
    return json.dumps(
        {
            "type": "state",
            "t": _num(t_s, 3),
            "poses": {n: _pose(p) for n, p in frame.poses.items()},
            "cov": None if cov is None else [_num(cov[0, 0], 9), _num(cov[0, 1], 9),
                                             _num(cov[1, 1], 9)],
            "people": [] if people is None else [[_num(x, 3), _num(y, 3)] for x, y in people],
            "link": {
                "alive": link.alive,
                "feedback_lost": link.feedback_lost,
                "feedback_age_ms": _num(link.feedback_age_s * 1e3, 1),
            },
            "plots": {k: _num(v, 3) for k, v in frame.scalars},
            "cmd": [_num(cmd[0], 4), _num(cmd[1], 4)],
            **extra,
        },
        separators=(",", ":"),
    )  # fmt: skip


def hello_message(cfg: RunConfig, page: str) -> str:
    """What a page is told once, when it connects: the room (walls, furniture),
    the robot's size and limits, the camera's size, the image format, the
    deadman's heartbeat, the speed steps, its own name, and each pose's label
    and colour (``poses``: the registries', so the page keeps no copy)."""
    room, robot, op = cfg.remote.room, cfg.robot, cfg.operator
    ui = op.ui
    return json.dumps(
        {
            "type": "hello",
            "page": page,
            "source": op.source,
            "room": {
                "origin_m": list(room.origin_m),
                "size_m": list(room.size_m),
                "wall_thickness_m": room.wall_thickness_m,
                "boxes": [
                    {"name": b.name, "center_m": list(b.center_m), "size_m": list(b.size_m),
                     "yaw_rad": b.yaw_rad, "color_rgb": list(b.color_rgb)}
                    for b in room.boxes
                ],
            },
            "robot": {
                "base_length_m": robot.base_length_m,
                "base_width_m": robot.base_width_m,
                "max_linear_mps": robot.max_linear_mps,
                "max_angular_radps": robot.max_angular_radps,
            },
            "camera": {"width_px": cfg.remote.camera_width_px,
                       "height_px": cfg.remote.camera_height_px},
            "image_format": ui.image_format,
            "image_kinds": IMAGE_KINDS,
            "heartbeat_s": ui.heartbeat_s,
            "deadman_timeout_s": ui.deadman_timeout_s,
            "speed_steps": list(ui.speed_steps),
            "feedback_timeout_s": op.feedback_timeout_s,
            "poses": {n: {"label": label, "color": "rgb({},{},{})".format(*c)}
                      for n, (label, c) in pose_styles().items()},
        },
        separators=(",", ":"),
    )  # fmt: skip


def role_message(you: int, seat: DriverSeat, pages: int) -> str:
    """What page ``you`` is told when the driver or the pages change."""
    return json.dumps(
        {
            "type": "role",
            "driving": seat.driver == you,
            "driver": seat.name(seat.driver),
            "pages": pages,
        }
    )


def event_message(text: str, level: str) -> str:
    """A link, robot or console event for the page's log."""
    return json.dumps({"type": "event", "text": text, "level": level})


__all__ = [
    "IMAGE_KINDS",
    "MAX_MESSAGE_BYTES",
    "SEAT_LOG_INTERVAL_S",
    "Drive",
    "DriverSeat",
    "EStopRequest",
    "Message",
    "Resume",
    "Speed",
    "Take",
    "event_message",
    "hello_message",
    "host_allowed",
    "host_names",
    "parse_message",
    "role_message",
    "state_message",
]
