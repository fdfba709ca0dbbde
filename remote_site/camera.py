"""The robot's head camera: frames of the room rendered in a child process
(:mod:`tp_common.model.render`) that publishes them itself on
``<ns>/<robot>/remote/out/camera``.

The child has its own Zenoh session, so not even the 57 kB payload of a frame
passes through the control loop's process. It connects where the robot
connects and listens nowhere (:data:`tp_common.session.HELPER_ROLE`): the
robot's ``--listen`` endpoint is the robot's, and a second session there would
fail with "address already in use". Freshness: at most one frame is in
flight; a frame due while the previous one is still being rendered is skipped
and counted, never queued.
"""

from __future__ import annotations

import sys
from contextlib import ExitStack
from multiprocessing.connection import Connection

import numpy as np
import zenoh

from remote_site.ros2 import camera_publisher
from tp_common.config import RunConfig
from tp_common.model.render import FrameRequest, FrameSink, RenderReply, RenderWorker, serve
from tp_common.ros2 import messages
from tp_common.session import HELPER_ROLE, open_session
from tp_common.wire import REMOTE, CameraFrame, Keys, encode_camera


class CameraWorker(RenderWorker):
    """The robot's camera: a :class:`RenderWorker` whose child publishes the frames."""

    CHILD_MODULE = "remote_site.camera"


def publisher(cfg: RunConfig, stack: ExitStack) -> FrameSink:
    """The child's sink: a Zenoh session of the robot's that publishes each frame."""
    session = open_session(cfg.zenoh, HELPER_ROLE)
    stack.callback(session.close)
    w, h = cfg.remote.camera_width_px, cfg.remote.camera_height_px
    if cfg.remote.interface == "ros2":
        return _ros_publisher(session, cfg, w, h)
    pub = session.declare_publisher(
        Keys(cfg.zenoh.namespace, cfg.zenoh.robot_id).out(REMOTE, "camera")
    )

    def publish(reqs: list[FrameRequest], images: list[bytes]) -> None:
        for req, data in zip(reqs, images, strict=True):
            # seq is the step: increasing, and the same frame never goes out twice.
            pub.put(encode_camera(CameraFrame(req.step, req.stamp_ns, req.step, w, h, data)))

    return publish


def _ros_publisher(session: zenoh.Session, cfg: RunConfig, w: int, h: int) -> FrameSink:
    """The child's sink in ROS 2 mode: ``/camera/image_raw`` (sensor_msgs/Image, rgb8),
    stamped with the time the scene was taken."""
    pub = camera_publisher(session, cfg)
    frame_id = cfg.ros2.camera_frame

    def publish(reqs: list[FrameRequest], images: list[bytes]) -> None:
        for req, data in zip(reqs, images, strict=True):
            rgb = np.frombuffer(data, np.uint8).reshape(h, w, 3)
            pub.put(messages.encode(messages.image(req.stamp_ns, frame_id, rgb), messages.IMAGE))

    return publish


if __name__ == "__main__":
    serve(Connection(int(sys.argv[1])), publisher)


__all__ = ["CameraWorker", "FrameRequest", "RenderReply"]
