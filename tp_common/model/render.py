"""What the robot's head camera sees: RGB frames of the room from pybullet's
TinyRenderer, rendered in a child process.

One renderer for the robot's camera (``remote_site.camera``, which publishes
its frames) and the operator's predicted view (``operator_site.views``, which
gets them back).

Rendering a 160 x 120 frame of the room takes a few milliseconds and pybullet
holds Python's GIL throughout (measured: a render thread stalls the control
loop's thread for the whole render), so neither rendering in a 500 Hz loop nor
in a thread keeps its timing. The frames are rendered in a child process instead
(:class:`RenderWorker`) with its own pybullet client and its own copy of the
room, built from the same configuration: the loop sends it the camera's pose and
the simulation time (people are a function of time), the child renders, and the
loop learns a few steps later, without waiting, that the renderer is free again.

Freshness: at most one request is in flight. When a frame is due while the
previous one is still being rendered, the new one is skipped and counted, never
queued: a late camera shows the newest scene it can, not a backlog.

The robot's own body is not drawn: from the head camera it is out of view.
"""

from __future__ import annotations

import logging
import os
import select
import signal
import socket
import subprocess
import sys
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from multiprocessing.connection import Connection

import numpy as np
import pybullet as p
import pybullet_data

from tp_common.children import die_with_parent
from tp_common.config import RemoteConfig, RunConfig
from tp_common.cpu import unpin_child
from tp_common.model.room import World

log = logging.getLogger(__name__)

#: What the child does with finished frames instead of sending them back: called
#: with the requests and their images; made once in the child from the run.
FrameSink = Callable[[list["FrameRequest"], list[bytes]], None]

#: Near and far clipping planes (m): the camera's own housing ends 1 cm ahead of it,
#: and the room is a few metres across.
NEAR_M = 0.05
FAR_M = 30.0
#: Nice value of the renderer process where SCHED_IDLE is not available.
RENDERER_NICE = 10
#: Direction of the light (world frame): from above, slanting towards +x and +y.
LIGHT_DIRECTION = (1.0, 0.5, 3.0)


@dataclass(frozen=True)
class FrameRequest:
    """What the camera sees at one simulation step.

    Attributes
    ----------
    step : int
        Simulation step.
    stamp_ns : int
        ``time.time_ns()`` when the scene was taken.
    time_s : float
        Simulation time (s): where the people are.
    position_m : tuple of float
        Camera position in the world (m).
    orientation : tuple of float
        Camera orientation quaternion ``(x, y, z, w)``; it looks along its +x, z up.
    """

    step: int
    stamp_ns: int
    time_s: float
    position_m: tuple[float, float, float]
    orientation: tuple[float, float, float, float]


class Renderer:
    """Renders the camera's view of the configured room in its own pybullet client.

    Parameters
    ----------
    remote : RemoteConfig
        The camera's size (pixels) and vertical field of view (deg), and the room.
    """

    def __init__(self, remote: RemoteConfig) -> None:
        self.width = remote.camera_width_px
        self.height = remote.camera_height_px
        self._cid: int = p.connect(p.DIRECT)
        if self._cid < 0:
            raise RuntimeError("pybullet could not open a DIRECT client for the camera")
        self._connected = True
        cid = self._cid
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        p.loadURDF("plane.urdf", useFixedBase=True, physicsClientId=cid)
        self._world = World(remote.room, cid)
        self._projection = p.computeProjectionMatrixFOV(
            remote.camera_fov_deg, self.width / self.height, NEAR_M, FAR_M, physicsClientId=cid
        )

    def render(self, req: FrameRequest) -> bytes:
        """The frame ``req`` asks for: ``height`` rows of ``width`` RGB pixels, top row first."""
        cid = self._cid
        self._world.place_people(req.time_s)
        m = p.getMatrixFromQuaternion(req.orientation)
        # Columns of the rotation matrix: the camera's x (optical axis) and z (up).
        forward = (m[0], m[3], m[6])
        up = (m[2], m[5], m[8])
        eye = req.position_m
        target = (eye[0] + forward[0], eye[1] + forward[1], eye[2] + forward[2])
        view = p.computeViewMatrix(eye, target, up, physicsClientId=cid)
        _, _, rgba, _, _ = p.getCameraImage(
            self.width,
            self.height,
            view,
            self._projection,
            lightDirection=LIGHT_DIRECTION,
            shadow=0,
            renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=cid,
        )
        pixels = np.asarray(rgba, dtype=np.uint8).reshape(self.height, self.width, 4)
        return pixels[:, :, :3].tobytes()

    def close(self) -> None:
        """Disconnect the renderer's client; calling it again does nothing."""
        if self._connected:
            self._connected = False
            p.disconnect(physicsClientId=self._cid)


