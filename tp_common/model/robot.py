"""The URDF of our Beam-Plus-like differential-drive telepresence robot.

The model is generated from a :class:`~tp_common.config.RobotConfig` rather than
shipped as a file, so the geometry the simulator drives is always the geometry the
configuration (and therefore the estimator's nominal kinematics) describes.

Frames follow REP 103: x forward, y left, z up. The base frame sits at the
midpoint of the wheel axle, ``wheel_radius_m`` above the ground; its ground
projection is the reference point of the unicycle model. The base's centre of mass
is put at that origin too, because pybullet reports a base pose at its inertial
frame: keeping the two equal makes the reported pose the axle midpoint.

Links::

    base_link ── left_wheel   (continuous, axis +y, at y = +track/2)
              ├─ right_wheel  (continuous, axis +y, at y = -track/2)
              ├─ front_caster (fixed sphere)
              ├─ rear_caster  (fixed sphere)
              └─ mast ── head ── camera (at the top front of the head, looking +x)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tp_common.config import RobotConfig

BASE_LINK = "base_link"
LEFT_WHEEL_LINK = "left_wheel"
RIGHT_WHEEL_LINK = "right_wheel"
LEFT_WHEEL_JOINT = "left_wheel_joint"
RIGHT_WHEEL_JOINT = "right_wheel_joint"
FRONT_CASTER_LINK = "front_caster"
REAR_CASTER_LINK = "rear_caster"
CAMERA_LINK = "camera"

#: Masses (kg); they sum to about a Beam Plus's 16 kg. Batteries and drive motors
#: sit low between the wheels, so the base carries most of it and the centre of mass
#: stays low (about 0.25 m): hard acceleration must not lift the wheels.
BASE_MASS_KG = 11.0
WHEEL_MASS_KG = 1.0
CASTER_MASS_KG = 0.15
MAST_MASS_KG = 1.0
HEAD_MASS_KG = 1.8
CAMERA_MASS_KG = 0.05

BASE_HEIGHT_M = 0.12
#: Ground clearance of the base box's underside at rest (m).
BASE_CLEARANCE_M = 0.04
WHEEL_WIDTH_M = 0.04
CASTER_RADIUS_M = 0.03
#: The casters stop this far above the ground when the base is level (m). With four
#: contacts on a flat floor the load split is indeterminate and Bullet's solver is
#: free to put all of it on the (frictionless) casters, leaving the wheels without
#: grip; the gap makes the wheels carry the weight and the casters only stop pitching.
CASTER_GAP_M = 0.002
#: How far the casters sit inside the base's front and rear edges (m).
CASTER_INSET_M = 0.06
MAST_SIDE_M = 0.05
#: The mast stands slightly behind the axle, as on a Beam; this biases the static
#: load onto the rear caster so the robot rests deterministically on it.
MAST_X_M = -0.05
HEAD_SIZE_M = (0.06, 0.34, 0.24)
#: The camera sits this far below the top of the head, at its front face (m).
CAMERA_BELOW_HEAD_TOP_M = 0.03


@dataclass(frozen=True)
class WheelGeometry:
    """The simulated (actual) drive geometry, which may differ from the nominal one.

    Attributes
    ----------
    left_radius_m, right_radius_m : float
        Wheel radii (m).
    track_width_m : float
        Distance between the wheels' ground contact points (m).
    """

    left_radius_m: float
    right_radius_m: float
    track_width_m: float


def actual_geometry(
    robot: RobotConfig,
    *,
    wheel_diameter_ratio: float = 1.0,
    wheelbase_scale: float = 1.0,
    wheel_radius_scale: float = 1.0,
) -> WheelGeometry:
    """The drive geometry of a robot with UMBMark-style systematic errors.

    Parameters
    ----------
    robot : RobotConfig
        Nominal geometry.
    wheel_diameter_ratio : float
        E_d = D_right / D_left (dimensionless, > 0). The mean diameter is kept
        nominal, as in UMBMark.
    wheelbase_scale : float
        E_b = actual / nominal track width (dimensionless, > 0).
    wheel_radius_scale : float
        Mean actual / nominal wheel radius (dimensionless, > 0): a linear scale
        error on top of UMBMark's two.

    Returns
    -------
    WheelGeometry
        Radii and track width (m).
    """
    if not (wheel_diameter_ratio > 0 and math.isfinite(wheel_diameter_ratio)):
        raise ValueError(f"wheel_diameter_ratio must be finite and > 0, got {wheel_diameter_ratio}")
    if not (wheelbase_scale > 0 and math.isfinite(wheelbase_scale)):
        raise ValueError(f"wheelbase_scale must be finite and > 0, got {wheelbase_scale}")
    if not (wheel_radius_scale > 0 and math.isfinite(wheel_radius_scale)):
        raise ValueError(f"wheel_radius_scale must be finite and > 0, got {wheel_radius_scale}")
    r = robot.wheel_radius_m * wheel_radius_scale
    e_d = wheel_diameter_ratio
    return WheelGeometry(
        left_radius_m=r * 2.0 / (1.0 + e_d),
        right_radius_m=r * 2.0 * e_d / (1.0 + e_d),
        track_width_m=robot.track_width_m * wheelbase_scale,
    )


def rest_pitch_rad(robot: RobotConfig) -> float:
    """The nominal pitch at which the robot rests on its wheels and rear caster.

    Parameters
    ----------
    robot : RobotConfig
        Nominal geometry.

    Returns
    -------
    float
        Pitch of the base about its y axis (rad, negative: nose up), with the axle
        ``wheel_radius_m`` above the ground.
    """
    r = robot.wheel_radius_m
    cx = robot.base_length_m / 2.0 - CASTER_INSET_M
    cz = CASTER_RADIUS_M + CASTER_GAP_M - r
    # The rear caster's centre (-cx, cz) rotated by the pitch b must come down to
    # CASTER_RADIUS_M above the ground: cx sin b + cz cos b = CASTER_RADIUS_M - r.
    target = CASTER_RADIUS_M - r
    b = -CASTER_GAP_M / cx
    for _ in range(4):  # Newton, from the small-angle answer
        b -= (cx * math.sin(b) + cz * math.cos(b) - target) / (cx * math.cos(b) - cz * math.sin(b))
    return b


def camera_offset_m(robot: RobotConfig) -> tuple[float, float, float]:
    """Where the head camera's frame sits in the base frame (m): the sum of the
    mast, head and camera joints of :func:`robot_urdf`."""
    head_x = HEAD_SIZE_M[0]
    head_top = robot.height_m - robot.wheel_radius_m
    return (MAST_X_M + head_x / 2.0, 0.0, head_top - CAMERA_BELOW_HEAD_TOP_M)


def camera_pose(
    robot: RobotConfig, x: float, y: float, yaw: float
) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """The head camera's world pose when the robot rests at ``(x, y, yaw)`` (m, m, rad).

    The same frame as the simulation's camera link (x along the optical axis, z up)
    for a robot at rest on a flat floor, computed from the nominal geometry alone:
    the operator renders its predicted view with it.

    Returns
    -------
    tuple
        Position (m) and orientation quaternion ``(x, y, z, w)``.
    """
    ox, _, oz = camera_offset_m(robot)
    b = rest_pitch_rad(robot)
    # Base frame: at the axle height, pitched by b about its y axis, then yawed.
    fx = ox * math.cos(b) + oz * math.sin(b)
    fz = -ox * math.sin(b) + oz * math.cos(b)
    position = (x + fx * math.cos(yaw), y + fx * math.sin(yaw), robot.wheel_radius_m + fz)
    cy, sy = math.cos(yaw / 2.0), math.sin(yaw / 2.0)
    cp, sp = math.cos(b / 2.0), math.sin(b / 2.0)
    return position, (-sy * sp, cy * sp, sy * cp, cy * cp)


def _f(value: float) -> str:
    return f"{value:.9g}"


def _xyz(x: float, y: float, z: float) -> str:
    return f"{_f(x)} {_f(y)} {_f(z)}"


def _box_inertia(mass: float, sx: float, sy: float, sz: float) -> tuple[float, float, float]:
    return (
        mass * (sy**2 + sz**2) / 12.0,
        mass * (sx**2 + sz**2) / 12.0,
        mass * (sx**2 + sy**2) / 12.0,
    )


def _inertial(mass: float, ixx: float, iyy: float, izz: float, xyz: str = "0 0 0") -> str:
    return (
        f'    <inertial>\n      <origin xyz="{xyz}" rpy="0 0 0"/>\n'
        f'      <mass value="{_f(mass)}"/>\n'
        f'      <inertia ixx="{_f(ixx)}" ixy="0" ixz="0"'
        f' iyy="{_f(iyy)}" iyz="0" izz="{_f(izz)}"/>\n'
        f"    </inertial>\n"
    )


def _box_link(
    name: str, mass: float, size: tuple[float, float, float], center: str, *, collide: bool
) -> str:
    ixx, iyy, izz = _box_inertia(mass, *size)
    geometry = f'<geometry><box size="{_xyz(*size)}"/></geometry>'
    origin = f'<origin xyz="{center}" rpy="0 0 0"/>'
    collision = f"    <collision>{origin}{geometry}</collision>\n" if collide else ""
    return (
        f'  <link name="{name}">\n'
        + _inertial(mass, ixx, iyy, izz, center)
        + f'    <visual>{origin}{geometry}<material name="grey"/></visual>\n'
        + collision
        + "  </link>\n"
    )


def _sphere_geometry(radius: float) -> str:
    return f'<origin xyz="0 0 0" rpy="0 0 0"/><geometry><sphere radius="{_f(radius)}"/></geometry>'


def _wheel_link(name: str, radius: float) -> str:
    m = WHEEL_MASS_KG
    i_axle = 0.5 * m * radius**2
    i_diam = m * (3.0 * radius**2 + WHEEL_WIDTH_M**2) / 12.0
    # pybullet's cylinders have their axis along z; turn it onto the axle (y).
    cyl = f'<origin xyz="0 0 0" rpy="{_f(math.pi / 2)} 0 0"/>'
    cyl += f'<geometry><cylinder radius="{_f(radius)}" length="{_f(WHEEL_WIDTH_M)}"/></geometry>'
    # The collision is a sphere of the wheel's radius, not the cylinder: a cylinder
    # on a plane touches along a line and Bullet puts its contact points at the rims,
    # not symmetrically on the two wheels, so the effective track width is off by up
    # to a wheel width (a 0.9 m straight run then drifts 5 mm and 0.4 deg). A sphere
    # touches at one point under the wheel's mid-plane: the nominal contact geometry.
    sphere = _sphere_geometry(radius)
    return (
        f'  <link name="{name}">\n'
        + _inertial(m, i_diam, i_axle, i_diam)
        + f'    <visual>{cyl}<material name="black"/></visual>\n'
        + f"    <collision>{sphere}</collision>\n"
        + "  </link>\n"
    )


def _sphere_link(name: str, mass: float, radius: float) -> str:
    i = 0.4 * mass * radius**2
    geometry = _sphere_geometry(radius)
    return (
        f'  <link name="{name}">\n'
        + _inertial(mass, i, i, i)
        + f'    <visual>{geometry}<material name="black"/></visual>\n'
        + f"    <collision>{geometry}</collision>\n"
        + "  </link>\n"
    )


def _joint(name: str, kind: str, parent: str, child: str, xyz: str) -> str:
    axis = '    <axis xyz="0 1 0"/>\n' if kind == "continuous" else ""
    return (
        f'  <joint name="{name}" type="{kind}">\n'
        f'    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
        f'    <origin xyz="{xyz}" rpy="0 0 0"/>\n' + axis + "  </joint>\n"
    )


def robot_urdf(
    robot: RobotConfig, *, wheel_diameter_ratio: float = 1.0, wheelbase_scale: float = 1.0
) -> str:
    """The URDF text of the robot.

    Parameters
    ----------
    robot : RobotConfig
        Nominal geometry: track width, wheel radius, base footprint and height (m).
    wheel_diameter_ratio : float
        E_d = D_right / D_left of the simulated robot (dimensionless).
    wheelbase_scale : float
        E_b = actual / nominal track width of the simulated robot (dimensionless).

    Returns
    -------
    str
        A URDF document. Load it with the base ``wheel_radius_m`` above the ground.
    """
    geo = actual_geometry(
        robot, wheel_diameter_ratio=wheel_diameter_ratio, wheelbase_scale=wheelbase_scale
    )
    r = robot.wheel_radius_m
    # Heights below are relative to the base frame, which rests r above the ground.
    base_bottom = BASE_CLEARANCE_M - r
    base_top = base_bottom + BASE_HEIGHT_M
    head_x, _, head_z = HEAD_SIZE_M
    head_top = robot.height_m - r
    head_bottom = head_top - head_z
    mast_len = head_bottom - base_top
    if mast_len <= 0:
        raise ValueError(f"height_m = {robot.height_m} is too low for the base and head")
    caster_x = robot.base_length_m / 2.0 - CASTER_INSET_M
    caster_z = CASTER_RADIUS_M + CASTER_GAP_M - r
    left_axle = _xyz(0.0, geo.track_width_m / 2.0, 0.0)
    right_axle = _xyz(0.0, -geo.track_width_m / 2.0, 0.0)
    front_caster = _xyz(caster_x, 0.0, caster_z)
    rear_caster = _xyz(-caster_x, 0.0, caster_z)

    base_size = (robot.base_length_m, robot.base_width_m, BASE_HEIGHT_M)
    ixx, iyy, izz = _box_inertia(BASE_MASS_KG, *base_size)
    base_geom = f'<geometry><box size="{_xyz(*base_size)}"/></geometry>'
    base_origin = f'<origin xyz="{_xyz(0, 0, (base_bottom + base_top) / 2)}" rpy="0 0 0"/>'
    base = (
        f'  <link name="{BASE_LINK}">\n'
        # The inertial frame stays at the link origin (see the module docstring).
        + _inertial(BASE_MASS_KG, ixx, iyy, izz)
        + f'    <visual>{base_origin}{base_geom}<material name="grey"/></visual>\n'
        + f"    <collision>{base_origin}{base_geom}</collision>\n"
        + "  </link>\n"
    )
    parts = [
        '<?xml version="1.0"?>\n<robot name="telepresence_robot">\n',
        '  <material name="grey"><color rgba="0.6 0.6 0.62 1"/></material>\n',
        '  <material name="black"><color rgba="0.1 0.1 0.1 1"/></material>\n',
        base,
        _wheel_link(LEFT_WHEEL_LINK, geo.left_radius_m),
        _joint(LEFT_WHEEL_JOINT, "continuous", BASE_LINK, LEFT_WHEEL_LINK, left_axle),
        _wheel_link(RIGHT_WHEEL_LINK, geo.right_radius_m),
        _joint(RIGHT_WHEEL_JOINT, "continuous", BASE_LINK, RIGHT_WHEEL_LINK, right_axle),
        _sphere_link(FRONT_CASTER_LINK, CASTER_MASS_KG, CASTER_RADIUS_M),
        _joint("front_caster_joint", "fixed", BASE_LINK, FRONT_CASTER_LINK, front_caster),
        _sphere_link(REAR_CASTER_LINK, CASTER_MASS_KG, CASTER_RADIUS_M),
        _joint("rear_caster_joint", "fixed", BASE_LINK, REAR_CASTER_LINK, rear_caster),
        _box_link(
            "mast",
            MAST_MASS_KG,
            (MAST_SIDE_M, MAST_SIDE_M, mast_len),
            _xyz(0, 0, mast_len / 2),
            collide=True,
        ),
        _joint("mast_joint", "fixed", BASE_LINK, "mast", _xyz(MAST_X_M, 0, base_top)),
        _box_link("head", HEAD_MASS_KG, HEAD_SIZE_M, _xyz(0, 0, head_z / 2), collide=True),
        _joint("head_joint", "fixed", "mast", "head", _xyz(0, 0, mast_len)),
        _box_link(CAMERA_LINK, CAMERA_MASS_KG, (0.02, 0.04, 0.02), "0 0 0", collide=False),
        # The camera looks along its +x, out of the top front of the head.
        _joint(
            "camera_joint",
            "fixed",
            "head",
            CAMERA_LINK,
            _xyz(head_x / 2, 0, head_z - CAMERA_BELOW_HEAD_TOP_M),
        ),
        "</robot>\n",
    ]
    return "".join(parts)


__all__ = [
    "BASE_LINK",
    "CAMERA_LINK",
    "FRONT_CASTER_LINK",
    "LEFT_WHEEL_JOINT",
    "LEFT_WHEEL_LINK",
    "REAR_CASTER_LINK",
    "RIGHT_WHEEL_JOINT",
    "RIGHT_WHEEL_LINK",
    "WheelGeometry",
    "actual_geometry",
    "camera_offset_m",
    "camera_pose",
    "rest_pitch_rad",
    "robot_urdf",
]
