"""The run configuration: one TOML file, parsed into typed, frozen dataclasses.

``config/default.toml`` (shipped as package data) holds every default; a user's
file is merged over it and need only name what differs. The dataclasses below
have no defaults of their own on purpose: the TOML file is the one place where
defaults live.

Any unknown key, wrong type or impossible value raises :class:`ConfigError`
whose message is one line naming the key and the value; the console scripts
print it and exit with status 2.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from estimator.pmf import horizon_from_cdf
from tp_common.files import (
    MAX_CONFIG_BYTES,
    FileError,
    check_writable_dir,
    read_text,
)
from tp_common.model.delays import DELAY_MODELS, TRACE_MODES, DelayModel, make_delay
from tp_common.model.loss import LOSS_MODELS, LossModel, make_loss
from tp_common.ros2.rmw import check_namespace, fully_qualified
from tp_common.wire import MAX_PAYLOAD_BYTES, MAX_TRUTH_BATCH


class ConfigError(ValueError):
    """A bad configuration value; ``str()`` is one line naming key and value."""

    def __init__(self, key: str, value: object, reason: str) -> None:
        self.key = key
        self.value = value
        self.reason = reason
        super().__init__(f"config error: {key} = {value!r}: {reason}")


class _FieldError(ValueError):
    """Raised by a ``validate`` method; the loader adds the key path."""

    def __init__(self, name: str, reason: str) -> None:
        self.name = name
        self.reason = reason
        super().__init__(f"{name}: {reason}")


def _positive(obj: object, *names: str) -> None:
    for name in names:
        if not getattr(obj, name) > 0:
            raise _FieldError(name, "must be > 0")


def _non_negative(obj: object, *names: str) -> None:
    for name in names:
        if not getattr(obj, name) >= 0:
            raise _FieldError(name, "must be >= 0")


def _probability(obj: object, *names: str) -> None:
    for name in names:
        if not 0.0 <= getattr(obj, name) <= 1.0:
            raise _FieldError(name, "must be a probability in [0, 1]")


def _at_most(obj: object, bound: float, *names: str) -> None:
    for name in names:
        if not getattr(obj, name) <= bound:
            raise _FieldError(name, f"must be at most {bound:g}")


#: Largest coordinate or size (m) of anything in the room: its walls, boxes,
#: people and paths, and the robot itself. Bullet and its TinyRenderer compute in
#: float32: a room 1e8 m wide left the camera's renderer rasterising one frame for
#: minutes (1e7 m: 20 ms), and float32's step at 1 km is 0.06 mm, below the
#: millimetre a contact rests at. A kilometre is a warehouse.
MAX_EXTENT_M = 1000.0
#: Fastest loop rate (Hz) of the robot's simulation and the operator's
#: estimators: ten times the paper's 500 Hz. A Python step costs tens of
#: microseconds, and what a run allocates per second (the horizon's ticks, a
#: planned path's commands) grows with the rate.
MAX_RATE_HZ = 5000.0


def _extent(obj: object, *names: str) -> None:
    """Every number of the fields ``names`` (numbers or tuples of them) within
    :data:`MAX_EXTENT_M` in magnitude."""
    for name in names:
        value = getattr(obj, name)
        if not all(abs(v) <= MAX_EXTENT_M for v in _numbers(value)):
            raise _FieldError(name, f"must be within {MAX_EXTENT_M:g} m")


def _numbers(value: Any) -> list[float]:
    if isinstance(value, tuple):
        return [v for item in value for v in _numbers(item)]
    return [value]


ZENOH_MODES = ("peer", "client", "router")


@dataclass(frozen=True)
class ZenohConfig:
    """How a process joins the Zenoh network."""

    mode: str
    endpoint: str
    connect: tuple[str, ...]
    listen: tuple[str, ...]
    config_file: str
    namespace: str
    robot_id: str
    #: How long a process that connects waits for its router or channel to
    #: answer, retrying, before it gives up (s; 0: one attempt; inf: forever).
    connect_timeout_s: float

    def validate(self) -> None:
        _non_negative(self, "connect_timeout_s")
        if self.mode not in ZENOH_MODES:
            raise _FieldError("mode", f"must be one of {', '.join(ZENOH_MODES)}")
        for name in ("namespace", "robot_id"):
            value = getattr(self, name)
            if not value or any(c in value for c in "/*$?#"):
                raise _FieldError(name, "must be a non-empty key chunk without / * $ ? #")
        if "/" not in self.endpoint:
            raise _FieldError("endpoint", "must be a Zenoh locator such as tcp/127.0.0.1:7447")


@dataclass(frozen=True)
class RobotConfig:
    """Geometry and driver limits of the differential-drive robot."""

    track_width_m: float
    wheel_radius_m: float
    base_length_m: float
    base_width_m: float
    height_m: float
    max_linear_mps: float
    max_angular_radps: float
    max_linear_accel_mps2: float
    max_angular_accel_radps2: float

    def validate(self) -> None:
        _positive(self, *(f.name for f in dataclasses.fields(self)))
        _extent(self, "track_width_m", "wheel_radius_m", "base_length_m", "base_width_m",
                "height_m")  # fmt: skip


def _color(obj: object, name: str) -> None:
    rgb = getattr(obj, name)
    if len(rgb) != 3 or not all(0.0 <= c <= 1.0 for c in rgb):
        raise _FieldError(name, "must be 3 numbers in [0, 1] (red, green, blue)")


def _vector(obj: object, name: str, n: int) -> None:
    if len(getattr(obj, name)) != n:
        raise _FieldError(name, f"must be {n} numbers")


@dataclass(frozen=True)
class BoxConfig:
    """A fixed box standing on the floor: a table, a cupboard, a crate.

    ``center_m`` is (x, y) of its centre on the floor (m), ``size_m`` its
    (length along its own x, width, height) (m), ``yaw_rad`` its heading.
    """

    name: str
    center_m: tuple[float, ...]
    size_m: tuple[float, ...]
    yaw_rad: float
    color_rgb: tuple[float, ...]

    def validate(self) -> None:
        if not self.name:
            raise _FieldError("name", "must not be empty")
        _vector(self, "center_m", 2)
        _vector(self, "size_m", 3)
        if not all(s > 0 for s in self.size_m):
            raise _FieldError("size_m", "must be > 0")
        _extent(self, "center_m", "size_m")
        _color(self, "color_rgb")


@dataclass(frozen=True)
class PersonConfig:
    """A person walking a scripted path, as an upright cylinder.

    The person starts at the first point of ``path_m`` (a list of (x, y), m) and
    walks along it at ``speed_mps``; with ``loop`` the path is closed (from the last
    point back to the first, again and again), otherwise the person stops at its end.
    """

    name: str
    path_m: tuple[tuple[float, ...], ...]
    speed_mps: float
    loop: bool
    radius_m: float
    height_m: float
    color_rgb: tuple[float, ...]

    def validate(self) -> None:
        if not self.name:
            raise _FieldError("name", "must not be empty")
        if not self.path_m or not all(len(point) == 2 for point in self.path_m):
            raise _FieldError("path_m", "must be a non-empty list of [x, y] points")
        _non_negative(self, "speed_mps")
        _positive(self, "radius_m", "height_m")
        _extent(self, "path_m", "radius_m", "height_m")
        _color(self, "color_rgb")


@dataclass(frozen=True)
class RoomConfig:
    """The room around the robot: four walls, fixed boxes and walking people.

    The walls enclose the floor rectangle from ``origin_m`` (its corner of least
    x and y, m) to ``origin_m + size_m``; they stand outside it.
    """

    origin_m: tuple[float, ...]
    size_m: tuple[float, ...]
    wall_height_m: float
    wall_thickness_m: float
    wall_color_rgb: tuple[float, ...]
    boxes: tuple[BoxConfig, ...]
    people: tuple[PersonConfig, ...]

    def validate(self) -> None:
        _vector(self, "origin_m", 2)
        _vector(self, "size_m", 2)
        if not all(s > 0 for s in self.size_m):
            raise _FieldError("size_m", "must be > 0")
        _positive(self, "wall_height_m", "wall_thickness_m")
        _extent(self, "origin_m", "size_m", "wall_height_m", "wall_thickness_m")
        far = (o + s for o, s in zip(self.origin_m, self.size_m, strict=True))
        if not all(abs(v) <= MAX_EXTENT_M for v in far):
            raise _FieldError("size_m", f"origin_m + size_m must be within {MAX_EXTENT_M:g} m")
        _color(self, "wall_color_rgb")


#: The plant profiles ``[remote] plant`` may name (``[remote.plants.<name>]``).
PLANT_PROFILES = ("beam", "ideal")


@dataclass(frozen=True)
class PlantConfig:
    """How the robot really moves (``tp_common.model.plant``): its wheels' speed
    response, a calibration error of its mean wheel radius and a correlated
    disturbance of its motion. UMBMark's two systematic errors are
    ``[remote] wheel_diameter_ratio`` and ``wheelbase_scale``."""

    #: First-order time constant of each wheel's speed loop (s); 0: instant.
    wheel_lag_s: float
    #: Fastest a wheel turns (rad/s): the motors saturate there.
    max_wheel_speed_radps: float
    #: Mean actual / nominal wheel radius: the linear scale error.
    wheel_radius_scale: float
    #: The disturbance of the motion, which vanishes at rest: standard deviations
    #: of a relative error of the speed (dimensionless) and of a curvature
    #: (rad/m: yaw rate per metre driven), each an Ornstein-Uhlenbeck process
    #: with this correlation time (s).
    disturbance_speed_rel: float
    disturbance_curvature_per_m: float
    disturbance_tau_s: float

    def validate(self) -> None:
        _non_negative(self, "wheel_lag_s", "disturbance_speed_rel", "disturbance_curvature_per_m")
        _positive(self, "max_wheel_speed_radps", "wheel_radius_scale", "disturbance_tau_s")


@dataclass(frozen=True)
class PlantProfiles:
    """The plant profiles of ``[remote.plants]``."""

    beam: PlantConfig
    ideal: PlantConfig


@dataclass(frozen=True)
class RemoteConfig:
    """The remote site: simulation rate, the simulated robot's errors, sensors, safety."""

    rate_hz: float
    pose_noise_var_m2: float
    yaw_noise_var_rad2: float
    watchdog_timeout_s: float
    max_command_age_s: float
    seed: int
    wheel_diameter_ratio: float
    wheelbase_scale: float
    wheel_slip_std: float
    odom_rate_hz: float
    #: Truth messages a second; each carries every step's truth since the last.
    truth_rate_hz: float
    camera_rate_hz: float
    camera_width_px: int
    camera_height_px: int
    camera_fov_deg: float
    room: RoomConfig
    #: Which of ``plants`` the simulated robot is.
    plant: str
    plants: PlantProfiles
    #: What the robot speaks: "native" (docs/protocol.md) or "ros2" (a ROS 2 node over
    #: rmw_zenoh's wire, ``[ros2]``, docs/ros2.md).
    interface: str = "native"
    #: Where the robot keeps what must survive a restart of its process (the e-stop
    #: latch, ``remote_site/state.py``); "" for the default,
    #: ``$XDG_STATE_HOME/telepresence/<namespace>/<robot_id>``.
    state_dir: str = ""

    def validate(self) -> None:
        if self.plant not in PLANT_PROFILES:
            raise _FieldError("plant", f"must be one of {', '.join(PLANT_PROFILES)}")
        if self.interface not in INTERFACES:
            raise _FieldError("interface", f"must be one of {', '.join(INTERFACES)}")
        _positive(self, "rate_hz", "watchdog_timeout_s", "wheel_diameter_ratio", "wheelbase_scale",
                  "camera_width_px", "camera_height_px", "truth_rate_hz")  # fmt: skip
        _at_most(self, MAX_RATE_HZ, "rate_hz")
        _non_negative(self, "seed")  # numpy's default_rng takes integers >= 0
        if self.truth_rate_hz > self.rate_hz:
            raise _FieldError("truth_rate_hz", f"must be at most rate_hz ({self.rate_hz:g})")
        if self.rate_hz / self.truth_rate_hz > MAX_TRUTH_BATCH:
            raise _FieldError("truth_rate_hz", f"a batch would exceed {MAX_TRUTH_BATCH} steps")
        _non_negative(self, "max_command_age_s")
        _non_negative(self, "pose_noise_var_m2", "yaw_noise_var_rad2", "wheel_slip_std",
                      "odom_rate_hz", "camera_rate_hz")  # fmt: skip
        if not 0.0 < self.camera_fov_deg < 180.0:
            raise _FieldError("camera_fov_deg", "must be in (0, 180)")
        # A frame must fit in one message (the header takes well under 1 KiB).
        if 3 * self.camera_width_px * self.camera_height_px > MAX_PAYLOAD_BYTES - 1024:
            raise _FieldError("camera_width_px", "the frame would not fit in one message")

    @property
    def dt_s(self) -> float:
        """Simulation step (s)."""
        return 1.0 / self.rate_hz

    @property
    def plant_config(self) -> PlantConfig:
        """The profile ``plant`` names."""
        return getattr(self.plants, self.plant)


