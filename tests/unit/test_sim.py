"""The pybullet robot follows body commands as a unicycle, and its errors are physical."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Iterator

import numpy as np
import pybullet as p
import pytest

from estimator import motion
from remote_site.sim import RobotSim
from tp_common.config import RobotConfig, load_config
from tp_common.model.robot import CAMERA_LINK, actual_geometry, robot_urdf

DT_S = 1.0 / 500.0


@pytest.fixture(scope="module")
def robot() -> RobotConfig:
    return load_config().robot


@pytest.fixture
def sim(robot: RobotConfig) -> Iterator[RobotSim]:
    s = RobotSim(robot, DT_S)
    yield s
    s.close()


def drive(sim: RobotSim, linear_mps: float, angular_radps: float, duration_s: float) -> None:
    for _ in range(round(duration_s / DT_S)):
        sim.step(linear_mps, angular_radps)


def unicycle(commands: list[tuple[float, float]]) -> tuple[float, float, float]:
    """Integrate per-tick body commands (m/s, rad/s) from the origin with the
    project's one motion model; (x, y, yaw), yaw unwrapped."""
    x = motion.roll_forward(np.zeros(3), np.asarray(commands, dtype=float).reshape(-1, 2), DT_S)
    turned = sum(w for _, w in commands) * DT_S
    return float(x[0]), float(x[1]), turned


def rate_limited(
    robot: RobotConfig, v: float, w: float, duration_s: float
) -> list[tuple[float, float]]:
    """Step commands towards (v, w) under the driver's acceleration limits."""
    out = []
    cv = cw = 0.0
    dv = robot.max_linear_accel_mps2 * DT_S
    dw = robot.max_angular_accel_radps2 * DT_S
    for _ in range(round(duration_s / DT_S)):
        cv += max(-dv, min(dv, v - cv))
        cw += max(-dw, min(dw, w - cw))
        out.append((cv, cw))
    return out


def test_starts_at_origin(sim: RobotSim) -> None:
    assert sim.pose() == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)


def test_straight_line(sim: RobotSim) -> None:
    drive(sim, 0.3, 0.0, 3.0)
    x, y, yaw = sim.pose()
    assert x == pytest.approx(0.9, abs=0.02)
    assert abs(y) < 0.01
    assert abs(yaw) < math.radians(1.0)


def test_turn_in_place(sim: RobotSim) -> None:
    drive(sim, 0.0, 0.5, 2.0)
    x, y, yaw = sim.pose()
    assert yaw == pytest.approx(1.0, abs=0.03)
    assert math.hypot(x, y) < 0.01


def test_arc_matches_unicycle(sim: RobotSim) -> None:
    drive(sim, 0.3, 0.3, 3.0)
    x, y, yaw = sim.pose()
    ux, uy, uyaw = unicycle([(0.3, 0.3)] * 1500)
    assert math.hypot(x - ux, y - uy) < 0.02
    assert yaw == pytest.approx(uyaw, abs=0.03)


@pytest.mark.parametrize(("v", "w"), [(0.3, 0.3), (0.5, -0.5), (0.5, 0.0), (0.0, 0.5)])
def test_rate_limited_commands_are_followed_closely(
    sim: RobotSim, robot: RobotConfig, v: float, w: float
) -> None:
    # Commands within the driver's limits, as the remote site sends them, are
    # followed to a fraction of the measurement noise: the estimator's unicycle
    # model is then the truth.
    commands = rate_limited(robot, v, w, 3.0)
    for cv, cw in commands:
        sim.step(cv, cw)
    x, y, yaw = sim.pose()
    ux, uy, uyaw = unicycle(commands)
    assert math.hypot(x - ux, y - uy) < 0.002
    assert yaw == pytest.approx(uyaw, abs=0.002)


def test_zero_command_keeps_still(sim: RobotSim) -> None:
    z0 = p.getBasePositionAndOrientation(sim.body_id, physicsClientId=sim.client_id)[0][2]
    heights = []
    for _ in range(round(1.0 / DT_S)):
        sim.step(0.0, 0.0)
        heights.append(
            p.getBasePositionAndOrientation(sim.body_id, physicsClientId=sim.client_id)[0][2]
        )
    x, y, yaw = sim.pose()
    assert math.hypot(x, y) < 0.001
    assert abs(yaw) < 1e-3
    # Resting on its wheels, not bouncing.
    assert max(abs(h - z0) for h in heights) < 1e-5


def test_wheel_speeds_follow_nominal_kinematics(sim: RobotSim, robot: RobotConfig) -> None:
    drive(sim, 0.3, 0.0, 0.5)
    left, right = sim.wheel_speeds()
    assert left == pytest.approx(0.3 / robot.wheel_radius_m, rel=0.01)
    assert right == pytest.approx(0.3 / robot.wheel_radius_m, rel=0.01)
    drive(sim, 0.0, 0.5, 0.5)
    rim = 0.5 * robot.track_width_m / 2 / robot.wheel_radius_m
    left, right = sim.wheel_speeds()
    assert left == pytest.approx(-rim, rel=0.01)
    assert right == pytest.approx(rim, rel=0.01)


def test_reset_places_the_robot(sim: RobotSim) -> None:
    drive(sim, 0.4, 0.2, 1.0)
    sim.reset(1.0, -2.0, math.pi)
    x, y, yaw = sim.pose()
    assert (x, y) == pytest.approx((1.0, -2.0), abs=1e-9)
    assert -math.pi < yaw <= math.pi
    assert abs(yaw) == pytest.approx(math.pi, abs=1e-9)
    sim.reset(0.5, 0.5, 0.3)
    drive(sim, 0.3, 0.0, 1.0)
    x, y, yaw = sim.pose()
    # It moves along its new heading.
    assert math.atan2(y - 0.5, x - 0.5) == pytest.approx(0.3, abs=0.01)
    assert math.hypot(x - 0.5, y - 0.5) == pytest.approx(0.3, abs=0.02)


