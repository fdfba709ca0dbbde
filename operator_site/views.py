"""The operator's views of the known room: the predicted view and the view error.

The operator keeps its own copy of the room the robot drives in (walls and
furniture from the same configuration; not the people, whom it cannot know) and
renders, with the robot's own renderer (:mod:`tp_common.model.render`, in a
child process, as the robot's camera), what the head camera would see from
a pose:

* the **predicted view**: from the AS-EKF pose now, at ``view_rate_hz``: the
  simulation-based predictive display of the paper (its Figs 5, 8 and 11);
* the **view error**, at ``view_error_rate_hz``: three views rendered at one
  instant from the true pose, the delayed pose (what the late camera shows) and
  the AS-EKF pose; the mean absolute pixel difference (0..255, over pixels and
  channels) of each against the true view measures what a pose error does to
  what the operator sees.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from tp_common.config import RunConfig
from tp_common.model.render import FrameRequest, RenderWorker
from tp_common.model.robot import camera_pose

log = logging.getLogger("tp-operator")


def view_error(a: bytes, b: bytes) -> float:
    """Mean absolute difference of two RGB images of one size (0..255)."""
    x = np.frombuffer(a, dtype=np.uint8).astype(np.int16)
    y = np.frombuffer(b, dtype=np.uint8).astype(np.int16)
    return float(np.mean(np.abs(x - y)))


class Views:
    """Renders the predicted view and measures the view error, never blocking.

    At most one request is in flight; :meth:`poll` returns the predicted view
    when one is done and records view errors.

    Parameters
    ----------
    cfg : the run (the room, the camera, the robot's geometry).
    """

    def __init__(self, cfg: RunConfig) -> None:
        room = dataclasses.replace(cfg.remote.room, people=())
        known = dataclasses.replace(cfg, remote=dataclasses.replace(cfg.remote, room=room))
        self._robot = cfg.robot
        self.width = cfg.remote.camera_width_px
        self.height = cfg.remote.camera_height_px
        self._worker = RenderWorker(known)
        self.errors_delayed: list[float] = []
        self.errors_asekf: list[float] = []

    def _request(self, step: int, pose: np.ndarray) -> FrameRequest:
        position, orientation = camera_pose(self._robot, *(float(v) for v in pose))
        return FrameRequest(step, 0, 0.0, position, orientation)

    def request(
        self,
        step: int,
        asekf: np.ndarray,
        truth: np.ndarray | None = None,
        delayed: np.ndarray | None = None,
    ) -> bool:
        """Ask for the view from ``asekf``; with ``truth`` and ``delayed`` also the
        two views of the view error, rendered together. Whether it was taken."""
        reqs = [self._request(step, asekf)]
        if truth is not None and delayed is not None:
            reqs += [self._request(step, truth), self._request(step, delayed)]
        return self._worker.request(reqs)

    def poll(self) -> bytes | None:
        """The predicted view (RGB bytes) finished since the last call, if any."""
        reply = self._worker.poll()
        if reply is None or not reply.images:
            return None
        if len(reply.images) == 3:
            predicted, true_view, delayed_view = reply.images
            self.errors_asekf.append(view_error(predicted, true_view))
            self.errors_delayed.append(view_error(delayed_view, true_view))
        return reply.images[0]

    def wait_started(self, timeout_s: float) -> bool:
        """Wait for the renderer to be up."""
        return self._worker.wait_started(timeout_s)

    def summary(self) -> dict[str, float | int]:
        """The view error figures for metrics.json."""
        d = np.asarray(self.errors_delayed)
        a = np.asarray(self.errors_asekf)
        n = len(d)
        return {
            "samples": n,
            "delayed_mean_px": float(d.mean()) if n else float("nan"),
            "asekf_mean_px": float(a.mean()) if n else float("nan"),
            "ratio_delayed_over_asekf": float(d.mean() / a.mean()) if n and a.mean() > 0 else
            float("nan"),
        }  # fmt: skip

    def close(self) -> None:
        """Stop the renderer."""
        self._worker.close()


__all__ = ["Views", "view_error"]