@dataclass(frozen=True)
class DelayConfig:
    """One direction's delay model.

    ``mean_steps``/``std_steps`` in the TOML are converted to seconds at
    ``[remote] rate_hz`` on loading. The parameters that only some models use
    (a gamma's ``shape``/``scale_s``, a trace's file) may be left out: their
    defaults here mean "not given", not a value.
    """

    model: str
    mean_s: float = math.nan
    std_s: float = 0.0
    shape: float = 0.0
    scale_s: float = 0.0
    trace_file: str = ""
    trace_mode: str = "loop"

    def validate(self) -> None:
        if self.model not in DELAY_MODELS:
            raise _FieldError("model", f"must be one of {', '.join(sorted(DELAY_MODELS))}")
        by_shape = self.model == "gamma" and self.shape > 0.0
        if math.isnan(self.mean_s) and self.model != "trace" and not by_shape:
            raise _FieldError("mean_s", f"missing: a {self.model} delay needs it")
        _non_negative(self, "std_s", "shape", "scale_s")
        if not math.isnan(self.mean_s):
            _non_negative(self, "mean_s")
        if self.trace_mode not in TRACE_MODES:
            raise _FieldError("trace_mode", f"must be one of {', '.join(TRACE_MODES)}")
        try:
            self.build()
        except ValueError as exc:
            field = "trace_file" if self.model == "trace" else "std_s"
            raise _FieldError(field, str(exc)) from None

    def build(self) -> DelayModel:
        """The delay model this configuration describes."""
        return make_delay(
            self.model,
            0.0 if math.isnan(self.mean_s) else self.mean_s,
            self.std_s,
            shape=self.shape,
            scale_s=self.scale_s,
            trace_file=self.trace_file,
            trace_mode=self.trace_mode,
        )


