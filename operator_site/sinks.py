"""The operator's outputs: one small interface and one table.

An output of a run (a *sink*) is opened once the run is set up, handed what each
wake-up of the loop produced (:class:`Frame`) and the commands sent, and closed
at the end, when it may say what it wrote (its summary goes into
``metrics.json``). The table :data:`SINKS` lists them; the station opens each
in order into the run's ``ExitStack`` (so a run ended by an exception still
closes every one), hands each frame to all, and closes them before the final
figures are written. Adding an output is its module and an entry here; nothing
in :func:`operator_site.node.drive` changes.

The sinks of a run:

* ``display``: the rerun recording ``operator.rrd`` and any live viewer
  (:class:`operator_site.display.Display`);
* ``ros2``: the run as ROS 2 messages, written by a child process to
  ``run.mcap`` and, with ``[operator.foxglove] enabled``, served live to
  Foxglove (:mod:`operator_site.mcap_record`, :mod:`operator_site.foxglove_feed`);
* ``console``: the browser console's state stream (``operator_site/web``), when
  the console is served.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from operator_site.display import Display
from operator_site.loop import OperatorLoop, TickInput, TickOutput
from operator_site.mcap_record import FILE_NAME as MCAP_FILE_NAME
from operator_site.mcap_record import Frames, McapRecord
from tp_common.config import RunConfig, split_bind
from tp_common.wire import CmdVel

if TYPE_CHECKING:
    from operator_site.web.server import ConsoleServer
    from operator_site.web_viewer import WebViewer

log = logging.getLogger("tp-operator")

#: The display's recording, in the run's folder.
RRD_NAME = "operator.rrd"


@dataclass(frozen=True)
class Frame:
    """What one wake-up of the loop gives the outputs."""

    loop: OperatorLoop
    #: What arrived for it.
    inputs: TickInput
    #: What it returned.
    out: TickOutput
    #: When the loop was done with it (ns, wall clock).
    now_ns: int


class Sink(Protocol):
    """One output of a run (module docstring)."""

    def frame(self, f: Frame) -> None:
        """Take one wake-up's frame (on the loop's thread: be quick)."""

    def sent(self, commands: Sequence[CmdVel]) -> None:
        """Take the commands just sent."""

    def close(self, t_s: float) -> dict[str, object]:
        """Finish at run time ``t_s`` (s); what to add to ``metrics.json``. Idempotent."""


@dataclass(frozen=True)
class Opening:
    """What a sink is opened with."""

    cfg: RunConfig
    run_dir: Path
    loop: OperatorLoop
    #: ``--viewer``: the display's live viewer.
    viewer: str | WebViewer
    #: The browser console, when it is served.
    console: ConsoleServer | None


@dataclass(frozen=True)
class SinkEntry:
    """A row of :data:`SINKS`."""

    name: str
    #: Opens the sink, or None when the configuration has it off.
    open: Callable[[Opening], Sink | None]


class DisplaySink:
    """The rerun display as a sink: each frame's events, poses, plots, status and
    image, drawn a piece a tick (:class:`Display`)."""

    def __init__(self, display: Display) -> None:
        self.display = display
        self._closed = False

    def frame(self, f: Frame) -> None:
        display, out = self.display, f.out
        t_s = out.t_s
        for e in out.events:
            display.event(t_s, e.text, e.level)
        if (fr := out.frame) is not None:
            display.frame(t_s, fr.poses, fr.cov_xy, fr.people_xy)
            for entity, value in fr.scalars:
                display.scalar(entity, t_s, value)
            display.status(t_s, fr.status)
        pieces = out.ticks
        if (im := out.image) is not None:
            display.image(im.entity, t_s, im.rgb, im.width, im.height)
            pieces -= 1
        for _ in range(pieces):
            if not display.pump():
                break

    def sent(self, commands: Sequence[CmdVel]) -> None:
        pass

    def close(self, t_s: float) -> dict[str, object]:
        if not self._closed:
            self._closed = True
            self.display.close(t_s)
        return {}


def _open_display(o: Opening) -> Sink:
    display = Display(o.run_dir / RRD_NAME, o.cfg.robot, o.cfg.remote.room, o.viewer)
    if display.viewer_url:
        print(f"tp-operator: web viewer at {display.viewer_url}", flush=True)
        if o.console is not None:
            o.console.viewer_url = display.viewer_url
    return DisplaySink(display)


class Ros2Sink:
    """The run as ROS 2 messages (run.mcap, the Foxglove feed): what arrived in each
    wake-up and, with a display frame, each estimator's pose for the newest tick
    (what the frame draws); every command sent."""

    def __init__(self, record: McapRecord, mcap: bool, foxglove: bool) -> None:
        self.record = record
        self._mcap, self._foxglove = mcap, foxglove

    def frame(self, f: Frame) -> None:
        record, inputs, loop = self.record, f.inputs, f.loop
        record.truth(inputs.truth)
        for a in inputs.poses:
            record.pose(a.pose, a.arrived_ns)
        if inputs.frame is not None:
            record.camera(inputs.frame, f.now_ns)
        if f.out.frame is not None:
            stamp_ns = loop.due_ns(max(0, loop.ticks - 1))
            for name, est in loop.estimators.items():
                record.estimate(name, stamp_ns, f.now_ns, est.x, est.P)

    def sent(self, commands: Sequence[CmdVel]) -> None:
        for c in commands:
            self.record.command(c)

    def close(self, t_s: float) -> dict[str, object]:
        summary = self.record.close()  # idempotent
        out: dict[str, object] = {}
        if self._mcap:
            out["mcap"] = summary
        if self._foxglove:
            r = self.record
            out["foxglove"] = {"port": r.feed_port, "sent": r.feed_sent, "error": r.feed_error}
        return out


def _open_ros2(o: Opening) -> Sink | None:
    op, ros2 = o.cfg.operator, o.cfg.ros2
    if not (op.record.mcap or op.foxglove.enabled):
        return None
    record = McapRecord.open(
        o.run_dir / MCAP_FILE_NAME if op.record.mcap else None,
        o.loop.track_names,
        Frames(ros2.world_frame, ros2.base_frame, ros2.camera_frame),
        pose_period_s=1.0 / op.display_rate_hz,
        flush_period_s=op.record.mcap_flush_period_s,
        feed=split_bind(op.foxglove.bind) if op.foxglove.enabled else None,
    )
    if record is None:
        return None
    if record.feed_port:
        host = split_bind(op.foxglove.bind)[0]
        print(f"tp-operator: foxglove feed at ws://{host}:{record.feed_port}", flush=True)
    return Ros2Sink(record, op.record.mcap, op.foxglove.enabled)


class ConsoleSink:
    """The browser console's state stream: each wake-up's output, for its pages."""

    def __init__(self, console: ConsoleServer) -> None:
        self._console = console

    def frame(self, f: Frame) -> None:
        self._console.publish(f.out)

    def sent(self, commands: Sequence[CmdVel]) -> None:
        pass

    def close(self, t_s: float) -> dict[str, object]:
        return {}  # the console outlives the loop's frames: drive closes it


def _open_console(o: Opening) -> Sink | None:
    return ConsoleSink(o.console) if o.console is not None else None


#: The outputs of a run, opened in this order (module docstring).
SINKS: tuple[SinkEntry, ...] = (
    SinkEntry("display", _open_display),
    SinkEntry("ros2", _open_ros2),
    SinkEntry("console", _open_console),
)


def open_sinks(o: Opening, stack: ExitStack) -> list[Sink]:
    """Open every sink of :data:`SINKS` the configuration has on; each is closed by
    ``stack`` if the run ends by an exception (a clean end closes them first)."""
    sinks: list[Sink] = []
    for entry in SINKS:
        sink = entry.open(o)
        if sink is not None:
            stack.callback(sink.close, 0.0)
            sinks.append(sink)
    return sinks


__all__ = ["SINKS", "Frame", "Opening", "Sink", "SinkEntry", "open_sinks"]
