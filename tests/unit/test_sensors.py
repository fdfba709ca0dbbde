"""The remote site's sensors on their own: odometry and its systematic errors,
pose noise, sensor schedules, the head camera's renderer, and the sensors' wire
messages."""

from __future__ import annotations

import dataclasses
import math
import time

import msgpack
import numpy as np
import pytest

from remote_site.loop import Schedule
from remote_site.noise import NormalBlocks
from remote_site.odometry import Odometer
from remote_site.sim import RobotSim
from tp_common.config import ConfigError, RunConfig, parse_config
from tp_common.model.render import FrameRequest, Renderer
from tp_common.model.robot import actual_geometry
from tp_common.wire import (
    CameraFrame,
    Collision,
    Odometry,
    WireError,
    decode_camera,
    decode_collision,
    decode_odom,
    encode_camera,
    encode_collision,
    encode_odom,
)

DT_S = 1.0 / 500.0


def _drive(sim: RobotSim, odom: Odometer, v: float, w: float, seconds: float) -> None:
    for _ in range(round(seconds / DT_S)):
        sim.step(v, w)
        odom.update(*sim.wheel_speeds(), DT_S)


def test_odometry_of_a_nominal_robot_follows_the_truth(cfg: RunConfig) -> None:
    with RobotSim(cfg.robot, DT_S) as sim:
        odom = Odometer(cfg.robot, 0.0, np.random.default_rng(0), sim.pose())
        _drive(sim, odom, 0.3, 0.3, 3.0)
        x, y, yaw = sim.pose()
    ox, oy, oyaw = odom.pose
    assert math.hypot(x, y) > 0.8
    assert math.hypot(ox - x, oy - y) < 0.003
    assert oyaw == pytest.approx(yaw, abs=0.002)


def test_wheel_diameter_error_curves_the_truth_but_not_the_odometry(cfg: RunConfig) -> None:
    e_d = 1.02
    with RobotSim(cfg.robot, DT_S, wheel_diameter_ratio=e_d) as sim:
        odom = Odometer(cfg.robot, 0.0, np.random.default_rng(0), sim.pose())
        _drive(sim, odom, 0.3, 0.0, 3.0)
        _, y, yaw = sim.pose()
    _, oy, oyaw = odom.pose
    # Equal encoder speeds: the odometry believes it drove straight ...
    assert abs(oyaw) < 1e-3 and abs(oy) < 1e-3
    # ... while the larger right wheel turned the robot left, as E_d predicts.
    geo = actual_geometry(cfg.robot, wheel_diameter_ratio=e_d)
    expected = 0.3 / cfg.robot.wheel_radius_m * (geo.right_radius_m - geo.left_radius_m)
    expected *= 3.0 / cfg.robot.track_width_m
    assert yaw - oyaw == pytest.approx(expected, rel=0.1)
    assert y > 0.01


def test_wheelbase_error_makes_the_odometry_overstate_turns(cfg: RunConfig) -> None:
    e_b = 1.05
    with RobotSim(cfg.robot, DT_S, wheelbase_scale=e_b) as sim:
        odom = Odometer(cfg.robot, 0.0, np.random.default_rng(0), sim.pose())
        _drive(sim, odom, 0.0, 0.5, 2.0)
        yaw = sim.pose()[2]
    # The odometry assumes the nominal wheelbase: it believes it turned E_b times
    # further than the robot did.
    assert odom.yaw_unwrapped_rad == pytest.approx(1.0, abs=0.02)
    assert odom.yaw_unwrapped_rad / yaw == pytest.approx(e_b, abs=0.01)


def test_slip_is_random_zero_mean_and_seeded(cfg: RunConfig) -> None:
    def run(seed: int, slip: float) -> tuple[float, float, float]:
        odom = Odometer(cfg.robot, slip, np.random.default_rng(seed))
        for _ in range(2000):
            odom.update(3.0, 3.0, DT_S)
        return odom.pose

    clean = run(0, 0.0)
    assert clean == pytest.approx((1.2, 0.0, 0.0), abs=1e-9)
    a, b, c = run(1, 0.05), run(1, 0.05), run(2, 0.05)
    assert a == b  # the same seed, the same slip
    assert a != c
    # Random slip wanders the odometry a little, without a systematic bias.
    assert math.hypot(a[0] - clean[0], a[1] - clean[1]) < 0.05
    assert a != pytest.approx(clean, abs=1e-6)


def test_noise_blocks_have_the_asked_spread_and_are_seeded() -> None:
    def draw(seed: int) -> np.ndarray:
        blocks = NormalBlocks(np.random.default_rng(seed), (1e-3, 0.0, 2.0), block=100)
        return np.array([blocks.next() for _ in range(5000)])  # across many blocks

    a = draw(3)
    assert np.array_equal(a, draw(3))
    assert not np.array_equal(a, draw(4))
    assert a.std(axis=0) == pytest.approx([1e-3, 0.0, 2.0], rel=0.05)
    assert np.abs(a.mean(axis=0)) == pytest.approx([0.0, 0.0, 0.0], abs=0.1)


@pytest.mark.parametrize(
    ("sensor_hz", "n"), [(500.0, 500), (10.0, 10), (30.0, 30), (0.0, 0), (1000.0, 500)]
)
def test_sensor_schedule_keeps_its_mean_rate(sensor_hz: float, n: int) -> None:
    due = Schedule(500.0, sensor_hz).due
    steps = [k for k in range(1, 501) if due(k)]
    assert len(steps) == n
    if n > 1:
        gaps = np.diff(steps)
        assert gaps.max() - gaps.min() <= 1  # evenly spread


