"""The predictive display, logged to rerun: always to an ``.rrd`` file, and live
to a spawned viewer, a running one, or the web viewer.

Entities (REP 103 axes, metres, seconds of run time on the ``time`` timeline):

* ``world/room/walls``, ``world/room/furniture`` (static), ``world/people``
  (their scripted positions now);
* ``world/robots/<name>``: the robot drawn at each pose — ``measured`` (the
  delayed pose, what a naive display shows), ``asekf`` (the estimate of now),
  ``landing`` (where the command being sent now takes effect), ``ekf`` (the
  baseline), ``truth`` when present, and any other estimator run; their
  headings at ``world/headings``, their paths at ``world/paths/<name>``;
* ``world/covariance``: the AS-EKF's 3-sigma position ellipse;
* ``camera/delayed``: the robot's camera frame as it arrives (late);
  ``camera/predicted``: the view rendered now from the AS-EKF pose in the
  operator's copy of the known room (the paper's simulation-based display);
* ``errors/<name>``: position error against truth (mm);
  ``delays/uplink``, ``delays/downlink``, ``delays/feedback_age`` (ms);
  ``loss/downlink`` (%); ``nis/<name>``;
* ``status``: the link state (robot alive, feedback age, stale warning);
  ``events``: link and robot events as a log.

Live, ``--viewer web`` serves rerun's web viewer on loopback unless told
otherwise (:mod:`operator_site.web_viewer`: the gRPC server here, the page in a
child process). A viewer that cannot listen costs the run its viewer only: it
is warned about, and the ``.rrd`` is written as ever.

Logging must not steal the estimator's time: a ``rr.log`` costs about 0.1 to
0.4 ms. The display is logged at the display rate, the plots are buffered and
sent as columns, and each frame is split into small pieces of which the
control loop runs one per tick (:meth:`Display.pump`), so that no tick carries
more than one or two rerun calls.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from operator_site.shown import pose_styles
from operator_site.web_viewer import PageServer, WebViewer
from tp_common.config import ConfigError, RobotConfig, RoomConfig

log = logging.getLogger("tp-operator")

#: Colours and labels of the poses on the display (:func:`~operator_site.shown.pose_styles`).
COLORS: dict[str, tuple[int, int, int]] = {n: c for n, (_, c) in pose_styles().items()}
LABELS: dict[str, str] = {n: label for n, (label, _) in pose_styles().items()}
_SOLID = rr.components.FillMode.Solid
_WIRE = rr.components.FillMode.MajorWireframe
#: How often the buffered plots are sent (s of display time).
PLOT_PERIOD_S = 0.5
#: A path gets a new point when the pose has moved this far (m, L1).
PATH_STEP_M = 0.005
#: The heading arrows, the people and one of the paths are logged every this
#: many frames (the paths are trails: each is redrawn every few tenths of a
#: second; the robots themselves move every frame).
SLOW_EVERY = 3
#: Scale of the covariance ellipse (standard deviations).
ELLIPSE_SIGMA = 3.0
_ELLIPSE_T = np.linspace(0.0, 2.0 * math.pi, 49)

LEGEND = """\
**Top view** (metres; x right, y up). Each box is the robot at one pose:

- **green**: ground truth, where the robot really is
- **red**: the delayed measurement, what a naive display shows
- **orange**: the EKF baseline, fusing late poses as if current
- **blue, solid**: the AS-EKF, the robot *now* (ring: its 3-sigma ellipse)
- **cyan**: where the command being sent now will take effect

**Camera**: left, the robot's frame as it arrives (late); right, the view
from the AS-EKF pose now, rendered from the known room.
"""


def blueprint() -> rrb.Blueprint:
    """The default layout: top view and the two camera views on the left, the
    link status and plots on the right; the viewer follows the newest data."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(
                    name="Top view",
                    origin="world",
                    eye_controls=rrb.EyeControls3D(
                        position=(1.0, 0.75, 5.5),
                        look_target=(1.0, 0.75, 0.0),
                        eye_up=(0.0, 1.0, 0.0),
                    ),
                ),
                rrb.Horizontal(
                    rrb.Spatial2DView(name="Camera (delayed)", origin="camera/delayed"),
                    rrb.Spatial2DView(name="Predicted view (now)", origin="camera/predicted"),
                ),
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                rrb.TextDocumentView(name="Link status", origin="status"),
                rrb.TimeSeriesView(name="Position error (mm)", origin="errors"),
                rrb.TimeSeriesView(name="Delays (ms)", origin="delays"),
                rrb.Horizontal(
                    rrb.TimeSeriesView(name="Downlink loss (%)", origin="loss"),
                    rrb.TimeSeriesView(name="NIS", origin="nis"),
                ),
                rrb.Tabs(
                    rrb.TextDocumentView(name="Legend", origin="legend"),
                    rrb.TextLogView(name="Events", origin="events"),
                ),
                row_shares=[1, 3, 2, 2, 2],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="time", play_state="following", state="collapsed"),
        collapse_panels=True,
    )


