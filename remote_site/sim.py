"""The pybullet simulation of the robot at the remote site.

Each :class:`RobotSim` owns its own pybullet ``DIRECT`` client and passes its id to
every call, so several simulations can live in one process without sharing a world.
The robot is driven like a real differential-drive base: a body command
``(v, w)`` is turned into wheel speeds with the *nominal* kinematics of the
configuration, the wheels respond as the plant says (their speed loops' lag and
saturation, a disturbance: :class:`~tp_common.model.plant.WheelDrive`), and the
simulated robot, whose wheels and track differ from nominal, does whatever
physics makes of those wheel speeds.

Given a room (:class:`~tp_common.model.room.World`), the simulation also moves its
people with simulation time and reports what the robot touches.
"""

from __future__ import annotations

import math
import os
import tempfile

import numpy as np
import pybullet as p
import pybullet_data

from tp_common.config import PlantConfig, RobotConfig, RoomConfig
from tp_common.model.plant import INSTANT, WheelDrive
from tp_common.model.robot import (
    CAMERA_LINK,
    FRONT_CASTER_LINK,
    LEFT_WHEEL_JOINT,
    REAR_CASTER_LINK,
    RIGHT_WHEEL_JOINT,
    rest_pitch_rad,
    robot_urdf,
)
from tp_common.model.room import World

#: Torque limit of each wheel motor (N m). It lets the 16 kg robot accelerate at
#: about 4.7 m/s², well above the driver's limits, so the motors track any rate-limited
#: command exactly and a step command within about a centimetre. It is also about what
#: the floor can take: with more (8 N m measured) a step command spins the wheels up
#: at once and they slip while the base still accelerates at about 4.8 m/s².
WHEEL_MAX_TORQUE_NM = 4.0
WHEEL_FRICTION = 1.0
#: Time the robot is left to settle onto its wheels after a reset (s).
SETTLE_S = 0.3
#: People are moved this often (s): at walking speed (0.5 m/s) they jump 5 mm, and
#: it spares the 500 Hz loop most of their cost.
PEOPLE_PERIOD_S = 0.01


