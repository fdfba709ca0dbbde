"""What the browser tests share: the three real processes with the console on
free loopback ports, a headless Chromium driven by Playwright, and probes of
the wire (truth, commands, e-stops, the robot's stats).

Chromium is Debian's ``chromium`` package (``.ci/run`` installs it); Playwright
cannot download a browser here, so it is pointed at that one. Without either,
every browser test is skipped with a reason in capitals (``pytest -ra`` lists
it at the end of the run).
"""

from __future__ import annotations

import asyncio
import math
import os
import re
import shutil
import signal
import subprocess
import threading
import time
from collections import deque
from collections.abc import Callable, Coroutine
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import pytest
import zenoh
from conftest import start, write_config, zenoh_client

from tp_common.config import RunConfig, load_config
from tp_common.session import free_port
from tp_common.wire import (
    EStop,
    decode_cmd_vel,
    decode_estop,
    decode_remote_stats,
    decode_truth,
)

T = TypeVar("T")
ROOT = "tp/robot1"
CHROMIUM = (
    os.environ.get("TP_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
)
try:
    from playwright.sync_api import Browser, Page, sync_playwright
except ImportError:  # pragma: no cover - the skip below says so
    sync_playwright = None  # type: ignore[assignment]

_MISSING = (
    "no Chromium: apt-get install -y chromium (or set TP_CHROMIUM)"
    if CHROMIUM is None
    else "no Playwright: pip install -e '.[test]'"
    if sync_playwright is None
    else ""
)
#: Every browser test module carries this mark.
needs_browser = pytest.mark.skipif(
    bool(_MISSING), reason=f"BROWSER TESTS SKIPPED, THE CONSOLE IS NOT TESTED: {_MISSING}"
)
_URL = re.compile(r"^operator console: (http://\S+/\?token=\S+)$", re.M)


class Proc:
    """A started process whose output is read as it comes (so its pipes never fill)."""

    def __init__(self, popen: subprocess.Popen[str]) -> None:
        self.p = popen
        self.out: list[str] = []
        self.err: list[str] = []
        self._threads = [
            threading.Thread(target=self._read, args=(popen.stdout, self.out), daemon=True),
            threading.Thread(target=self._read, args=(popen.stderr, self.err), daemon=True),
        ]
        for t in self._threads:
            t.start()

    @staticmethod
    def _read(stream: Any, into: list[str]) -> None:
        for line in stream:
            into.append(line)

    def text(self) -> str:
        """Its standard output and error so far."""
        return "".join(self.out) + "".join(self.err)

    def wait_for(self, pattern: str, timeout_s: float) -> re.Match[str]:
        """The first match of ``pattern`` in its output, waiting up to ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = re.search(pattern, self.text(), re.M)
            if m:
                return m
            assert self.p.poll() is None, f"exited {self.p.returncode}:\n{self.text()}"
            time.sleep(0.05)
        raise AssertionError(f"no {pattern!r} within {timeout_s} s:\n{self.text()}")

    def stop(self) -> int:
        """SIGINT, and its exit status."""
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
        code = self.p.wait(timeout=30)
        for t in self._threads:
            t.join(5)
        return code


class Wire:
    """What the test sees on the wire: the robot's truth, the operator's
    commands and e-stops, the robot's stats."""

    def __init__(self, session: zenoh.Session) -> None:
        self._lock = threading.Lock()
        #: (stamp s, x, y, yaw) of every step, newest last.
        self.truth: deque[tuple[float, float, float, float]] = deque(maxlen=200_000)
        #: (arrival s, linear, angular, sender) of each command.
        self.cmds: deque[tuple[float, float, float, str]] = deque(maxlen=50_000)
        self.estops: list[EStop] = []
        self.latched: bool | None = None
        self._subs = [
            session.declare_subscriber(f"{ROOT}/truth", self._on_truth),
            session.declare_subscriber(f"{ROOT}/operator/out/cmd_vel", self._on_cmd),
            session.declare_subscriber(f"{ROOT}/operator/out/estop", self._on_estop),
            session.declare_subscriber(f"{ROOT}/remote/out/stats", self._on_stats),
        ]

    def _on_truth(self, s: zenoh.Sample) -> None:
        rows = [(p.stamp_ns * 1e-9, p.x, p.y, p.yaw) for p in decode_truth(s.payload.to_bytes())]
        with self._lock:
            self.truth.extend(rows)

    def _on_cmd(self, s: zenoh.Sample) -> None:
        c = decode_cmd_vel(s.payload.to_bytes())
        with self._lock:
            self.cmds.append((time.time(), c.linear, c.angular, c.sender))

    def _on_estop(self, s: zenoh.Sample) -> None:
        e = decode_estop(s.payload.to_bytes())
        with self._lock:
            self.estops.append(e)

    def _on_stats(self, s: zenoh.Sample) -> None:
        latched = decode_remote_stats(s.payload.to_bytes()).estop_latched
        with self._lock:
            self.latched = latched

    def pose(self) -> tuple[float, float, float]:
        """The newest true pose (m, m, rad)."""
        with self._lock:
            _, x, y, yaw = self.truth[-1]
        return x, y, yaw

    def pose_at(self, t_s: float) -> tuple[float, float]:
        """The true position (m) at wall time ``t_s`` (the newest one before it)."""
        with self._lock:
            rows = [r for r in self.truth if r[0] <= t_s]
        assert rows, "no truth that old"
        return rows[-1][1], rows[-1][2]

    def cmds_since(self, t_s: float) -> list[tuple[float, float, float, str]]:
        """The operator's commands that arrived after wall time ``t_s``."""
        with self._lock:
            return [c for c in self.cmds if c[0] > t_s]

    def wait(self, cond: Callable[[], bool], timeout_s: float, what: str) -> None:
        """Wait for ``cond``; fail naming ``what``."""
        deadline = time.monotonic() + timeout_s
        while not cond():
            assert time.monotonic() < deadline, f"{what} within {timeout_s} s"
            time.sleep(0.02)

    def time_to_rest(self, t_s: float, bound_s: float) -> float:
        """How long after wall time ``t_s`` the robot stopped (s), looked at once
        ``bound_s`` and the truth's window have passed (NaN: it did not)."""
        time.sleep(max(0.0, t_s + bound_s + 0.4 - time.time()))
        return self.at_rest_since(t_s) - t_s

    def at_rest_since(self, t_s: float, window_s: float = 0.2, tol_m: float = 0.002) -> float:
        """The first time after wall time ``t_s`` from which the robot moved less
        than ``tol_m`` in the next ``window_s`` (it stopped); NaN if it never did."""
        with self._lock:
            rows = [r for r in self.truth if r[0] >= t_s]
        j = 0
        for i, (t, x, y, _) in enumerate(rows):
            while j < len(rows) and rows[j][0] < t + window_s:
                j += 1
            if j >= len(rows):
                break
            if all(math.hypot(r[1] - x, r[2] - y) < tol_m for r in rows[i : j + 1]):
                return t
        return math.nan


@dataclass
class Run:
    """The three processes of a console run, and what the test sees of them."""

    cfg: RunConfig
    tmp: Path
    url: str
    operator: Proc
    others: list[Proc]
    wire: Wire
    session: zenoh.Session

    @property
    def base(self) -> str:
        """The console's address without the token."""
        return self.url.split("?")[0]

    def stopping_time_bound_s(self, speed_mps: float, uplink_s: float = 0.0) -> float:
        """How long the robot may take to stop after its commands stop: the uplink,
        the watchdog, the driver's braking at its limit and the wheels' lag
        (three time constants), and 0.2 s for a busy machine."""
        lag = self.cfg.remote.plant_config.wheel_lag_s
        brake = speed_mps / self.cfg.robot.max_linear_accel_mps2
        return uplink_s + self.cfg.remote.watchdog_timeout_s + brake + 3 * lag + 0.2


def start_run(tmp: Path, extra_toml: str = "") -> Run:
    """Channel, robot and operator (``source = "web"``, the console on a free
    port) on a free loopback endpoint; returns once the operator drives."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # The robot keeps its e-stop latch in a folder of this run's own. A run
    # starts in a module's fixture, before the per-test folder of conftest's
    # robot_state_home is set: without this its robot shared the machine's
    # default folder with every other run there, and started latched whenever
    # the last robot to use it had been killed or had ended latched (the tests'
    # old flakiness: the page drove, the robot stood still, until a test cleared).
    path = write_config(
        tmp / "run.toml",
        f"""
[zenoh]
endpoint = "{endpoint}"
[remote]
state_dir = "{tmp / "robot-state"}"
[operator]
source = "web"
out_dir = "{tmp / "runs"}"
[operator.ui]
bind = "127.0.0.1:0"
{extra_toml}
""",
    )
    cfg = load_config(path)
    others = [Proc(start("channel", "--config", str(path)))]
    others.append(Proc(start("remote_site", "--config", str(path))))
    operator = Proc(start("operator_site", "--config", str(path)))
    session = zenoh_client(endpoint)
    try:
        url = operator.wait_for(_URL.pattern, 60).group(1)
        operator.wait_for("driving with the web source", 60)
        wire = Wire(session)
        wire.wait(lambda: len(wire.truth) > 100, 30, "the robot's truth")
    except BaseException:
        stop_run_procs(operator, others)
        session.close()
        raise
    return Run(cfg, tmp, url, operator, others, wire, session)


def stop_run_procs(operator: Proc, others: list[Proc]) -> int:
    """Stop the operator, then the others; the operator's exit status."""
    code = operator.stop()
    for p in reversed(others):
        p.stop()
    return code


def launch_browser() -> tuple[Any, Browser]:
    """Playwright and a headless Chromium (the system's)."""
    assert sync_playwright is not None
    pw = sync_playwright().start()
    # --no-sandbox: the tests may run as root, where Chromium's sandbox refuses.
    browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
    return pw, browser


def open_console(browser: Browser, url: str, role: str = "you drive") -> Page:
    """A page of the console in a context of its own (its own cookies), once its
    role shows ``role``. A page meant to drive takes control if it has to (the
    previous test's page may not be gone yet)."""
    page = browser.new_context(viewport={"width": 1400, "height": 900}).new_page()
    page.goto(url)
    page.wait_for_function(
        "() => /^(you drive|view only)/.test(document.getElementById('role').textContent)"
    )
    if role == "you drive" and page.inner_text("#role").startswith("view only"):
        page.click("#take")
    page.wait_for_function(
        "role => document.getElementById('role').textContent.startsWith(role)", arg=role
    )
    return page


def run_async(fn: Callable[[], Coroutine[Any, Any, T]]) -> T:
    """Run the coroutine ``fn`` makes to its end in a thread of its own (Playwright's
    sync API keeps an event loop running in this one)."""
    with ThreadPoolExecutor(1) as pool:
        return pool.submit(lambda: asyncio.run(fn())).result()


def close_console(page: Page) -> None:
    """Close a page and its context."""
    context = page.context
    page.close()
    context.close()


__all__ = [
    "Proc",
    "Run",
    "Wire",
    "close_console",
    "launch_browser",
    "needs_browser",
    "open_console",
    "run_async",
    "start_run",
    "stop_run_procs",
]