@dataclass(frozen=True)
class LossConfig:
    """One direction's loss model: ``none``, ``bernoulli`` (``prob``) or
    ``gilbert_elliott`` (netem ``gemodel``: ``p`` good->bad, ``r`` bad->good,
    ``h`` delivery probability in bad, ``k`` in good). Parameters a model does
    not use may be left out."""

    model: str
    prob: float = 0.0
    p: float = 0.0
    r: float = 1.0
    h: float = 0.0
    k: float = 1.0

    def validate(self) -> None:
        if self.model not in LOSS_MODELS:
            raise _FieldError("model", f"must be one of {', '.join(sorted(LOSS_MODELS))}")
        _probability(self, "prob", "p", "r", "h", "k")

    def build(self) -> LossModel:
        """A fresh loss model (with its own state) for this configuration."""
        return make_loss(self.model, self.prob, self.p, self.r, self.h, self.k)


@dataclass(frozen=True)
class LinkConfig:
    """One direction of the emulated network."""

    #: Independent per-message delays (may reorder, as multipath); False: FIFO
    #: per key (a message never overtakes an earlier one, as netem).
    reorder: bool
    duplicate_prob: float
    #: Cap (bytes/s) on bulk topics (camera frames); 0 for none.
    bandwidth_bytes_per_s: float
    loss: LossConfig
    delay: DelayConfig

    def validate(self) -> None:
        _probability(self, "duplicate_prob")
        _non_negative(self, "bandwidth_bytes_per_s")


@dataclass(frozen=True)
class ControlConfig:
    """Limits on the channel's control plane (``channel/config`` requests)."""

    #: Sustained requests a second from one requester, and its burst.
    requests_per_s: float
    burst: int
    #: Sustained requests a second from all requesters together.
    total_requests_per_s: float

    def validate(self) -> None:
        _positive(self, "requests_per_s", "burst", "total_requests_per_s")


@dataclass(frozen=True)
class ChannelConfig:
    """The channel process: both directions, its control plane and the seed of its
    randomness."""

    seed: int
    uplink: LinkConfig
    downlink: LinkConfig
    control: ControlConfig
    #: "native": forward the native keys; "ros2": forward ROS 2 domain ``[ros2] domain_id``
    #: (the robot's) to ``operator_domain_id`` and ``cmd_vel`` back, besides the native keys.
    interface: str = "native"

    def validate(self) -> None:
        if self.interface not in INTERFACES:
            raise _FieldError("interface", f"must be one of {', '.join(INTERFACES)}")
        _non_negative(self, "seed")  # numpy's default_rng takes integers >= 0


#: Most legs of a raster scan: it is planned leg by leg before the run (the
#: paper's has 4).
MAX_RASTER_LEGS = 1000
#: Longest a planned path may take to drive (s): it is planned whole before the
#: run, a command (16 bytes) a tick, 29 MB for an hour at 500 Hz.
MAX_PLANNED_PATH_S = 3600.0


@dataclass(frozen=True)
class RasterConfig:
    """The paper's raster-scan path."""

    leg_m: float
    step_m: float
    legs: int
    linear_mps: float
    angular_radps: float

    def validate(self) -> None:
        _positive(self, "leg_m", "step_m", "legs", "linear_mps", "angular_radps")
        _at_most(self, MAX_RASTER_LEGS, "legs")
        _extent(self, "leg_m", "step_m")

    def drive_time_s(self, robot: RobotConfig) -> float:
        """How long the scan takes at least (s): its legs and steps at their speed
        and its turns (two quarter turns between legs) at theirs, both capped by
        ``robot``'s limits (its accelerations and pauses only add to it)."""
        v = min(self.linear_mps, robot.max_linear_mps)
        w = min(self.angular_radps, robot.max_angular_radps)
        gaps = self.legs - 1
        return (self.legs * self.leg_m + gaps * self.step_m) / v + gaps * math.pi / w


@dataclass(frozen=True)
class WaypointsConfig:
    """A waypoint path from a file, followed closed-loop on the estimate."""

    file: str
    linear_mps: float
    angular_radps: float
    tolerance_m: float
    heading_gain_per_s: float

    def validate(self) -> None:
        _positive(self, "linear_mps", "angular_radps", "tolerance_m", "heading_gain_per_s")


@dataclass(frozen=True)
class KeyboardConfig:
    """Keyboard teleoperation in a terminal."""

    linear_mps: float
    angular_radps: float
    key_timeout_s: float

    def validate(self) -> None:
        _positive(self, "linear_mps", "angular_radps")
        _non_negative(self, "key_timeout_s")