class Display:
    """Logs the operator's view of the robot to rerun.

    Parameters
    ----------
    rrd_path : file the recording is saved to.
    robot : robot dimensions, to draw it.
    room : the known room, drawn in the top view.
    viewer : ``"none"``, ``"spawn"`` (start a native viewer), a
        :class:`~operator_site.web_viewer.WebViewer` (serve the web viewer where
        it says; its address is in :attr:`viewer_url`), ``"web"`` (the same on
        its default ports, 127.0.0.1) or a gRPC URL to connect to a running viewer.
    """

    def __init__(
        self,
        rrd_path: Path,
        robot: RobotConfig,
        room: RoomConfig,
        viewer: str | WebViewer = "none",
    ) -> None:
        self.rrd_path = rrd_path
        self.viewer_url = ""
        self._page: PageServer | None = None
        self._rec = rr.RecordingStream("telepresence_operator")
        web = WebViewer() if viewer == "web" else viewer if isinstance(viewer, WebViewer) else None
        if web is not None:
            try:  # checked before the run; a port taken since costs the viewer only
                web = web.checked()
            except ConfigError as exc:
                log.warning("web viewer: %s; the run goes on without it", exc.reason)
                web = None
        sinks: list[rr.FileSink | rr.GrpcSink | rr.GrpcServerSink] = [rr.FileSink(str(rrd_path))]
        if viewer == "spawn":
            rr.spawn(connect=False)
            sinks.append(rr.GrpcSink())
        elif web is not None:
            cors = None if web.loopback else [web.origin]
            sinks.append(rr.GrpcServerSink(web.host, web.grpc_port, cors_allow_origin=cors))
        elif isinstance(viewer, str) and viewer not in ("none", "web"):
            sinks.append(rr.GrpcSink(viewer))
        self._rec.set_sinks(*sinks, default_blueprint=blueprint())
        if web is not None:
            self._page = PageServer.start(web)
            if self._page is not None:
                self.viewer_url = web.url
        self._half = (robot.base_length_m / 2, robot.base_width_m / 2, 0.05)
        self._paths: dict[str, list[tuple[float, float]]] = {}
        self._series: dict[str, list[tuple[float, float]]] = {}
        self._pieces: deque[Callable[[], None]] = deque()
        self._last_plot_t = -math.inf
        self._frames = 0
        self._status = ""
        self._drawn: set[str] = set()
        self._log_static(room)

    def _log_static(self, room: RoomConfig) -> None:
        rec = self._rec
        rec.log("world/origin", rr.Arrows3D(origins=[[0, 0, 0]] * 2,
                vectors=[[0.3, 0, 0], [0, 0.3, 0]],
                colors=[(255, 0, 0), (0, 255, 0)]), static=True)  # fmt: skip
        ox, oy = room.origin_m
        sx, sy = room.size_m
        t, h = room.wall_thickness_m, room.wall_height_m
        walls = [
            ((ox - t / 2, oy + sy / 2), (t, sy + 2 * t)),
            ((ox + sx + t / 2, oy + sy / 2), (t, sy + 2 * t)),
            ((ox + sx / 2, oy - t / 2), (sx, t)),
            ((ox + sx / 2, oy + sy + t / 2), (sx, t)),
        ]
        wall_rgb = _rgb8(room.wall_color_rgb)
        rec.log("world/room/walls", rr.Boxes3D(
            centers=[[cx, cy, h / 2] for (cx, cy), _ in walls],
            half_sizes=[[lx / 2, ly / 2, h / 2] for _, (lx, ly) in walls],
            colors=[wall_rgb] * 4, fill_mode=_SOLID), static=True)  # fmt: skip
        if room.boxes:
            rec.log("world/room/furniture", rr.Boxes3D(
                centers=[[*b.center_m, b.size_m[2] / 2] for b in room.boxes],
                half_sizes=[[s / 2 for s in b.size_m] for b in room.boxes],
                rotation_axis_angles=[rr.RotationAxisAngle(axis=(0, 0, 1), radians=b.yaw_rad)
                                      for b in room.boxes],
                colors=[_rgb8(b.color_rgb) for b in room.boxes],
                labels=[b.name for b in room.boxes], fill_mode=_SOLID), static=True)  # fmt: skip
        for name, color in COLORS.items():
            if name != "truth":
                rec.log(f"errors/{name}", rr.SeriesLines(colors=[color], names=[LABELS[name]]),
                        static=True)  # fmt: skip
        for entity, label, color in (
            ("delays/uplink", "uplink (realised, from cmd_seq echoes)", (230, 130, 60)),
            ("delays/downlink", "downlink (pose lag)", (60, 130, 240)),
            ("delays/feedback_age", "feedback age (newest pose)", (160, 160, 160)),
            ("loss/downlink", "downlink loss (pose seq gaps)", (230, 70, 60)),
            ("nis/asekf", "AS-EKF NIS", COLORS["asekf"]),
        ):
            rec.log(entity, rr.SeriesLines(colors=[color], names=[label]), static=True)
        rec.log("legend", rr.TextDocument(LEGEND, media_type=rr.MediaType.MARKDOWN), static=True)

    # -- what the control loop calls -------------------------------------------------

    def frame(
        self,
        t_s: float,
        poses: dict[str, np.ndarray],
        cov_xy: np.ndarray | None = None,
        people_xy: np.ndarray | None = None,
    ) -> None:
        """Queue one display frame at run time ``t_s`` (s): ``poses`` (3,) by name
        (keys of :data:`COLORS`), the AS-EKF's position covariance (2, 2) and the
        people's positions (k, 2). It is logged in pieces by :meth:`pump`."""
        poses = {n: np.array(v, dtype=float) for n, v in poses.items() if np.all(np.isfinite(v))}
        for n, v in poses.items():
            path = self._paths.setdefault(n, [])
            x, y = float(v[0]), float(v[1])
            if not path or abs(x - path[-1][0]) + abs(y - path[-1][1]) >= PATH_STEP_M:
                path.append((x, y))
        pieces = self._pieces
        pieces.clear()  # a frame not yet logged is superseded, not queued behind
        for n, v in poses.items():
            pieces.append(lambda n=n, v=v: self._log_robot(t_s, n, v))  # type: ignore[misc]
        slow = self._frames % SLOW_EVERY == 0
        if slow:
            pieces.append(lambda: self._log_headings(t_s, poses))
        if cov_xy is not None and "asekf" in poses:
            pieces.append(lambda: self._log_ellipse(t_s, poses["asekf"], cov_xy))
        if slow and people_xy is not None and len(people_xy):
            pieces.append(lambda: self._log_people(t_s, people_xy))
        if slow and self._paths:
            names = list(self._paths)
            name = names[(self._frames // SLOW_EVERY) % len(names)]
            pieces.append(lambda: self._log_path(t_s, name))
        if t_s - self._last_plot_t >= PLOT_PERIOD_S:
            self._last_plot_t = t_s
            pieces.append(lambda: self._flush_series(t_s))
        self._frames += 1

    def pump(self) -> bool:
        """Log the next piece of the current frame, if any; whether one was logged."""
        if not self._pieces:
            return False
        self._pieces.popleft()()
        return True

    def scalar(self, entity: str, t_s: float, value: float) -> None:
        """Buffer one point of a plot (sent with the next columns)."""
        if math.isfinite(value):
            self._series.setdefault(entity, []).append((t_s, value))

    def image(self, entity: str, t_s: float, rgb: bytes, width: int, height: int) -> None:
        """Log an RGB image (``height`` rows of ``width`` pixels) at once."""
        self._rec.set_time("time", duration=t_s)
        arr = np.frombuffer(rgb, dtype=np.uint8).reshape(height, width, 3)
        self._rec.log(entity, rr.Image(arr))

    def status(self, t_s: float, text: str) -> None:
        """Show the link status (markdown); logged only when it changes."""
        if text != self._status:
            self._status = text
            self._rec.set_time("time", duration=t_s)
            self._rec.log("status", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN))

    def event(self, t_s: float, text: str, level: str = "WARN") -> None:
        """Log a link or robot event."""
        self._rec.set_time("time", duration=t_s)
        self._rec.log("events", rr.TextLog(text, level=level))

    # -- the pieces -----------------------------------------------------------------

    def _log_robot(self, t_s: float, n: str, pose: np.ndarray) -> None:
        rec = self._rec
        if n not in self._drawn:
            # What does not change is logged once, static; a frame updates only
            # the pose (a quaternion: an axis-angle costs rerun twice the time).
            self._drawn.add(n)
            rec.log(
                f"world/robots/{n}",
                rr.Boxes3D.from_fields(
                    half_sizes=[self._half],
                    colors=[COLORS.get(n, (200, 200, 200))],
                    labels=[LABELS.get(n, n)],
                    show_labels=n in ("asekf", "landing"),
                    fill_mode=_SOLID if n == "asekf" else _WIRE,
                ),
                static=True,
            )
        x, y, yaw = (float(v) for v in pose)
        rec.set_time("time", duration=t_s)
        rec.log(
            f"world/robots/{n}",
            rr.Boxes3D.from_fields(
                centers=[[x, y, self._half[2]]],
                quaternions=[[0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]],
            ),
        )

    def _log_headings(self, t_s: float, poses: dict[str, np.ndarray]) -> None:
        names = list(poses)
        heads = np.array([[math.cos(poses[n][2]), math.sin(poses[n][2]), 0.0] for n in names])
        origins = np.array([[poses[n][0], poses[n][1], 0.12] for n in names])
        self._rec.set_time("time", duration=t_s)
        self._rec.log("world/headings", rr.Arrows3D(origins=origins, vectors=0.4 * heads,
                      colors=[COLORS.get(n, (200, 200, 200)) for n in names]))  # fmt: skip

    def _log_ellipse(self, t_s: float, pose: np.ndarray, cov_xy: np.ndarray) -> None:
        vals, vecs = np.linalg.eigh(0.5 * (cov_xy + cov_xy.T))
        radii = ELLIPSE_SIGMA * np.sqrt(np.clip(vals, 0.0, None))
        unit = np.stack([np.cos(_ELLIPSE_T), np.sin(_ELLIPSE_T)])
        pts = (vecs @ (radii[:, None] * unit)).T + pose[:2]
        strip = np.column_stack([pts, np.full(len(pts), 0.02)])
        self._strip("world/covariance", t_s, strip, COLORS["asekf"], 0.004)

    def _strip(
        self, entity: str, t_s: float, strip: np.ndarray, color: tuple[int, int, int], radius: float
    ) -> None:
        """Log a line strip; its colour and radius once, static (each costs rerun
        as much as the geometry, every frame)."""
        rec = self._rec
        if entity not in self._drawn:
            self._drawn.add(entity)
            style = rr.LineStrips3D.from_fields(colors=[color], radii=[radius])
            rec.log(entity, style, static=True)
        rec.set_time("time", duration=t_s)
        rec.log(entity, rr.LineStrips3D.from_fields(strips=[strip]))

    def _log_people(self, t_s: float, people_xy: np.ndarray) -> None:
        pts = np.column_stack([people_xy, np.full(len(people_xy), 0.9)])
        self._rec.set_time("time", duration=t_s)
        self._rec.log("world/people", rr.Points3D(pts, radii=[0.2], colors=[(200, 60, 160)]))

    def _flush_series(self, t_s: float) -> None:
        for entity, rows in self._series.items():
            if rows:
                arr = np.asarray(rows)
                self._rec.send_columns(
                    entity,
                    indexes=[rr.TimeColumn("time", duration=arr[:, 0])],
                    columns=rr.Scalars.columns(scalars=arr[:, 1]),
                )
                rows.clear()

    def _log_path(self, t_s: float, n: str) -> None:
        pts = self._paths[n]
        if len(pts) >= 2:
            strip = np.column_stack([np.asarray(pts), np.full(len(pts), 0.01)])
            self._strip(f"world/paths/{n}", t_s, strip, COLORS.get(n, (200, 200, 200)), 0.006)

    def close(self, t_s: float) -> None:
        """Log what is pending, the final paths and plots, and finish the file."""
        while self.pump():
            pass
        for n in self._paths:
            self._log_path(t_s, n)
        self._flush_series(t_s)
        try:
            self._rec.flush()
        except RuntimeError as exc:  # a live sink that failed (its gRPC server)
            log.warning("display: %s", exc)
        self._rec.disconnect()
        if self._page is not None:
            self._page.close()
            self._page = None


def _rgb8(rgb: tuple[float, ...]) -> tuple[int, int, int]:
    r, g, b = (round(255 * c) for c in rgb)
    return r, g, b


__all__ = ["COLORS", "LABELS", "Display", "blueprint"]
