"""The main job under faults: a soak in which the real processes are killed and
restarted again and again, and what must hold through it is checked.

The three processes of a run (``tp-channel``, ``tp-remote``, ``tp-operator``)
run as the main job runs them, the operator following a waypoint tour
(``config/waypoints/tour.csv``) again and again (a new run, and so a new run
folder, each time the tour is done). Every 30 to 60 s (``period_s``) one of the
three, drawn at random, gets SIGKILL and is started again at once. A robot that
restarts comes up latched (its last run did not end cleanly: ``remote_site/state.py``);
the soak then clears it as an operator would (``tp-estop clear``).

What must hold (:meth:`SoakReport.failures`):

* **No process ends of its own**, but for the operator finishing its tour (exit 0).
* **The robot never moves while latched**: from a restarted robot's first pose
  until the soak starts sending its CLEAR, its true position moves less than
  :data:`LATCHED_MOTION_M`.
* **Every recording verifies**: each run folder's ``operator.rrd`` passes
  ``rerun rrd verify``, its ``run.mcap`` reads, and its ``metrics.json`` says how
  it ended (``completed`` or, for a killed operator, ``crashed``).
* **The AS-EKF recovers**: 5 s after each restarted process is back, the
  AS-EKF's error (its ``/estimate/asekf`` against ``/ground_truth/pose`` in
  run.mcap) over the next :data:`RECOVERY_WINDOW_S` is within twice its steady
  error (its RMSE over the soak away from any fault).
* **Memory does not grow**: a process that lived :data:`MEMORY_MIN_LIFE_S` or
  more ends within :data:`MEMORY_GROWTH_BYTES` of its RSS a minute after it
  started.

``python -m tp_lab.faults --duration 3600`` runs it alone (``benchmarks/soak_faults.py``
is that, with the figures printed); ``tests/soak/test_fault_soak.py`` runs it
for ``TP_SOAK_S`` seconds.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from operator_site.mcap_record import read_messages
from tp_common.session import free_port, join
from tp_common.wire import WireError, decode_truth

#: The processes the soak kills, by the module each runs.
MODULES = {"channel": "channel", "remote": "remote_site", "operator": "operator_site"}
#: A latched robot may move this much (m): the simulator settles a fraction of a
#: millimetre as it starts; driving moves it centimetres.
LATCHED_MOTION_M = 0.002
#: Poses forwarded this soon after the channel's SIGKILL were in flight (s).
CHANNEL_SILENCE_S = 0.5
#: The recovery is judged over this window, 5 s after the process is back (s).
RECOVERY_DELAY_S = 5.0
RECOVERY_WINDOW_S = 2.0
#: ...and must begin within this long after those 5 s (s).
RECOVERY_LATEST_S = 10.0
#: The steady error leaves out this long after each fault and each run's start (s).
STEADY_MARGIN_S = 10.0
#: Memory growth is judged on processes that lived this long (s)...
MEMORY_MIN_LIFE_S = 150.0
#: ...from their RSS this long after their start (s)...
MEMORY_BASE_AFTER_S = 60.0
#: ...and may grow by at most this much (bytes).
MEMORY_GROWTH_BYTES = 24 * 2**20


def _config_text(endpoint: str, workdir: Path) -> str:
    return f"""