@dataclass(frozen=True)
class TaskConfig:
    """A task an operator model drives (``[operator.task]``): the task file, the
    pose the model steers on and the model's human parameters (their sources in
    ``config/default.toml``)."""

    #: A task file (``config/tasks/*.toml``, :mod:`tp_common.task`); "": none.
    file: str
    #: The pose the operator model steers on: a display mode the operator
    #: registers (``operator_site/shown.py``; the operator checks it at its start).
    display: str
    reaction_time_s: float
    linear_mps: float
    angular_radps: float
    heading_gain_per_s: float
    tolerance_m: float
    #: Move-and-wait: stop when the display's uncertainty exceeds this (m) ...
    wait_uncertainty_m: float
    #: ... or no pose has arrived for this long (s); go on when the uncertainty
    #: is below ``resume_fraction`` of the threshold again.
    wait_feedback_age_s: float
    resume_fraction: float
    #: The operator gives up after this long (s): the task is not completed.
    timeout_s: float
    #: A waypoint before the last is passed this close (m).
    corner_m: float

    def validate(self) -> None:
        _non_negative(self, "reaction_time_s")
        _positive(self, "linear_mps", "angular_radps", "heading_gain_per_s", "tolerance_m",
                  "wait_uncertainty_m", "wait_feedback_age_s", "timeout_s", "corner_m")  # fmt: skip
        if not 0.0 < self.resume_fraction <= 1.0:
            raise _FieldError("resume_fraction", "must be in (0, 1]")


#: How the console sends the camera frames and the predicted view to a page.
IMAGE_FORMATS = ("raw", "jpeg")


def split_bind(bind: str) -> tuple[str, int]:
    """The host and port of a ``HOST:PORT`` address (``[::1]:8080`` for IPv6).

    Raises
    ------
    ValueError
        With the reason, when ``bind`` is not such an address.
    """
    host, sep, port = bind.rpartition(":")
    if not sep or not host:
        raise ValueError("must be HOST:PORT, such as 127.0.0.1:8080")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not host or any(c in host for c in "[]/ "):
        raise ValueError("must be HOST:PORT, such as 127.0.0.1:8080")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError("the port must be a number from 0 to 65535 (0: a free port)")
    return host, int(port)


@dataclass(frozen=True)
class ConsoleConfig:
    """The browser operator console (``[operator.ui]``), served from the operator
    process; with ``[operator] source = "web"`` the robot is driven from it."""

    enabled: bool
    #: ``HOST:PORT`` to listen on; port 0: a free port (the address is printed).
    bind: str
    #: How images go to a page: "raw" RGB (no encoding) or "jpeg" (for slow links).
    image_format: str
    jpeg_quality: int
    #: The driving page sent nothing for this long: the command is zero (s).
    deadman_timeout_s: float
    #: How often a page repeats a held command (s): its heartbeat.
    heartbeat_s: float
    #: Speed steps, as fractions of the robot's limits, and the step at start (from 0).
    speed_steps: tuple[float, ...]
    start_step: int
    #: Pages connected at once; more are refused.
    max_pages: int
    #: Host names a page may reach the console by besides loopback's and the bind
    #: address's (a TLS proxy's name); any other ``Host`` is refused (DNS rebinding).
    allowed_hosts: tuple[str, ...] = ()

    def validate(self) -> None:
        try:
            split_bind(self.bind)
        except ValueError as exc:
            raise _FieldError("bind", str(exc)) from None
        for name in self.allowed_hosts:
            if not name or not all(c.isalnum() or c in "-." for c in name):
                raise _FieldError("allowed_hosts", "must be host names without a port or "
                                  "scheme, such as console.example.org")  # fmt: skip
        if self.image_format not in IMAGE_FORMATS:
            raise _FieldError("image_format", f"must be one of {', '.join(IMAGE_FORMATS)}")
        if not 1 <= self.jpeg_quality <= 95:
            raise _FieldError("jpeg_quality", "must be from 1 to 95")
        _positive(self, "deadman_timeout_s", "heartbeat_s", "max_pages")
        if self.heartbeat_s >= self.deadman_timeout_s:
            raise _FieldError(
                "heartbeat_s", f"must be below deadman_timeout_s ({self.deadman_timeout_s:g})"
            )
        steps = self.speed_steps
        if not steps or not all(0.0 < f <= 1.0 for f in steps) or list(steps) != sorted(steps):
            raise _FieldError("speed_steps", "must be increasing fractions in (0, 1]")
        if not 0 <= self.start_step < len(steps):
            raise _FieldError("start_step", f"must index speed_steps (0 to {len(steps) - 1})")

    @property
    def host(self) -> str:
        """The host to listen on."""
        return split_bind(self.bind)[0]

    @property
    def port(self) -> int:
        """The port to listen on (0: a free one)."""
        return split_bind(self.bind)[1]


@dataclass(frozen=True)
class RecordConfig:
    """What a run records beside the display's ``operator.rrd`` (``[operator.record]``)."""

    #: Write ``run.mcap`` (the run as ROS 2 messages, docs/recording.md) in the run directory.
    mcap: bool = True
    #: How often ``run.mcap`` is flushed to disk (s): the most of it lost if the operator
    #: and its writer process are both killed.
    mcap_flush_period_s: float = 1.0

    def validate(self) -> None:
        _positive(self, "mcap_flush_period_s")


@dataclass(frozen=True)
class FoxgloveConfig:
    """A live Foxglove feed of what run.mcap records (``[operator.foxglove]``,
    ``operator_site/foxglove_feed.py``)."""

    enabled: bool = False
    #: Where its WebSocket server listens: ``HOST:PORT`` (port 0: a free one).
    bind: str = "127.0.0.1:8765"

    def validate(self) -> None:
        try:
            split_bind(self.bind)
        except ValueError as exc:
            raise _FieldError("bind", str(exc)) from None