class RobotSim:
    """A differential-drive robot on a flat floor, in its own pybullet world.

    Parameters
    ----------
    robot : RobotConfig
        Nominal geometry (m) used both to build the model and to convert commands.
    dt_s : float
        Physics time step (s); one :meth:`step` advances the world by this much.
    wheel_diameter_ratio : float
        E_d = D_right / D_left of the simulated robot (dimensionless, 1 = nominal).
    wheelbase_scale : float
        E_b = actual / nominal track width of the simulated robot (1 = nominal).
    room : RoomConfig, optional
        Walls, boxes and people around the robot; ``None``: an empty floor.
    plant : PlantConfig, optional
        How the wheels respond, the tyres' scale error and the disturbance;
        ``None``: wheels that do at once what they are asked, nominal tyres.
    rng : numpy.random.Generator, optional
        The plant's disturbance's generator (needed when it has a disturbance).
    """

    def __init__(
        self,
        robot: RobotConfig,
        dt_s: float,
        *,
        wheel_diameter_ratio: float = 1.0,
        wheelbase_scale: float = 1.0,
        room: RoomConfig | None = None,
        plant: PlantConfig | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        if not (dt_s > 0 and math.isfinite(dt_s)):
            raise ValueError(f"dt_s must be finite and > 0, got {dt_s}")
        plant = INSTANT if plant is None else plant
        # The command gate has already applied the driver's limits.
        self._drive = WheelDrive(
            robot, plant, dt_s, rng if rng is not None else np.random.default_rng(0), limit=False
        )
        urdf = robot_urdf(
            robot, wheel_diameter_ratio=wheel_diameter_ratio, wheelbase_scale=wheelbase_scale
        )
        # Smaller tyres in the URDF would leave the robot on its casters; the
        # model's wheels keep the nominal mean radius, and a wheel turns faster by
        # the scale instead: the ground moves as under the smaller tyre, and the
        # encoder reads the motor's speed (wheel_speeds), as on the real robot.
        self._radius_scale = plant.wheel_radius_scale
        self._robot = robot
        self._dt_s = dt_s
        self._rest_z_m = robot.wheel_radius_m
        self._rest_pitch_rad = rest_pitch_rad(robot)
        self._steps = 0
        self._world: World | None = None
        self._people_every = max(1, round(PEOPLE_PERIOD_S / dt_s))
        self._cid: int = p.connect(p.DIRECT)
        if self._cid < 0:
            raise RuntimeError("pybullet could not open a DIRECT physics client")
        self._connected = True
        try:
            self._body = self._build_world(urdf)
            if room is not None:
                self._world = World(room, self._cid)
        except BaseException:
            self.close()
            raise
        # Built once so step() does not allocate them again.
        self._wheels = [self._joints[LEFT_WHEEL_JOINT], self._joints[RIGHT_WHEEL_JOINT]]
        self._forces = [WHEEL_MAX_TORQUE_NM, WHEEL_MAX_TORQUE_NM]
        self._targets = [0.0, 0.0]
        self.reset()

    def _build_world(self, urdf: str) -> int:
        cid = self._cid
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0.0, 0.0, -9.81, physicsClientId=cid)
        p.setTimeStep(self._dt_s, physicsClientId=cid)
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        self._floor: int = p.loadURDF("plane.urdf", useFixedBase=True, physicsClientId=cid)
        fd, path = tempfile.mkstemp(prefix="tp_robot_", suffix=".urdf")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(urdf)
            # The inertia tensors in the URDF are meant, not pybullet's guesses.
            body = p.loadURDF(
                path,
                basePosition=(0.0, 0.0, self._rest_z_m),
                flags=p.URDF_USE_INERTIA_FROM_FILE,
                physicsClientId=cid,
            )
        finally:
            os.unlink(path)
        self._joints: dict[str, int] = {}
        links: dict[str, int] = {}
        for j in range(p.getNumJoints(body, physicsClientId=cid)):
            info = p.getJointInfo(body, j, physicsClientId=cid)
            self._joints[info[1].decode()] = j
            links[info[12].decode()] = j
        self._camera_link = links[CAMERA_LINK]
        # pybullet's default base damping would act as a drag the real robot lacks.
        # Sleeping is off: a robot left at rest for 2 s would otherwise be put to
        # sleep and its wheel motors would then spin without moving it.
        p.changeDynamics(
            body,
            -1,
            linearDamping=0.0,
            angularDamping=0.0,
            activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING,
            physicsClientId=cid,
        )
        for name in (LEFT_WHEEL_JOINT, RIGHT_WHEEL_JOINT):
            p.changeDynamics(
                body,
                self._joints[name],
                lateralFriction=WHEEL_FRICTION,
                rollingFriction=0.0,
                spinningFriction=0.0,
                physicsClientId=cid,
            )
        # The casters swivel freely on the real robot; frictionless spheres carry
        # load without resisting motion in any direction.
        for name in (FRONT_CASTER_LINK, REAR_CASTER_LINK):
            p.changeDynamics(
                body,
                links[name],
                lateralFriction=0.0,
                rollingFriction=0.0,
                spinningFriction=0.0,
                physicsClientId=cid,
            )
        return body

    @property
    def client_id(self) -> int:
        """The pybullet physics client id of this simulation's world."""
        return self._cid

    @property
    def body_id(self) -> int:
        """The pybullet body id of the robot."""
        return self._body

    @property
    def dt_s(self) -> float:
        """Physics time step (s)."""
        return self._dt_s

    @property
    def time_s(self) -> float:
        """Simulation time since the world was built (s), settling included."""
        return self._steps * self._dt_s

    @property
    def world(self) -> World | None:
        """The room around the robot, if one was given."""
        return self._world

    def step(self, linear_mps: float, angular_radps: float) -> None:
        """Drive the wheels for one time step and advance the world by ``dt_s``.

        Parameters
        ----------
        linear_mps : float
            Forward speed command (m/s), already limited by the caller.
        angular_radps : float
            Yaw rate command (rad/s, counter-clockwise positive), already limited.
        """
        self._drive_wheels(*self._drive.step(linear_mps, angular_radps))

    def _drive_wheels(self, left_radps: float, right_radps: float) -> None:
        """Turn the wheels at these speeds (rad/s) for one step and advance the world."""
        targets = self._targets
        targets[0] = left_radps * self._radius_scale
        targets[1] = right_radps * self._radius_scale
        p.setJointMotorControlArray(
            self._body,
            self._wheels,
            p.VELOCITY_CONTROL,
            targetVelocities=targets,
            forces=self._forces,
            physicsClientId=self._cid,
        )
        p.stepSimulation(physicsClientId=self._cid)
        self._steps += 1
        if self._world is not None and self._steps % self._people_every == 0:
            # People move with simulation time, after the step: what the sensors
            # see and touch next is where they are now.
            self._world.place_people(self._steps * self._dt_s)

    def pose(self) -> tuple[float, float, float]:
        """The true planar pose of the base.

        Returns
        -------
        tuple of float
            ``(x, y, yaw)``: position of the axle midpoint in the world (m) and heading
            (rad, in (-pi, pi]).
        """
        (x, y, _), (qx, qy, qz, qw) = p.getBasePositionAndOrientation(
            self._body, physicsClientId=self._cid
        )
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        if yaw <= -math.pi:
            yaw = math.pi
        return x, y, yaw

    def wheel_speeds(self) -> tuple[float, float]:
        """Measured wheel speeds ``(left, right)`` (rad/s), as the encoders read them."""
        left, right = p.getJointStates(self._body, self._wheels, physicsClientId=self._cid)
        s = self._radius_scale
        return left[1] / s, right[1] / s

    def camera_pose(self) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """World pose of the head camera's frame (x forward along the optical axis, z up).

        Returns
        -------
        tuple
            Position (m) and orientation quaternion ``(x, y, z, w)``.
        """
        state = p.getLinkState(
            self._body, self._camera_link, computeForwardKinematics=True, physicsClientId=self._cid
        )
        # Items 4 and 5 are the link frame itself, 0 and 1 its centre of mass.
        return state[4], state[5]

    def touching(self) -> set[str]:
        """Names of what the robot touches now, the floor excepted.

        Bodies that are not part of the room are named ``"body <id>"``.
        """
        names = self._world.obstacles if self._world is not None else {}
        out: set[str] = set()
        for c in p.getContactPoints(bodyA=self._body, physicsClientId=self._cid):
            other = c[2] if c[1] == self._body else c[1]
            # Bullet keeps manifold points a little before they touch: only
            # penetration (distance <= 0) is contact.
            if other in (self._floor, self._body) or c[8] > 0.0:
                continue
            out.add(names.get(other, f"body {other}"))
        return out

    def reset(self, x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> None:
        """Put the robot at rest at ``(x, y, yaw)`` (m, m, rad).

        The robot is dropped at its nominal resting tilt, left to settle onto its
        wheels and rear caster with the wheels held, and then moved, settled as it
        is, to exactly the requested planar pose with every velocity zeroed.
        """
        cid = self._cid
        body = self._body
        half = 0.5 * yaw
        cy, sy = math.cos(half), math.sin(half)
        hp = 0.5 * self._rest_pitch_rad
        cp, sp = math.cos(hp), math.sin(hp)
        # q = q_yaw * q_pitch, as (x, y, z, w).
        p.resetBasePositionAndOrientation(
            body, (x, y, self._rest_z_m), (-sy * sp, cy * sp, sy * cp, cy * cp), physicsClientId=cid
        )
        self._zero_velocities()
        self._drive.stop()
        for _ in range(max(1, round(SETTLE_S / self._dt_s))):
            self._drive_wheels(0.0, 0.0)  # held still: no disturbance while it settles
        # Settling moves the base a fraction of a millimetre; undo that by a planar
        # move that keeps the settled height, tilt and contacts.
        (_, _, z), q = p.getBasePositionAndOrientation(body, physicsClientId=cid)
        _, _, settled_yaw = self.pose()
        dh = 0.5 * (yaw - settled_yaw)
        rz, rw = math.sin(dh), math.cos(dh)
        qx, qy, qz, qw = q
        # Rotate about the world z axis: q' = q_z(yaw - settled_yaw) * q.
        q_new = (rw * qx - rz * qy, rw * qy + rz * qx, rw * qz + rz * qw, rw * qw - rz * qz)
        p.resetBasePositionAndOrientation(body, (x, y, z), q_new, physicsClientId=cid)
        self._zero_velocities()

    def _zero_velocities(self) -> None:
        p.resetBaseVelocity(self._body, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), physicsClientId=self._cid)
        for j in self._wheels:
            p.resetJointState(self._body, j, 0.0, 0.0, physicsClientId=self._cid)

    def close(self) -> None:
        """Disconnect this simulation's pybullet client; calling it again does nothing."""
        if self._connected:
            self._connected = False
            p.disconnect(physicsClientId=self._cid)

    def __enter__(self) -> RobotSim:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


__all__ = ["RobotSim"]