[zenoh]
endpoint = "{endpoint}"
[remote]
state_dir = "{workdir / "robot-state"}"
[operator]
source = "waypoints"
out_dir = "{workdir / "runs"}"
wait_for_robot_s = 60.0
[operator.waypoints]
file = "{Path(__file__).resolve().parents[1] / "config" / "waypoints" / "tour.csv"}"
"""


def _rss_bytes(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        return None
    return None


@dataclass
class Instance:
    """One process started by the soak."""

    name: str
    popen: subprocess.Popen[bytes]
    started_s: float
    log: Path
    killed: bool = False
    #: (seconds since its start, RSS in bytes), every few seconds.
    rss: list[tuple[float, int]] = field(default_factory=list)


@dataclass
class Fault:
    """One SIGKILL and what followed it (times: wall clock, s)."""

    name: str
    killed_s: float
    #: When the restarted process was back (its first pose, forwarded pose or
    #: estimate); NaN if it never was.
    back_s: float = math.nan
    #: A restarted robot: when its CLEAR was confirmed (NaN if never).
    cleared_s: float = math.nan
    #: The AS-EKF's RMSE over the recovery window (mm).
    recovery_rmse_mm: float = math.nan
    #: The robot's largest motion while latched (m).
    latched_motion_m: float = math.nan
    #: Whether the AS-EKF's recovery is judged (False: the soak ended first).
    judged: bool = True


@dataclass
class SoakReport:
    """What a soak found."""

    duration_s: float
    faults: list[Fault]
    own_exits: list[str]
    recordings: dict[str, str]
    steady_rmse_mm: float
    memory: dict[str, float]
    operator_runs: int

    def failures(self) -> list[str]:
        """Each requirement broken, a line each (empty: the soak passed)."""
        out = list(self.own_exits)
        for run, verdict in self.recordings.items():
            if verdict != "ok":
                out.append(f"recording {run}: {verdict}")
        for f in self.faults:
            if math.isnan(f.back_s):
                out.append(f"{f.name} killed at {f.killed_s:.0f}: never came back")
                continue
            if f.latched_motion_m > LATCHED_MOTION_M:
                out.append(f"the robot moved {f.latched_motion_m * 1e3:.1f} mm while latched")
            if f.name == "remote" and math.isnan(f.cleared_s):
                out.append("a restarted robot's latch was never cleared")
            bound = 2.0 * self.steady_rmse_mm
            if f.judged and not f.recovery_rmse_mm <= bound:
                out.append(
                    f"after the {f.name} restart the AS-EKF's error was "
                    f"{f.recovery_rmse_mm:.2f} mm, over 2x its steady {self.steady_rmse_mm:.2f} mm"
                )
        for who, growth in self.memory.items():
            if growth > MEMORY_GROWTH_BYTES:
                out.append(f"{who}: memory grew {growth / 2**20:.1f} MiB")
        if not math.isfinite(self.steady_rmse_mm):
            out.append("no steady AS-EKF error could be measured")
        return out

    def as_dict(self) -> dict[str, object]:
        """The report as JSON-ready data."""
        return {
            "duration_s": self.duration_s,
            "operator_runs": self.operator_runs,
            "steady_rmse_mm": self.steady_rmse_mm,
            "faults": [f.__dict__ for f in self.faults],
            "own_exits": self.own_exits,
            "recordings": self.recordings,
            "memory_growth_mib": {k: v / 2**20 for k, v in self.memory.items()},
            "failures": self.failures(),
        }


class _Monitor:
    """A Zenoh session of the soak's own: the robot's truth (its position, and
    when a new robot first spoke) and the poses the channel forwards."""

    def __init__(self, endpoint: str, root: str) -> None:
        self._lock = threading.Lock()
        self._session = join(endpoint, "peer")
        #: (wall s, x, y, sender) of every truth batch's newest pose.
        self.truth: list[tuple[float, float, float, str]] = []
        self.forwarded_s: list[float] = []
        self._subs = [
            self._session.declare_subscriber(f"{root}/truth", self._on_truth),
            self._session.declare_subscriber(f"{root}/operator/in/pose", self._on_pose),
        ]

    def _on_truth(self, s: zenoh.Sample) -> None:
        try:
            batch = decode_truth(s.payload.to_bytes())
        except WireError:
            return
        p = batch[-1]
        with self._lock:
            self.truth.append((time.time(), p.x, p.y, p.sender))

    def _on_pose(self, _s: zenoh.Sample) -> None:
        with self._lock:
            if not self.forwarded_s or time.time() - self.forwarded_s[-1] > 0.05:
                self.forwarded_s.append(time.time())

    def first_truth_after(self, t_s: float, not_sender: str | None) -> tuple[float, str] | None:
        with self._lock:
            for t, _, _, sender in self.truth:
                if t > t_s and sender != not_sender:
                    return t, sender
        return None

    def first_forward_after(self, t_s: float) -> float | None:
        with self._lock:
            return next((t for t in self.forwarded_s if t > t_s), None)

    def sender_at(self, t_s: float) -> str | None:
        with self._lock:
            before = [s for t, _, _, s in self.truth if t <= t_s]
        return before[-1] if before else None

    def motion(self, t0_s: float, t1_s: float, sender: str) -> float:
        """Largest distance (m) of the robot ``sender`` from its first position in
        [t0, t1]."""
        with self._lock:
            pts = [(x, y) for t, x, y, s in self.truth if t0_s <= t <= t1_s and s == sender]
        if not pts:
            return 0.0
        a = np.array(pts)
        return float(np.max(np.hypot(a[:, 0] - a[0, 0], a[:, 1] - a[0, 1])))

    def close(self) -> None:
        self._session.close()


class FaultSoak:
    """The soak (module docstring).

    Parameters
    ----------
    workdir : where the config, the logs, the robot's state and the runs go.
    duration_s : how long to run (s).
    seed : the draws of which process and when.
    period_s : a fault every uniform(period_s) seconds.
    """

    def __init__(
        self,
        workdir: Path,
        duration_s: float,
        seed: int = 1,
        period_s: tuple[float, float] = (30.0, 60.0),
    ) -> None:
        self.workdir = workdir
        self.duration_s = duration_s
        # Which process and when, each from a stream of its own.
        which, when = np.random.SeedSequence(seed).spawn(2)
        self._which = np.random.default_rng(which)
        self._when = np.random.default_rng(when)
        self._period_s = period_s
        workdir.mkdir(parents=True, exist_ok=True)
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.cfg = workdir / "soak.toml"
        self.cfg.write_text(_config_text(self.endpoint, workdir))
        self.live: dict[str, Instance] = {}
        self.ended: list[Instance] = []
        self.own_exits: list[str] = []
        self.faults: list[Fault] = []
        self.operator_runs = 0
        self._n = 0
        self._ended_s = math.inf

    # -- processes ----------------------------------------------------------------------

    def _start(self, name: str) -> Instance:
        self._n += 1
        log = self.workdir / "logs" / f"{self._n:03d}-{name}.log"
        log.parent.mkdir(exist_ok=True)
        with log.open("wb") as f:
            p = subprocess.Popen(
                [sys.executable, "-m", MODULES[name], "--config", str(self.cfg)],
                stdout=f,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
            )
        inst = Instance(name, p, time.time(), log)
        self.live[name] = inst
        if name == "operator":
            self.operator_runs += 1
        return inst

    def _reap(self) -> None:
        """Processes that ended of their own: the operator's finished tour is
        started again; anything else is a failure."""
        for name, inst in list(self.live.items()):
            rc = inst.popen.poll()
            if rc is None:
                continue
            self.ended.append(inst)
            del self.live[name]
            if not (name == "operator" and rc == 0):
                tail = inst.log.read_text(errors="replace").splitlines()[-5:]
                self.own_exits.append(f"{name} exited {rc} of its own: {' | '.join(tail)}")
            self._start(name)

    def _sample_memory(self) -> None:
        now = time.time()
        for inst in self.live.values():
            rss = _rss_bytes(inst.popen.pid)
            if rss is not None:
                inst.rss.append((now - inst.started_s, rss))

    def _kill(self, name: str) -> Instance:
        inst = self.live.pop(name)
        inst.killed = True
        inst.popen.send_signal(signal.SIGKILL)
        inst.popen.wait()
        self.ended.append(inst)
        return inst

    def _clear(self, deadline_s: float) -> float:
        """Clear a restarted robot's latch as an operator would; when it was
        confirmed (NaN if it was not by ``deadline_s``)."""
        while time.time() < deadline_s:
            done = subprocess.run(
                [sys.executable, "-m", "operator_site.estop", "clear", "--config", str(self.cfg),
                 "--wait", "20"],
                capture_output=True,
                timeout=60,
            )  # fmt: skip
            if done.returncode == 0:
                return time.time()
        return math.nan

    # -- the soak -----------------------------------------------------------------------

    def run(self) -> SoakReport:
        """Run the soak and check it."""
        monitor = _Monitor(self.endpoint, "tp/robot1")
        try:
            for name in ("channel", "remote", "operator"):
                self._start(name)
            t_end = time.time() + self.duration_s
            next_fault = time.time() + float(self._when.uniform(*self._period_s))
            while time.time() < t_end:
                time.sleep(1.0)
                self._reap()
                self._sample_memory()
                if time.time() >= next_fault:
                    self._fault(str(self._which.choice(list(MODULES))), monitor)
                    next_fault = time.time() + float(self._when.uniform(*self._period_s))
            for inst in list(self.live.values()):
                if inst.popen.poll() is None:
                    inst.popen.send_signal(signal.SIGINT)
            for name, inst in list(self.live.items()):
                try:
                    rc = inst.popen.wait(60)
                except subprocess.TimeoutExpired:
                    inst.popen.kill()
                    rc = inst.popen.wait()
                if rc != 0:
                    self.own_exits.append(f"{name} exited {rc} when stopped")
                self.ended.append(inst)
            self.live.clear()
            self._ended_s = time.time()
        finally:
            for inst in self.live.values():
                inst.popen.kill()
            monitor.close()
        return self._report()

    def _fault(self, name: str, monitor: _Monitor) -> None:
        t = time.time()
        old_sender = monitor.sender_at(t)
        runs_before = set(self._runs())
        self._kill(name)
        fault = Fault(name, t)
        self.faults.append(fault)
        self._start(name)
        deadline = t + 90.0
        while time.time() < deadline:
            time.sleep(0.1)
            if name == "remote":
                got = monitor.first_truth_after(t, old_sender)
                if got is not None:
                    fault.back_s = got[0]
                    # Until the first CLEAR is sent the robot is latched for sure;
                    # the confirmation comes later (the robot's stats, once a second).
                    asked_s = time.time()
                    fault.cleared_s = self._clear(deadline)
                    fault.latched_motion_m = monitor.motion(got[0], asked_s, got[1])
                    return
            elif name == "channel":
                # What was in flight when it died may still arrive just after.
                back = monitor.first_forward_after(t + CHANNEL_SILENCE_S)
                if back is not None:
                    fault.back_s = back
                    return
            elif set(self._runs()) - runs_before:
                # A new operator makes its run folder at its first pose, and
                # estimates from then on.
                fault.back_s = time.time()
                return

    def _runs(self) -> list[Path]:
        return sorted((self.workdir / "runs").glob("run-*"))

    # -- checks -------------------------------------------------------------------------

    def _report(self) -> SoakReport:
        recordings: dict[str, str] = {}
        errors: list[tuple[np.ndarray, np.ndarray]] = []
        for run in self._runs():
            verdict, err = _check_run(run)
            recordings[run.name] = verdict
            if err is not None:
                errors.append(err)
        t = np.concatenate([e[0] for e in errors]) if errors else np.zeros(0)
        e = np.concatenate([e[1] for e in errors]) if errors else np.zeros(0)
        calm = np.ones(len(t), dtype=bool)
        for f in self.faults:
            back = f.back_s if math.isfinite(f.back_s) else f.killed_s + 90.0
            calm &= ~((t >= f.killed_s) & (t <= back + STEADY_MARGIN_S))
        for inst in self.ended + list(self.live.values()):
            if inst.name == "operator":
                calm &= ~((t >= inst.started_s) & (t <= inst.started_s + STEADY_MARGIN_S))
        steady = float(np.sqrt(np.mean(e[calm] ** 2))) if np.any(calm) else math.nan
        for f in self.faults:
            if not math.isfinite(f.back_s):
                continue
            # The first estimates from 5 s after it was back on: an operator
            # between two tours estimates nothing for a second or two.
            later = t[t >= f.back_s + RECOVERY_DELAY_S]
            if later.size == 0 or later.min() > f.back_s + RECOVERY_DELAY_S + RECOVERY_LATEST_S:
                # Judged only if the soak went on long enough to judge it.
                f.judged = self._ended_s - f.back_s >= RECOVERY_DELAY_S + RECOVERY_LATEST_S
                continue
            w0 = later.min()
            sel = (t >= w0) & (t <= w0 + RECOVERY_WINDOW_S)
            f.recovery_rmse_mm = float(np.sqrt(np.mean(e[sel] ** 2)))
        return SoakReport(
            self.duration_s, self.faults, self.own_exits, recordings, steady,
            _memory_growth(self.ended), self.operator_runs,
        )  # fmt: skip


def _memory_growth(instances: Sequence[Instance]) -> dict[str, float]:
    """Each long-lived process's RSS growth (bytes) from a minute after its start."""
    out = {}
    for inst in instances:
        if not inst.rss or inst.rss[-1][0] < MEMORY_MIN_LIFE_S:
            continue
        base = next(r for age, r in inst.rss if age >= MEMORY_BASE_AFTER_S)
        end = float(np.median([r for age, r in inst.rss if age >= inst.rss[-1][0] - 30.0]))
        out[f"{inst.name} (log {inst.log.name}, {inst.rss[-1][0]:.0f} s)"] = end - base
    return out


