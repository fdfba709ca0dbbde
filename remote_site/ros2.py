"""The robot as the ROS 2 node ``tp_remote`` (``[remote] interface = "ros2"``, docs/ros2.md).

An adapter at the node's edge: the loop (:class:`~remote_site.loop.RemoteLoop`) and the gate
(:class:`~remote_site.safety.CommandGate`) are the native mode's, unchanged. What the loop
returns goes out as ROS 2 messages, and what ``/cmd_vel`` brings in is offered to the gate as
a native command. Topics (under ``[ros2] namespace``, in domain ``[ros2] domain_id``):

=====================  ==============================  ======================================
topic                  type                            what
=====================  ==============================  ======================================
``/cmd_vel``           Twist (or TwistStamped)         subscribed: the velocity command
``/pose``              PoseStamped                     the measured pose, every step, stamped
                                                       with the time it was true
``/odom``              nav_msgs/Odometry               wheel odometry at ``odom_rate_hz``
``/ground_truth/pose`` PoseStamped                     the truth at ``truth_rate_hz`` (the
                                                       newest pose of each native batch)
``/camera/image_raw``  sensor_msgs/Image (rgb8)        published by the camera's own process
=====================  ==============================  ======================================

Decisions made here:

* A command's ``seq`` and ``sender`` are its attachment's sequence number and gid, so the
  gate orders commands per ROS publisher as it orders native ones per sender; its stamp is
  the attachment's source timestamp (a TwistStamped's header stamp when it is set), which the
  gate's freshness check reads as it reads a native stamp.
* A message that is no Twist (bad CDR, non-finite or absurd values are the gate's) is dropped
  and counted under its topic's name, with a warning at most once a second.
* Collisions and the loop's statistics have no standard ROS 2 message: they stay on their
  native keys, and so does the e-stop (``remote/in/estop``), which a ROS 2 graph has no
  standard topic for.
"""

from __future__ import annotations

import math
import time

import zenoh

from remote_site.loop import Outbox
from remote_site.safety import CommandGate
from tp_common.config import RunConfig
from tp_common.ros2 import messages, rmw
from tp_common.ros2.node import RosNode, RosPublisher, RosSample, data_key
from tp_common.ros2.rmw import SENSOR_QOS
from tp_common.wire import BadMessages, CmdVel

#: The node's name.
NODE_NAME = "tp_remote"
#: Topic names (relative to ``[ros2] namespace``).
CMD_VEL, POSE, ODOM, TRUTH, CAMERA = (
    "cmd_vel",
    "pose",
    "odom",
    "ground_truth/pose",
    "camera/image_raw",
)


class RosRobot:
    """The robot's ROS 2 node: its publishers, its ``/cmd_vel`` subscription, and the
    poses and odometry of what a loop tick returns (what
    :class:`remote_site.node.Sender` sends).

    Parameters
    ----------
    session : the robot's Zenoh session.
    cfg : the run; ``[ros2]`` names the domain, namespace and command type.
    gate : where commands go.
    bad : counts what is dropped.
    """

    def __init__(
        self, session: zenoh.Session, cfg: RunConfig, gate: CommandGate, bad: BadMessages
    ) -> None:
        ros = cfg.ros2
        self.node = RosNode(session, ros, NODE_NAME, ros.domain_id)
        self._world, self._odom_frame = ros.world_frame, ros.odom_frame
        self._base = ros.base_frame
        self._r = cfg.robot.wheel_radius_m
        self._track = cfg.robot.track_width_m
        self._cmd_type = ros.cmd_vel_type
        self._gate, self._bad = gate, bad
        self._pose = self.node.publisher(POSE, messages.POSE_STAMPED)
        self._odom = self.node.publisher(ODOM, messages.ODOMETRY)
        self._truth = self.node.publisher(TRUTH, messages.POSE_STAMPED)
        if cfg.remote.camera_rate_hz > 0:
            # The camera's process publishes the frames; the endpoint is the node's.
            self.node.advertise(CAMERA, messages.IMAGE, SENSOR_QOS)
        self.node.subscription(CMD_VEL, self._cmd_type, self._on_cmd_vel, bad)

    def _on_cmd_vel(self, s: RosSample) -> None:
        try:
            msg = messages.decode(s.payload, self._cmd_type)
            v, w = messages.twist_from_msg(msg, self._cmd_type)
            stamp_ns = s.attachment.source_timestamp_ns
            if self._cmd_type == messages.TWIST_STAMPED:
                header_ns = messages.stamp_ns(msg.header.stamp)  # type: ignore[attr-defined]
                stamp_ns = header_ns or stamp_ns
        except ValueError as exc:
            self._bad.drop(CMD_VEL, str(exc).split(":")[0])
            return
        if not (math.isfinite(v) and math.isfinite(w)):
            self._bad.drop(CMD_VEL, "non-finite")
            return
        if s.attachment.seq < 0 or stamp_ns < 0:
            self._bad.drop(CMD_VEL, "negative seq or stamp in the attachment")
            return
        cmd = CmdVel(s.attachment.seq, stamp_ns, v, w, "ros2:" + s.attachment.gid.hex())
        self._gate.offer(cmd, time.monotonic(), time.time_ns())

    def send_poses(self, out: Outbox) -> None:
        """Publish a step's pose, and the truth when a batch is due."""
        if out.truth_batch:
            t = out.truth_batch[-1]
            msg = messages.pose_stamped(t.stamp_ns, self._world, t.x, t.y, t.yaw)
            self._truth.put(messages.encode(msg, messages.POSE_STAMPED))
        p = out.pose
        msg = messages.pose_stamped(p.stamp_ns, self._world, p.x, p.y, p.yaw)
        self._pose.put(messages.encode(msg, messages.POSE_STAMPED))

    def send_odom(self, out: Outbox) -> None:
        """Publish a step's odometry, when due: the pose and the body's speeds (v, w) the
        encoders give through the nominal kinematics."""
        if (o := out.odom) is None:
            return
        v = 0.5 * self._r * (o.wheel_left + o.wheel_right)
        w = self._r * (o.wheel_right - o.wheel_left) / self._track
        odom = messages.odometry(o.stamp_ns, self._odom_frame, self._base, o.x, o.y, o.yaw, v, w)
        self._odom.put(messages.encode(odom, messages.ODOMETRY))

    def close(self) -> None:
        """Leave the graph."""
        self.node.close()


def camera_publisher(session: zenoh.Session, cfg: RunConfig) -> RosPublisher:
    """The camera process's publisher of ``/camera/image_raw`` (the robot's node declares the
    endpoint's token; this process only sends the frames, with their own gid)."""
    topic = rmw.fully_qualified(cfg.ros2.namespace, CAMERA)
    key = data_key(cfg.ros2.domain_id, topic, messages.IMAGE, cfg.ros2)
    gid = rmw.gid_for(f"{key}/{session.info.zid()}")
    return RosPublisher(session, key, gid, legacy=cfg.ros2.legacy_attachment)


__all__ = [
    "CAMERA",
    "CMD_VEL",
    "NODE_NAME",
    "ODOM",
    "POSE",
    "TRUTH",
    "RosRobot",
    "camera_publisher",
]