@dataclass(frozen=True)
class OperatorConfig:
    """The operator site: command rate, command source, display, faults, outputs."""

    rate_hz: float
    #: Commands sent a second (the robot holds the last one in between).
    command_rate_hz: float
    #: The loop wakes for arriving poses at most this often (s); 0: for each.
    fuse_interval_s: float
    display_rate_hz: float
    view_rate_hz: float
    view_error_rate_hz: float
    out_dir: str
    wait_for_robot_s: float
    settle_s: float
    feedback_timeout_s: float
    #: A command source the operator registers (``operator_site/sources.py``): the
    #: loader holds no list of them, the operator checks the name at its start.
    source: str
    raster: RasterConfig
    waypoints: WaypointsConfig
    keyboard: KeyboardConfig
    ui: ConsoleConfig
    task: TaskConfig
    #: "native" or "ros2": publish ``/cmd_vel`` and fuse ``[ros2] pose_topic`` in domain
    #: ``[ros2] operator_domain_id``.
    interface: str = "native"
    record: RecordConfig = dataclasses.field(default_factory=RecordConfig)
    foxglove: FoxgloveConfig = dataclasses.field(default_factory=FoxgloveConfig)

    def validate(self) -> None:
        if self.interface not in INTERFACES:
            raise _FieldError("interface", f"must be one of {', '.join(INTERFACES)}")
        _positive(self, "rate_hz", "command_rate_hz", "display_rate_hz", "wait_for_robot_s",
                  "feedback_timeout_s")  # fmt: skip
        _at_most(self, MAX_RATE_HZ, "rate_hz")
        _non_negative(self, "settle_s", "view_rate_hz", "view_error_rate_hz", "fuse_interval_s")
        if self.command_rate_hz > self.rate_hz:
            raise _FieldError("command_rate_hz", f"must be at most rate_hz ({self.rate_hz:g})")
        if not self.out_dir:
            raise _FieldError("out_dir", "must not be empty")
        if self.source == "waypoints" and not self.waypoints.file:
            raise _FieldError("source", "waypoints needs [operator.waypoints] file")

    @property
    def dt_s(self) -> float:
        """Operator tick (s): the estimators' step."""
        return 1.0 / self.rate_hz

    @property
    def command_every(self) -> int:
        """Ticks between two commands sent."""
        return max(1, round(self.rate_hz / self.command_rate_hz))

    @property
    def command_dt_s(self) -> float:
        """Time between two commands sent (s): a whole number of ticks."""
        return self.command_every * self.dt_s

    @property
    def console(self) -> bool:
        """Whether the browser console is served: asked for, or the source is the page."""
        return self.ui.enabled or self.source == "web"


#: Where the pmf mode's delay pmf comes from.
PMF_SOURCES = ("model", "online")
#: Where asekf_dyn's response parameters come from.
DYNAMICS_SOURCES = ("online", "calibration")


@dataclass(frozen=True)
class DynamicsConfig:
    """The velocity-response model of ``asekf_dyn`` and ``replay_dyn``
    (``[estimator.dynamics]``): the body's speeds follow ``gain * command`` with
    a first-order lag."""

    #: "online": learn the parameters (the values below are the prior);
    #: "calibration": use them as they are.
    source: str
    lag_s: float
    linear_gain: float
    angular_gain: float
    #: Prior standard deviations of the parameters when learning.
    lag_std_s: float
    gain_std: float
    #: Random-walk variance growth of the parameters when learning.
    q_lag_s2_per_s: float
    q_gain_per_s: float
    #: Process noise of the speed states (variance growth rates).
    q_linear_m2_per_s3: float
    q_angular_rad2_per_s3: float

    def validate(self) -> None:
        if self.source not in DYNAMICS_SOURCES:
            raise _FieldError("source", f"must be one of {', '.join(DYNAMICS_SOURCES)}")
        _non_negative(self, "lag_s", "lag_std_s", "gain_std", "q_lag_s2_per_s", "q_gain_per_s")
        _positive(self, "linear_gain", "angular_gain", "q_linear_m2_per_s3",
                  "q_angular_rad2_per_s3")  # fmt: skip


#: Longest horizon N (ticks) of the augmented estimators, configured or derived
#: from the delay: an AS-EKF keeps a covariance of (3 (N + 1))^2 doubles, 288 MB at
#: 2000 for each augmented estimator of a run, and an update reads all of it.
#: 2000 ticks are 4 s of lag at the 500 Hz default.
MAX_HORIZON_STEPS = 2000
#: The horizon derived from a delay model (``horizon_steps = 0``) covers this
#: quantile of its delays (with margins, ``operator_site/estimators.py``).
HORIZON_QUANTILE = 0.999


@dataclass(frozen=True)
class EstimatorConfig:
    """Which estimators run, their noise settings, horizon and gate."""

    #: Estimators the operator registers (``operator_site/estimators.py``): the
    #: loader holds no list of them, the operator checks the names at its start.
    run: tuple[str, ...]
    horizon_steps: int
    gate_chi2: float
    pmf_source: str
    pmf_forgetting: float
    q_xy_m2_per_s: float
    q_yaw_rad2_per_s: float
    #: Velocity noise through the motion Jacobian, Thrun's four alphas as
    #: densities (:func:`estimator.motion.velocity_noise`).
    velocity_noise: tuple[float, ...]
    #: The kinematic estimators' gains on the commanded (linear, angular) speeds.
    command_gains: tuple[float, ...]
    r_xy_m2: float
    r_yaw_rad2: float
    p0_xy_m2: float
    p0_yaw_rad2: float
    dynamics: DynamicsConfig
    #: A calibration file (``tp-calibrate``) whose ``[estimator]`` tables are merged
    #: over this section by the loader; "" for none. After loading, the resolved
    #: absolute path of the file that was merged.
    calibration: str

    def validate(self) -> None:
        if not self.run:
            raise _FieldError("run", "must name at least one estimator")
        _non_negative(self, "horizon_steps", "gate_chi2")
        _at_most(self, MAX_HORIZON_STEPS, "horizon_steps")
        if self.pmf_source not in PMF_SOURCES:
            raise _FieldError("pmf_source", f"must be one of {', '.join(PMF_SOURCES)}")
        if not 0.0 < self.pmf_forgetting <= 1.0:
            raise _FieldError("pmf_forgetting", "must be in (0, 1]")
        _positive(self, "q_xy_m2_per_s", "q_yaw_rad2_per_s", "r_xy_m2", "r_yaw_rad2",
                  "p0_xy_m2", "p0_yaw_rad2")  # fmt: skip
        if len(self.velocity_noise) != 4 or min(self.velocity_noise) < 0.0:
            raise _FieldError("velocity_noise", "must be 4 numbers >= 0 (a1, a2, a3, a4)")
        if len(self.command_gains) != 2 or not min(self.command_gains) > 0.0:
            raise _FieldError("command_gains", "must be 2 numbers > 0 (linear, angular)")


