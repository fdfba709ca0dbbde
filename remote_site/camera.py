"""The robot's head camera: frames of the room rendered in a child process
(:mod:`tp_common.model.render`) that publishes them itself on
``<ns>/<robot>/remote/out/camera``.

The child has its own Zenoh session, so not even the 57 kB payload of a frame
passes through the control loop's process. Freshness: at most one frame is in
flight; a frame due while the previous one is still being rendered is skipped
and counted, never queued.
"""

from __future__ import annotations

import sys
from contextlib import ExitStack
from multiprocessing.connection import Connection

from tp_common.config import RunConfig
from tp_common.model.render import FrameRequest, FrameSink, RenderReply, RenderWorker, serve
from tp_common.session import open_session
from tp_common.wire import REMOTE, CameraFrame, Keys, encode_camera


class CameraWorker(RenderWorker):
    """The robot's camera: a :class:`RenderWorker` whose child publishes the frames."""

    CHILD_MODULE = "remote_site.camera"


def publisher(cfg: RunConfig, stack: ExitStack) -> FrameSink:
    """The child's sink: a Zenoh session of the robot's that publishes each frame."""
    session = open_session(cfg.zenoh, "remote")
    stack.callback(session.close)
    pub = session.declare_publisher(
        Keys(cfg.zenoh.namespace, cfg.zenoh.robot_id).out(REMOTE, "camera")
    )
    w, h = cfg.remote.camera_width_px, cfg.remote.camera_height_px

    def publish(reqs: list[FrameRequest], images: list[bytes]) -> None:
        for req, data in zip(reqs, images, strict=True):
            # seq is the step: increasing, and the same frame never goes out twice.
            pub.put(encode_camera(CameraFrame(req.step, req.stamp_ns, req.step, w, h, data)))

    return publish


if __name__ == "__main__":
    serve(Connection(int(sys.argv[1])), publisher)


__all__ = ["CameraWorker", "FrameRequest", "RenderReply"]