def _request(sim: RobotSim, step: int = 1) -> FrameRequest:
    position, orientation = sim.camera_pose()
    return FrameRequest(step, time.time_ns(), sim.time_s, position, orientation)


def test_camera_frame_has_the_configured_size_and_shows_the_room(cfg: RunConfig) -> None:
    remote = dataclasses.replace(cfg.remote, camera_width_px=96, camera_height_px=64)
    renderer = Renderer(remote)
    try:
        with RobotSim(cfg.robot, DT_S, room=remote.room) as sim:
            data = renderer.render(_request(sim))
    finally:
        renderer.close()
    img = np.frombuffer(data, dtype=np.uint8).reshape(64, 96, 3)
    # Not a blank frame: floor, walls and furniture in many colours.
    assert img.std() > 20
    assert len(np.unique(img.reshape(-1, 3), axis=0)) >= 5
    # Straight ahead is the blue cupboard against the far wall.
    r, g, b = img[32, 48].astype(int)
    assert b > r + 40 and b > g + 20


def test_camera_sees_a_person_walk_by(cfg: RunConfig) -> None:
    renderer = Renderer(cfg.remote)
    try:
        with RobotSim(cfg.robot, DT_S, room=cfg.remote.room) as sim:
            sim.reset(0.0, 0.0, -math.pi / 2)  # facing the visitor's path along y = -1.05
            req = _request(sim)
            frames = [
                np.frombuffer(renderer.render(dataclasses.replace(req, time_s=t)), np.uint8)
                for t in (0.0, 0.0, 2.0)
            ]
    finally:
        renderer.close()
    assert np.array_equal(frames[0], frames[1])  # a function of time: the same scene
    assert not np.array_equal(frames[0], frames[2])  # the person has moved


def test_odom_round_trip() -> None:
    o = Odometry(5, 123, 5, 1.0, -2.0, 0.5, 3.1, 2.9)
    assert decode_odom(encode_odom(o)) == o
    m = msgpack.unpackb(encode_odom(o))
    assert m["ver"] == 1 and m["wheel_left"] == 3.1


def test_camera_round_trip_and_foreign_frame() -> None:
    f = CameraFrame(2, 9, 100, 4, 2, bytes(range(24)))
    assert decode_camera(encode_camera(f)) == f
    raw = msgpack.packb(
        {"ver": 1, "seq": 0, "stamp_ns": 1, "step": 1, "width": 1, "height": 1,
         "encoding": "rgb8", "data": b"\x01\x02\x03"}, use_bin_type=True,
    )  # fmt: skip
    assert decode_camera(raw).data == b"\x01\x02\x03"


def test_collision_round_trip() -> None:
    c = Collision(3, 10, 999, 3, "table")
    assert decode_collision(encode_collision(c)) == c


def _odom(**over: object) -> bytes:
    m: dict[str, object] = {"ver": 1, "seq": 1, "stamp_ns": 1, "step": 1, "x": 0.0, "y": 0.0,
                            "yaw": 0.0, "wheel_left": 0.0, "wheel_right": 0.0}  # fmt: skip
    m.update(over)
    return msgpack.packb({k: v for k, v in m.items() if v is not ...}, use_bin_type=True)


def _frame(**over: object) -> bytes:
    m: dict[str, object] = {"ver": 1, "seq": 1, "stamp_ns": 1, "step": 1, "width": 2,
                            "height": 1, "encoding": "rgb8", "data": bytes(6)}  # fmt: skip
    m.update(over)
    return msgpack.packb({k: v for k, v in m.items() if v is not ...}, use_bin_type=True)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (_odom(x=math.nan), "non-finite x"),
        (_odom(wheel_left="fast"), "bad wheel_left"),
        (_odom(wheel_right=...), "bad wheel_right"),
        (_odom(step=True), "bad step"),
        (_odom(ver=2), "other ver"),
        (_odom(seq=-1), "negative header"),
        (_odom()[:-2], "not msgpack"),
    ],
)
def test_malformed_odom_is_refused(payload: bytes, reason: str) -> None:
    with pytest.raises(WireError) as info:
        decode_odom(payload)
    assert info.value.reason == reason


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (_frame(data=bytes(5)), "bad data size"),
        (_frame(data="pixels"), "bad data"),
        (_frame(data=...), "bad data"),
        (_frame(encoding="jpeg"), "bad encoding"),
        (_frame(width=0), "bad size"),
        (_frame(height=-3), "bad size"),
        (_frame(width=2.0), "bad width"),
        (_frame(stamp_ns=...), "bad stamp_ns"),
        (msgpack.packb([1, 2]), "not a map"),
    ],
)
def test_malformed_camera_frame_is_refused(payload: bytes, reason: str) -> None:
    with pytest.raises(WireError) as info:
        decode_camera(payload)
    assert info.value.reason == reason


@pytest.mark.parametrize(
    ("remote", "key"),
    [
        ({"wheel_diameter_ratio": 0.0}, "remote.wheel_diameter_ratio"),
        ({"wheel_slip_std": -0.1}, "remote.wheel_slip_std"),
        ({"odom_rate_hz": -1.0}, "remote.odom_rate_hz"),
        ({"camera_rate_hz": -1.0}, "remote.camera_rate_hz"),
        ({"camera_width_px": 160.5}, "remote.camera_width_px"),
        ({"camera_width_px": 1000, "camera_height_px": 1000}, "remote.camera_width_px"),
        ({"camera_fov_deg": 180.0}, "remote.camera_fov_deg"),
    ],
)
def test_bad_sensor_settings_name_the_key(remote: dict, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config({"remote": remote})
    assert info.value.key == key