#: What a process may speak (``[remote]``, ``[channel]``, ``[operator]`` ``interface``).
INTERFACES = ("native", "ros2")
#: Velocity command types the robot takes and the operator sends in ROS 2 mode.
ROS2_TWIST_TYPES = ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped")
#: Pose types the operator can fuse in ROS 2 mode (motion capture, AMCL, odometry).
ROS2_POSE_TYPES = (
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "nav_msgs/msg/Odometry",
)
#: Where the operator takes the uplink delay from in ROS 2 mode.
UPLINK_DELAY_SOURCES = ("configured", "downlink")
#: ``ROS_DOMAIN_ID``'s range.
MAX_ROS2_DOMAIN_ID = 232


@dataclass(frozen=True)
class Ros2Config:
    """The ROS 2 interface (``[ros2]``, docs/ros2.md): domains, names and message types."""

    #: The robot's ROS 2 domain (``ROS_DOMAIN_ID``).
    domain_id: int = 0
    #: The operator's domain: the channel forwards the robot's topics into it (delayed) and
    #: ``cmd_vel`` back; with no channel between them, set it to ``domain_id``.
    operator_domain_id: int = 1
    #: The robot's node namespace ("" or e.g. "robot1"): its topics live under it.
    namespace: str = ""
    #: The type of ``/cmd_vel``.
    cmd_vel_type: str = "geometry_msgs/msg/Twist"
    #: The pose the operator fuses (relative to the namespace) and its type.
    pose_topic: str = "pose"
    pose_type: str = "geometry_msgs/msg/PoseStamped"
    #: The ground truth the operator scores against, read in the robot's domain (never
    #: delayed); "" when there is none (a real robot).
    truth_topic: str = "ground_truth/pose"
    #: Frames: the world (pose, truth), the odometry's and the robot's body.
    world_frame: str = "map"
    odom_frame: str = "odom"
    base_frame: str = "base_link"
    camera_frame: str = "camera_link"
    #: false for Humble robots: keys carry "TypeHashNotSupported" instead of RIHS01 hashes.
    type_hashes: bool = True
    #: true for Jazzy < 0.2.4 and Humble < 0.1.2: the old keyed attachment.
    legacy_attachment: bool = False
    #: The uplink delay the operator's round-trip compensation uses, ROS 2 poses echoing no
    #: ``cmd_seq``: "configured" (``[channel.uplink.delay]``'s median) or "downlink" (the
    #: measured downlink delay's median, the link taken as symmetric).
    uplink_delay: str = "configured"

    def validate(self) -> None:
        for name in ("domain_id", "operator_domain_id"):
            if not 0 <= getattr(self, name) <= MAX_ROS2_DOMAIN_ID:
                raise _FieldError(name, f"must be in 0..{MAX_ROS2_DOMAIN_ID}")
        try:
            check_namespace(self.namespace)
        except ValueError:
            raise _FieldError("namespace", "must be a ROS 2 namespace (e.g. robot1)") from None
        for name in ("pose_topic", "truth_topic"):
            try:
                if getattr(self, name) or name == "pose_topic":
                    fully_qualified("", getattr(self, name))
            except ValueError:
                raise _FieldError(name, "must be a ROS 2 topic name (e.g. pose)") from None
        if self.cmd_vel_type not in ROS2_TWIST_TYPES:
            raise _FieldError("cmd_vel_type", f"must be one of {', '.join(ROS2_TWIST_TYPES)}")
        if self.pose_type not in ROS2_POSE_TYPES:
            raise _FieldError("pose_type", f"must be one of {', '.join(ROS2_POSE_TYPES)}")
        if self.uplink_delay not in UPLINK_DELAY_SOURCES:
            raise _FieldError("uplink_delay", f"must be one of {', '.join(UPLINK_DELAY_SOURCES)}")
        for name in ("world_frame", "odom_frame", "base_frame", "camera_frame"):
            if not getattr(self, name):
                raise _FieldError(name, "must not be empty")


@dataclass(frozen=True)
class RunConfig:
    """A whole run: every section of the TOML file."""

    zenoh: ZenohConfig
    robot: RobotConfig
    remote: RemoteConfig
    channel: ChannelConfig
    operator: OperatorConfig
    estimator: EstimatorConfig
    ros2: Ros2Config = dataclasses.field(default_factory=Ros2Config)


def default_config_path() -> Path:
    """Path of the shipped ``default.toml``."""
    return Path(str(resources.files("tp_config").joinpath("default.toml")))


#: Deepest nesting of tables and arrays in a TOML file read: the run's own is 5
#: (``channel.downlink.delay`` in an experiment's scenario); the loader's merge and
#: copies recurse, and Python's stack would not take a thousand.
MAX_TOML_DEPTH = 32


def read_toml(path: str | Path, key: str, value: object = None) -> dict[str, Any]:
    """The table of the TOML file at ``path``, read bounded (:mod:`tp_common.files`).

    Raises
    ------
    ConfigError
        Naming ``key`` and ``value`` (default: the path), when the file cannot
        be read, is larger than :data:`~tp_common.files.MAX_CONFIG_BYTES`, is not
        UTF-8 or not TOML, or nests deeper than :data:`MAX_TOML_DEPTH`.
    """
    value = str(path) if value is None else value
    try:
        table = tomllib.loads(read_text(path, MAX_CONFIG_BYTES))
    except FileError as exc:
        raise ConfigError(key, value, exc.reason) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(key, value, f"not valid TOML: {exc}") from None
    except RecursionError:
        raise ConfigError(key, value, f"nested deeper than {MAX_TOML_DEPTH} levels") from None
    if _depth(table) > MAX_TOML_DEPTH:
        raise ConfigError(key, value, f"nested deeper than {MAX_TOML_DEPTH} levels")
    return table


def _depth(value: Any) -> int:
    """How deeply tables and arrays nest in ``value`` (a plain value: 0)."""
    depth, level = 0, [value]
    while level:
        depth += 1
        nxt: list[Any] = []
        for v in level:
            if isinstance(v, dict):
                nxt.extend(v.values())
            elif isinstance(v, list):
                nxt.extend(v)
        level = nxt
    return depth - 1


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Deep-merge ``over`` into a copy of ``base`` (tables merge, values replace)."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


#: Longest array of the configuration: each is a short list a person writes (boxes,
#: people, a person's path, speed steps, estimators), and each item costs work
#: while the run goes (a box is a body the simulation collides with and the
#: renderers draw, a person is moved every step).
MAX_ARRAY_ITEMS = 1000