def test_two_instances_are_independent(robot: RobotConfig) -> None:
    a = RobotSim(robot, DT_S)
    b = RobotSim(robot, DT_S)
    alone = RobotSim(robot, DT_S)
    try:
        assert len({a.client_id, b.client_id, alone.client_id}) == 3
        for _ in range(500):
            a.step(0.3, 0.2)
            b.step(0.0, 0.0)
            alone.step(0.3, 0.2)
        assert math.hypot(*b.pose()[:2]) < 0.001
        assert a.pose()[0] > 0.25
        # Stepping b in between changed nothing in a's world.
        assert a.pose() == pytest.approx(alone.pose(), abs=1e-9)
        b.close()
        a.step(0.3, 0.2)
        assert a.pose()[0] > 0.25
    finally:
        for s in (a, b, alone):
            s.close()


@pytest.mark.parametrize("ratio", [1.02, 1 / 1.02])
def test_wheel_diameter_error_curves_a_straight_command(robot: RobotConfig, ratio: float) -> None:
    with RobotSim(robot, DT_S, wheel_diameter_ratio=ratio) as s:
        drive(s, 0.3, 0.0, 3.0)
        _, y, yaw = s.pose()
    geo = actual_geometry(robot, wheel_diameter_ratio=ratio)
    # Both wheels turn at the nominal 0.3 / r; the larger one covers more ground, so
    # the robot turns away from it: left (counter-clockwise) when the right is larger.
    wheel_radps = 0.3 / robot.wheel_radius_m
    yaw_rate = wheel_radps * (geo.right_radius_m - geo.left_radius_m) / robot.track_width_m
    expected = yaw_rate * 3.0
    assert abs(expected) > math.radians(2.0)
    assert yaw == pytest.approx(expected, rel=0.1)
    assert math.copysign(1.0, y) == math.copysign(1.0, expected)


def test_wheelbase_error_changes_the_turn_rate(robot: RobotConfig) -> None:
    with RobotSim(robot, DT_S, wheelbase_scale=1.05) as s:
        drive(s, 0.0, 0.5, 2.0)
        yaw = s.pose()[2]
    # The same wheel speeds on a wider track turn the robot more slowly.
    assert yaw == pytest.approx(1.0 / 1.05, abs=0.015)
    assert yaw < 0.97


def test_close_is_idempotent(robot: RobotConfig) -> None:
    s = RobotSim(robot, DT_S)
    cid = s.client_id
    s.close()
    s.close()
    assert not p.isConnected(physicsClientId=cid)


def test_model_geometry(sim: RobotSim, robot: RobotConfig) -> None:
    cid, body = sim.client_id, sim.body_id
    masses = [p.getDynamicsInfo(body, j, physicsClientId=cid)[0] for j in range(-1, 7)]
    assert p.getNumJoints(body, physicsClientId=cid) == 7
    assert sum(masses) == pytest.approx(16.0, abs=1.0)
    names = {
        p.getJointInfo(body, j, physicsClientId=cid)[12].decode(): j
        for j in range(p.getNumJoints(body, physicsClientId=cid))
    }
    camera, camera_q = p.getLinkState(body, names[CAMERA_LINK], physicsClientId=cid)[:2]
    # The camera is at the top of the robot, as tall as configured, looking forward.
    assert camera[2] == pytest.approx(robot.height_m - 0.03, abs=0.02)
    optical_axis_x = p.getMatrixFromQuaternion(camera_q)[0]
    assert optical_axis_x > 0.999
    for side, sign in (("left_wheel", 1.0), ("right_wheel", -1.0)):
        y = p.getLinkState(body, names[side], physicsClientId=cid)[0][1]
        assert y == pytest.approx(sign * robot.track_width_m / 2, abs=1e-3)


def _attr(element: ET.Element, path: str, name: str) -> str:
    found = element.find(path)
    assert found is not None, path
    value = found.get(name)
    assert value is not None, name
    return value


def test_urdf_carries_the_geometry_errors(robot: RobotConfig) -> None:
    root = ET.fromstring(robot_urdf(robot, wheel_diameter_ratio=1.02, wheelbase_scale=1.1))
    radii = {
        link.get("name"): float(_attr(link, "collision/geometry/sphere", "radius"))
        for link in root.iter("link")
        if link.get("name") in ("left_wheel", "right_wheel")
    }
    assert radii["right_wheel"] / radii["left_wheel"] == pytest.approx(1.02)
    assert (radii["right_wheel"] + radii["left_wheel"]) / 2 == pytest.approx(robot.wheel_radius_m)
    ys = {
        joint.get("name"): float(_attr(joint, "origin", "xyz").split()[1])
        for joint in root.iter("joint")
    }
    track = ys["left_wheel_joint"] - ys["right_wheel_joint"]
    assert track == pytest.approx(1.1 * robot.track_width_m)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.inf, math.nan])
def test_rejects_impossible_errors(robot: RobotConfig, bad: float) -> None:
    with pytest.raises(ValueError, match="wheel_diameter_ratio"):
        RobotSim(robot, DT_S, wheel_diameter_ratio=bad)
    with pytest.raises(ValueError, match="wheelbase_scale"):
        RobotSim(robot, DT_S, wheelbase_scale=bad)
