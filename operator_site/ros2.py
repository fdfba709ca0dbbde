"""The operator station as the ROS 2 node ``tp_operator`` (``[operator] interface = "ros2"``).

An adapter at the node's edge, in domain ``[ros2] operator_domain_id`` (the channel's far side,
or the robot's own domain when nothing is in between): it publishes ``/cmd_vel`` and turns the
robot's ROS 2 messages into the native ones the loop already fuses (:class:`~tp_common.wire.Pose`,
:class:`~tp_common.wire.CameraFrame`), so the loop, the estimators and the display are the
native mode's. Decisions made here:

* The pose fused is ``[ros2] pose_topic`` of ``pose_type``: PoseStamped (motion capture, as
  ``tp_remote`` publishes), PoseWithCovarianceStamped (AMCL) or Odometry. ``header.stamp`` is
  the measurement time; its lag is the operator's clock minus it, so the hosts' clocks must be
  synchronised (docs/ros2.md). A message without a stamp (0) cannot be fused and is dropped.
* A message's covariance, when it is filled, is kept on the pose (the native ``cov``); the
  estimators weigh every pose with ``[estimator] r_xy_m2`` and ``r_yaw_rad2`` as in the native
  mode, so set those to the pose source's noise (AMCL's is far above motion capture's).
* A pose's ``seq`` and ``sender`` are its attachment's sequence number and gid: the loop counts
  losses and tells a restarted robot (a new gid) by them as it does by the native fields.
* ROS 2 poses echo no ``cmd_seq``: the round-trip compensation then uses the configured uplink
  delay (``[channel.uplink.delay]``'s median) or, with ``[ros2] uplink_delay = "downlink"``,
  the measured downlink delay's (:meth:`~operator_site.roundtrip.CommandTimeline.assume`).
* The ground truth (``[ros2] truth_topic``, for scoring only) is read in the robot's domain,
  undelayed, as the native truth never passes through the channel.
* The robot is present while a subscription of ``/cmd_vel`` of the right type is in the graph
  (its liveliness token): the robot's own, or mirrored by the channel.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import numpy as np
import zenoh

from tp_common.config import RunConfig
from tp_common.ros2 import messages, rmw
from tp_common.ros2.node import RosNode, RosSample, data_key, type_hash
from tp_common.wire import BadMessages, CameraFrame, CmdVel, Pose

if TYPE_CHECKING:
    from operator_site.node import Inbox, RobotPresence

#: The node's name.
NODE_NAME = "tp_operator"
CMD_VEL, CAMERA = "cmd_vel", "camera/image_raw"
#: Largest camera image read (bytes): a real robot's 1080p rgb8 frame is 6.2 MB.
MAX_IMAGE_BYTES = 16 << 20


class RosOperator:
    """The operator's ROS 2 node: ``/cmd_vel`` out, the pose, truth and camera in.

    Parameters
    ----------
    session : the operator's Zenoh session.
    cfg : the run (``[ros2]``).
    inbox : where decoded poses, truth and frames go.
    presence : told when the robot's ``/cmd_vel`` subscription appears or goes.
    bad : counts what is dropped.
    """

    def __init__(
        self,
        session: zenoh.Session,
        cfg: RunConfig,
        inbox: Inbox,
        presence: RobotPresence,
        bad: BadMessages,
    ) -> None:
        ros = cfg.ros2
        self._cfg, self._inbox, self._bad = ros, inbox, bad
        self.node = RosNode(session, ros, NODE_NAME, ros.operator_domain_id)
        self._cmd_type = ros.cmd_vel_type
        self._cmd = self.node.publisher(
            CMD_VEL,
            self._cmd_type,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self._pose_type = ros.pose_type
        self.node.subscription(ros.pose_topic, ros.pose_type, self._on_pose, bad)
        #: The key the fused poses arrive on.
        self.pose_key = data_key(
            ros.operator_domain_id, self.node.topic(ros.pose_topic), ros.pose_type, ros
        )
        if ros.truth_topic:
            self.node.subscription(
                ros.truth_topic,
                messages.POSE_STAMPED,
                self._on_truth,
                bad,
                domain_id=ros.domain_id,
            )
        self.node.subscription(
            CAMERA, messages.IMAGE, self._on_image, bad, rmw.SENSOR_QOS, max_bytes=MAX_IMAGE_BYTES
        )
        topic = self.node.topic(CMD_VEL)
        robot_sub = (
            f"{rmw.ADMIN_SPACE}/{ros.operator_domain_id}/*/*/*/{rmw.SUBSCRIPTION}/*/*/*/"
            f"{rmw.mangle(topic)}/{messages.dds_type_name(self._cmd_type)}/"
            f"{type_hash(self._cmd_type, ros)}/*"
        )
        self._presence = session.liveliness().declare_subscriber(
            robot_sub, presence.on_token, history=True
        )

    def put_cmd(self, c: CmdVel) -> None:
        """Publish a command as the configured Twist type (a TwistStamped stamped when sent)."""
        if self._cmd_type == messages.TWIST_STAMPED:
            msg: object = messages.twist_stamped(
                c.stamp_ns, self._cfg.base_frame, c.linear, c.angular
            )
        else:
            msg = messages.twist(c.linear, c.angular)
        self._cmd.put(messages.encode(msg, self._cmd_type))

    def _pose(self, s: RosSample, msgtype: str, label: str) -> Pose | None:
        try:
            stamp_ns, x, y, yaw, cov = messages.pose_from_msg(
                messages.decode(s.payload, msgtype), msgtype
            )
        except ValueError as exc:
            self._bad.drop(label, str(exc).split(" (")[0].split(":")[0])
            return None
        if not all(math.isfinite(v) for v in (x, y, yaw)):
            self._bad.drop(label, "non-finite")
            return None
        if cov is not None and not np.all(np.isfinite(cov)):
            self._bad.drop(label, "non-finite covariance")
            return None
        if stamp_ns <= 0:
            self._bad.drop(label, "no header stamp")
            return None
        seq = s.attachment.seq
        sender = "ros2:" + s.attachment.gid.hex()
        c = tuple(float(v) for v in cov.reshape(9)) if cov is not None else None
        return Pose(seq, stamp_ns, seq, x, y, math.remainder(yaw, math.tau), -1, c, sender)

    def _on_pose(self, s: RosSample) -> None:
        arrived = time.time_ns()
        pose = self._pose(s, self._pose_type, self._cfg.pose_topic)
        if pose is not None:
            self._inbox.add_pose(pose, arrived)

    def _on_truth(self, s: RosSample) -> None:
        pose = self._pose(s, messages.POSE_STAMPED, self._cfg.truth_topic)
        if pose is not None:
            self._inbox.add_truth([pose])

    def _on_image(self, s: RosSample) -> None:
        try:
            msg = messages.decode(s.payload, messages.IMAGE)
            rgb = messages.image_from_msg(msg)
            stamp_ns = messages.stamp_ns(msg.header.stamp)  # type: ignore[attr-defined]
        except ValueError as exc:
            self._bad.drop(CAMERA, str(exc).split(" (")[0].split(":")[0])
            return
        h, w = rgb.shape[:2]
        seq = s.attachment.seq
        self._inbox.add_frame(CameraFrame(seq, stamp_ns, seq, w, h, rgb.tobytes()))

    def close(self) -> None:
        """Leave the graph."""
        self._presence.undeclare()
        self.node.close()


__all__ = ["NODE_NAME", "RosOperator"]