def convert(value: Any, hint: Any, key: str) -> Any:
    """Check ``value`` against the type ``hint``; return it in the field's type
    (a dataclass from its table, checked with its ``validate``); ``key`` names it
    in the :class:`ConfigError` of a bad value. Files that sections name and
    that are read with their own rules (a task file) are built with it, too."""
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(key, value, "must be a table")
        return _build(hint, value, key)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(key, value, "must be a number")
        if not math.isfinite(value):
            raise ConfigError(key, value, "must be finite")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, value, "must be an integer")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, value, "must be true or false")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(key, value, "must be a string")
        return value
    if origin is tuple:
        (item_hint, _) = typing.get_args(hint)
        if not isinstance(value, list):
            raise ConfigError(key, value, "must be an array")
        if len(value) > MAX_ARRAY_ITEMS:
            raise ConfigError(key, f"{len(value)} items", f"at most {MAX_ARRAY_ITEMS}")
        return tuple(convert(v, item_hint, f"{key}[{i}]") for i, v in enumerate(value))
    raise TypeError(f"unsupported config field type {hint!r} at {key}")  # a bug, not input


def _build(cls: Any, table: dict[str, Any], path: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    for key, value in table.items():
        if key not in hints:
            raise ConfigError(f"{path}.{key}", value, "unknown key")
    kwargs: dict[str, Any] = {}
    optional = {f.name for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}
    for name in names:
        if name not in table:
            if name in optional:
                continue
            raise ConfigError(f"{path}.{name}", None, "missing key")
        kwargs[name] = convert(table[name], hints[name], f"{path}.{name}")
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if validate is not None:
        try:
            validate()
        except _FieldError as exc:
            raise ConfigError(f"{path}.{exc.name}", getattr(obj, exc.name), exc.reason) from None
        except ArithmeticError as exc:  # a model's parameters overflow its formulas
            raise ConfigError(path, table, f"out of range ({exc})") from None
    return obj


def _delay_tables(raw: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """The ``[channel.<direction>.delay]`` tables present in ``raw``."""
    out = []
    channel = raw.get("channel", {})
    for direction in ("uplink", "downlink"):
        link = channel.get(direction, {}) if isinstance(channel, dict) else {}
        table = link.get("delay") if isinstance(link, dict) else None
        if isinstance(table, dict):
            out.append((direction, table))
    return out


def _prepare_user_delays(user: dict[str, Any], default: dict[str, Any]) -> None:
    """Make a user's delay tables merge sensibly over the defaults (in place).

    A user's table that names ``model`` describes a new distribution and replaces
    the default's table whole (a gamma's ``std_s`` must not leak into a constant
    delay). A moment given in
    steps replaces the default's moment in seconds; giving both is an error.
    """
    defaults = dict(_delay_tables(default))
    for direction, table in _delay_tables(user):
        base = defaults.get(direction, {})
        for stem in ("mean", "std"):
            if f"{stem}_steps" in table and f"{stem}_s" in table:
                raise ConfigError(
                    f"channel.{direction}.delay.{stem}_steps",
                    table[f"{stem}_steps"],
                    f"give {stem}_s or {stem}_steps, not both",
                )
        if "model" in table:
            if not isinstance(table["model"], str) or table["model"] not in DELAY_MODELS:
                raise ConfigError(
                    f"channel.{direction}.delay.model",
                    table["model"],
                    f"must be one of {', '.join(sorted(DELAY_MODELS))}",
                )
            base.clear()
        for stem in ("mean", "std"):
            if f"{stem}_steps" in table:
                base.pop(f"{stem}_s", None)


def _steps_to_seconds(raw: dict[str, Any]) -> None:
    """Rewrite ``mean_steps``/``std_steps`` of each delay table into seconds (in place)."""
    remote = raw.get("remote")
    rate = remote.get("rate_hz") if isinstance(remote, dict) else None
    for direction, table in _delay_tables(raw):
        for stem in ("mean", "std"):
            steps_key = f"{stem}_steps"
            if steps_key not in table:
                continue
            key = f"channel.{direction}.delay.{steps_key}"
            steps = table.pop(steps_key)
            if isinstance(steps, bool) or not isinstance(steps, int | float):
                raise ConfigError(key, steps, "must be a number")
            try:
                finite = math.isfinite(float(steps))
            except OverflowError:
                finite = False
            if not finite:
                raise ConfigError(key, steps, "must be finite")
            if isinstance(rate, bool) or not isinstance(rate, int | float) or rate <= 0:
                raise ConfigError("remote.rate_hz", rate, "must be > 0 to convert steps")
            table[f"{stem}_s"] = float(steps) / float(rate)


def _first_leaf(key: str, value: Any) -> tuple[str, Any]:
    """The dotted key and value of the first plain value in a (nested) table."""
    while isinstance(value, dict) and value:
        name, value = next(iter(value.items()))
        key = f"{key}.{name}"
    return key, value


def _merge_calibration(raw: dict[str, Any], base_dir: Path | None) -> None:
    """Merge the file ``[estimator] calibration`` names over ``[estimator]`` (in place).

    A relative path is taken from ``base_dir``, the directory of the run
    configuration file that names it (the working directory when there is none),
    so a run's config and its calibration can move together. The file may set
    ``[estimator]`` keys only (a calibration is what the operator knows of the
    robot, not how the robot is), and not ``calibration`` itself; the merged
    values are checked as the section's own are.
    """
    est = raw.get("estimator")
    name = est.get("calibration", "") if isinstance(est, dict) else ""
    if not isinstance(name, str) or not name:
        return
    path = Path(name).expanduser()
    if not path.is_absolute():
        path = (base_dir if base_dir is not None else Path.cwd()) / path
    with contextlib.suppress(OSError, RuntimeError):  # a symlink loop: read_toml says so
        path = path.resolve()
    table = read_toml(path, "estimator.calibration", name)
    where = f"only [estimator] keys may be set in the calibration file {path}"
    for key, value in table.items():
        if key != "estimator" or not isinstance(value, dict):
            raise ConfigError(*_first_leaf(key, value), where)
    over = table.get("estimator", {})
    if "calibration" in over:
        raise ConfigError("estimator.calibration", over["calibration"],
                          f"a calibration file ({path}) cannot name another")  # fmt: skip
    assert isinstance(est, dict)
    raw["estimator"] = _merge(est, over)
    raw["estimator"]["calibration"] = str(path)


def parse_config(
    user: dict[str, Any], default: dict[str, Any] | None = None, base_dir: Path | None = None
) -> RunConfig:
    """Merge a user's TOML table over the defaults and build a :class:`RunConfig`.

    ``base_dir`` is where a relative ``[estimator] calibration`` path is taken
    from (default: the working directory). The obstacles of ``[operator.task]
    file`` are not in the room yet: :func:`tp_common.task.with_task_room` adds
    them (the task module builds on this one, not the other way round).
    """
    if default is None:
        default = read_toml(default_config_path(), "default.toml")
    default = copy.deepcopy(default)
    user = copy.deepcopy(user)
    _prepare_user_delays(user, default)
    raw = _merge(default, user)
    _steps_to_seconds(raw)
    _merge_calibration(raw, base_dir)
    return _build_run(raw)


def _build_run(raw: dict[str, Any]) -> RunConfig:
    for key, value in raw.items():
        if key not in {f.name for f in dataclasses.fields(RunConfig)}:
            raise ConfigError(key, value, "unknown section")
    hints = typing.get_type_hints(RunConfig)
    kwargs = {}
    for f in dataclasses.fields(RunConfig):
        if f.name not in raw:
            if f.default_factory is not dataclasses.MISSING:
                continue
            raise ConfigError(f.name, None, "missing section")
        kwargs[f.name] = convert(raw[f.name], hints[f.name], f.name)
    cfg = RunConfig(**kwargs)
    _check_run(cfg)
    return cfg


def _check_run(cfg: RunConfig) -> None:
    """The checks across sections: values each section allows that are still too
    much together (what they would cost to plan)."""
    raster = cfg.operator.raster
    drive_s = raster.drive_time_s(cfg.robot)
    if not drive_s <= MAX_PLANNED_PATH_S:
        raise ConfigError("operator.raster.legs", raster.legs,
                          f"the scan would take {drive_s:.3g} s to drive at its speeds, more "
                          f"than {MAX_PLANNED_PATH_S:g} s")  # fmt: skip


def check_horizon(cfg: RunConfig) -> None:
    """Check that the estimators' horizon can be derived from the downlink delay
    (``horizon_steps = 0``) within :data:`MAX_HORIZON_STEPS`, at the operator's
    rate and at the robot's (the offline lab's estimators tick at it).

    Not a check of the loader: the channel may be told a longer delay while it
    runs (the operator's horizon is set at its start).

    Raises
    ------
    ConfigError
        Naming ``estimator.horizon_steps``.
    """
    if cfg.estimator.horizon_steps != 0:
        return
    rate_hz = max(cfg.operator.rate_hz, cfg.remote.rate_hz)
    try:
        horizon_from_cdf(cfg.channel.downlink.delay.build().cdf, rate_hz, HORIZON_QUANTILE,
                         MAX_HORIZON_STEPS)  # fmt: skip
    except ValueError:
        why = (f"the horizon derived from [channel.downlink.delay] would be beyond "
               f"{MAX_HORIZON_STEPS} ticks: give horizon_steps (1 to {MAX_HORIZON_STEPS}; "
               "later poses are dropped)")  # fmt: skip
        raise ConfigError("estimator.horizon_steps", 0, why) from None


def with_zenoh_overrides(cfg: RunConfig, over: dict[str, Any]) -> RunConfig:
    """``cfg`` with keys of its ``[zenoh]`` section replaced by ``over`` (validated)."""
    if not over:
        return cfg
    table: dict[str, Any] = {}
    for f in dataclasses.fields(cfg.zenoh):
        value = getattr(cfg.zenoh, f.name)
        table[f.name] = list(value) if isinstance(value, tuple) else value
    table.update(over)
    return dataclasses.replace(cfg, zenoh=_build(ZenohConfig, table, "zenoh"))


def as_table(obj: Any) -> Any:
    """A configuration dataclass as the TOML table it could be read from
    (tuples as arrays; parameters left unset are left out)."""
    if dataclasses.is_dataclass(obj):
        out = {}
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if isinstance(value, float) and math.isnan(value):
                continue
            out[f.name] = as_table(value)
        return out
    if isinstance(obj, tuple):
        return [as_table(v) for v in obj]
    return obj


def with_channel_update(cfg: RunConfig, table: dict[str, Any]) -> RunConfig:
    """``cfg`` with its ``[channel]`` section updated by ``table`` (as a user's
    file would: a delay table naming ``model`` replaces the old one whole).

    Raises
    ------
    ConfigError
        Naming the bad key and value; ``cfg`` is not changed.
    """
    if not isinstance(table, dict):
        raise ConfigError("channel", table, "must be a table")
    return parse_config({"channel": table}, default=as_table(cfg))


def load_config(path: str | Path | None = None) -> RunConfig:
    """Load the default run, with the user's file at ``path`` merged over it
    (the task's obstacles not added: :func:`tp_common.task.with_task_room`)."""
    user = read_toml(path, "--config") if path is not None else {}
    return parse_config(user, base_dir=Path(path).resolve().parent if path is not None else None)


def check_operator_start(cfg: RunConfig) -> None:
    """Check what only the operator needs, before anything starts (tp-operator and
    tp-launch call it; the robot and the channel, perhaps on other hosts, need
    none of it): that a run folder can be made in ``[operator] out_dir``, the
    waypoints file when the source drives by it, and the estimators' horizon
    (:func:`check_horizon`).

    Raises
    ------
    ConfigError
        Naming the key, its value and why.
    """
    op = cfg.operator
    try:
        check_writable_dir(op.out_dir)
    except FileError as exc:
        raise ConfigError("operator.out_dir", op.out_dir, exc.reason) from None
    if op.source == "waypoints":
        from tp_common.trajectory import read_waypoints  # the path files build on this module

        read_waypoints(Path(op.waypoints.file))
    check_horizon(cfg)


__all__ = [
    "BoxConfig",
    "ChannelConfig",
    "ConfigError",
    "ConsoleConfig",
    "ControlConfig",
    "DelayConfig",
    "EstimatorConfig",
    "LinkConfig",
    "LossConfig",
    "OperatorConfig",
    "PersonConfig",
    "PlantConfig",
    "RasterConfig",
    "RecordConfig",
    "RemoteConfig",
    "RobotConfig",
    "RoomConfig",
    "Ros2Config",
    "RunConfig",
    "TaskConfig",
    "ZenohConfig",
    "as_table",
    "check_horizon",
    "check_operator_start",
    "convert",
    "default_config_path",
    "load_config",
    "parse_config",
    "read_toml",
    "split_bind",
    "with_channel_update",
    "with_zenoh_overrides",
]