def _check_run(run: Path) -> tuple[str, tuple[np.ndarray, np.ndarray] | None]:
    """One run folder's verdict ("ok" or what is wrong) and its AS-EKF error
    over time (wall s, mm) from its run.mcap."""
    try:
        metrics = json.loads((run / "metrics.json").read_text())
    except (OSError, ValueError) as exc:
        return f"metrics.json unreadable ({exc})", None
    ended = metrics.get("ended")
    if ended not in ("completed", "crashed", "interrupted"):
        return f"metrics.json says ended = {ended!r}", None
    verify = subprocess.run(
        [sys.executable, "-m", "rerun", "rrd", "verify", str(run / "operator.rrd")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    if verify.returncode != 0:
        return f"operator.rrd does not verify: {verify.stderr.strip()[-200:]}", None
    read = read_messages(run / "run.mcap")
    if not read.complete and ended != "crashed":
        return f"run.mcap incomplete ({read.truncated_reason})", None
    return "ok", _asekf_error(read.messages)


def _stamp_s(msg: object) -> float:
    st = msg.header.stamp  # type: ignore[attr-defined]
    return float(st.sec + st.nanosec * 1e-9)


def _asekf_error(messages: list[tuple[str, int, object]]) -> tuple[np.ndarray, np.ndarray] | None:
    """The AS-EKF's position error (mm) at each of its estimates, against the
    truth interpolated only between truth samples less than 0.1 s apart."""
    truth = sorted(
        (_stamp_s(m), m.pose.position.x, m.pose.position.y)  # type: ignore[attr-defined]
        for topic, _, m in messages
        if topic == "/ground_truth/pose"
    )
    est = sorted(
        (_stamp_s(m), m.pose.pose.position.x, m.pose.pose.position.y)  # type: ignore[attr-defined]
        for topic, _, m in messages
        if topic == "/estimate/asekf"
    )
    if len(truth) < 2 or not est:
        return None
    tt, tx, ty = (np.array(c) for c in zip(*truth, strict=True))
    et, ex, ey = (np.array(c) for c in zip(*est, strict=True))
    i = np.searchsorted(tt, et)
    ok = (i > 0) & (i < len(tt))
    i = np.clip(i, 1, len(tt) - 1)
    ok &= (tt[i] - tt[i - 1]) < 0.1
    w = (et - tt[i - 1]) / np.maximum(tt[i] - tt[i - 1], 1e-9)
    x = tx[i - 1] + w * (tx[i] - tx[i - 1])
    y = ty[i - 1] + w * (ty[i] - ty[i - 1])
    err = np.hypot(ex - x, ey - y) * 1e3
    return et[ok], err[ok]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m tp_lab.faults``: run the soak, print its report as JSON; exit 1
    if a requirement broke."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=600.0, help="seconds (default 600)")
    parser.add_argument("--workdir", type=Path, default=Path("soak"), help="output folder")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    report = FaultSoak(args.workdir, args.duration, args.seed).run()
    print(json.dumps(report.as_dict(), indent=2))
    return 1 if report.failures() else 0


if __name__ == "__main__":
    sys.exit(main())