def serve(
    conn: Connection, make_sink: Callable[[RunConfig, ExitStack], FrameSink] | None = None
) -> None:
    """The child process: render each request received on ``conn``.

    The first message is the :class:`RunConfig`. Then come requests, each a
    :class:`FrameRequest` or a list of them rendered together, answered with
    ``("frame", step, images)`` once done, and ``None`` to stop. With
    ``make_sink`` the frames go to the sink it makes (its resources closed by
    the stack) and ``images`` is empty.
    """
    # A Ctrl-C in a terminal reaches the whole process group; the parent decides
    # when the renderer stops.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # Not held to the CPU a pinned parent keeps to: at the lowest priority it
    # takes whichever CPU is free.
    unpin_child()
    # When the two compete for a core, the control loop comes first: SCHED_IDLE
    # runs the renderer only on a core nothing else wants, and any waking thread
    # preempts it at once (a nice value alone left 5 ms stalls of the loop). The
    # threads a sink starts (Zenoh's) inherit it.
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):  # not Linux
        os.nice(RENDERER_NICE)
    try:
        cfg = conn.recv()
    except EOFError:
        return
    with ExitStack() as stack:
        renderer = Renderer(cfg.remote)
        stack.callback(renderer.close)
        sink = make_sink(cfg, stack) if make_sink is not None else None
        conn.send(("ready",))
        while True:
            try:
                msg = conn.recv()
            except EOFError:  # the parent is gone
                return
            if msg is None:
                return
            reqs: list[FrameRequest] = msg if isinstance(msg, list) else [msg]
            images = [renderer.render(req) for req in reqs]
            if sink is not None:
                sink(reqs, images)
                images = []
            conn.send(("frame", reqs[0].step, images))


@dataclass(frozen=True)
class RenderReply:
    """A finished request: the ``step`` of its (first) frame and, when the
    worker sends frames back, the RGB bytes of each frame asked for."""

    step: int
    images: list[bytes]


class RenderWorker:
    """Renders frames in a child process; never blocks the caller.

    By default the frames come back in :meth:`poll`'s reply. A subclass may name
    another child module, whose ``__main__`` calls :func:`serve` with a sink
    (the robot's camera publishes its frames from the child, so not even the
    57 kB payload of a frame passes through the control loop's process).

    Parameters
    ----------
    cfg : RunConfig
        The run: camera settings and the room (the child builds its own copy of
        it), and whatever the child's sink needs.

    Make it in a thread that lives as long as the worker (the main thread):
    the child ends when the thread that started it ends.

    Attributes
    ----------
    frames, skipped : int
        Requests finished, and requests skipped because the previous one was unfinished.
    """

    #: How long :meth:`close` waits for the child to end before killing it (s).
    STOP_TIMEOUT_S = 5.0
    #: The module the child runs (``python -m CHILD_MODULE FD``).
    CHILD_MODULE = "tp_common.model.render"

    def __init__(self, cfg: RunConfig) -> None:
        # A fresh interpreter, not a fork: nothing is inherited from a parent that
        # has pybullet clients and Zenoh's threads, and unlike multiprocessing's
        # "spawn" it does not re-import the parent's main module. The two talk
        # over a private socket pair. It gets SIGTERM when this thread ends
        # (tp_common/children.py): a parent killed outright leaves no renderer.
        mine, theirs = socket.socketpair()
        self._proc = subprocess.Popen(
            [sys.executable, "-m", self.CHILD_MODULE, str(theirs.fileno())],
            pass_fds=(theirs.fileno(),),
            stdin=subprocess.DEVNULL,
            preexec_fn=die_with_parent(),
        )
        theirs.close()
        self._conn = Connection(mine.detach())
        self._conn.send(cfg)
        # One poll object for the whole run: Connection.poll builds a selector at
        # every call, which costs more than the rest of a step's camera work.
        self._poller = select.poll()
        self._poller.register(self._conn.fileno(), select.POLLIN)
        self._busy = True  # until the child says it is ready
        self._started = False
        self._alive = True
        self.frames = 0
        self.skipped = 0

    @property
    def ready(self) -> bool:
        """Whether the renderer is up and idle."""
        return self._alive and not self._busy

    def _gone(self) -> None:
        self._alive = False
        log.warning("the renderer process ended; no more frames")

    def poll(self, wait_s: float = 0.0) -> RenderReply | None:
        """The request finished since the last call, if any within ``wait_s`` (s)."""
        if not (self._alive and self._busy and self._poller.poll(wait_s * 1e3)):
            return None
        try:
            msg = self._conn.recv()
        except (EOFError, OSError):
            self._gone()
            return None
        self._busy = False
        if msg[0] == "ready":
            self._started = True
            return None
        self.frames += 1
        return RenderReply(int(msg[1]), list(msg[2]))

    def request(self, req: FrameRequest | list[FrameRequest]) -> bool:
        """Ask for a frame (or several, rendered together); skip it (and count it)
        if the renderer is busy or not up yet."""
        if not self.ready:
            self.skipped += 1
            return False
        try:
            self._conn.send(req)
        except OSError:
            self._gone()
            return False
        self._busy = True
        return True

    def wait_started(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` (s) for the renderer to be up; whether it is."""
        if not self._started:
            self.poll(timeout_s)
        return self._started and self._alive

    def close(self) -> None:
        """Stop the child process; calling it again does nothing."""
        if self._conn.closed:
            return
        try:
            self._conn.send(None)
        except OSError:
            pass
        try:
            self._proc.wait(self.STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._conn.close()


if __name__ == "__main__":
    serve(Connection(int(sys.argv[1])))


__all__ = ["FrameRequest", "FrameSink", "RenderReply", "RenderWorker", "Renderer", "serve"]
