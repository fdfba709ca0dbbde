"""Shared fixtures: free loopback ports, run configs, and the real console scripts.

The tests come in three layers, one folder and one marker each (registered in
``pyproject.toml``), so that ``pytest -m unit`` is the inner loop:

* ``unit/``: no sockets, no subprocesses (numerics, codecs, the gate, the loops
  driven with synthetic inputs);
* ``loopback/``: real Zenoh sessions (or servers) inside the test process, on
  loopback;
* ``process/``: the real console scripts as subprocesses, ended with SIGINT;
* ``browser/``: the browser console in a real headless Chromium (driven by
  Playwright) against the real processes; skipped, loudly, without Chromium;
* ``soak/``: long runs: the numerics over a million steps, and the real
  processes under faults for minutes (``TP_SOAK_S``, tests/soak/test_fault_soak.py).

A test module of one layer may import helpers from a module of a lower one (the
layer folders are on ``sys.path``; module names are unique across them).
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from threadpoolctl import threadpool_limits

from tp_common import certs
from tp_common.config import RunConfig, load_config
from tp_common.session import free_port, join

#: The layers, lowest first: folder name = marker name.
LAYERS = ("unit", "loopback", "process", "browser", "soak")
_HERE = Path(__file__).resolve().parent
for _layer in reversed(LAYERS):
    if str(_HERE / _layer) not in sys.path:
        sys.path.insert(0, str(_HERE / _layer))


def pytest_configure(config: pytest.Config) -> None:
    """The tests run the numerics as the processes do (``tp_common/cli.py``): on
    one BLAS thread. With two, the estimator's small updates spin BLAS workers
    against each other and every other process of a shared 2-core machine: the
    unit layer's pmf comparisons took 14-19 s each so, instead of 4."""
    threadpool_limits(1)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark every test with the layer of its folder."""
    for item in items:
        layer = item.path.parent.name
        if layer in LAYERS:
            item.add_marker(getattr(pytest.mark, layer))


def write_config(path: Path, text: str) -> Path:
    """Write a run configuration file and return its path."""
    path.write_text(text)
    return path


#: A process that sleeps 1 ms again and again and reports, when its stdin
#: closes, the oversleeps beyond 5 ms as JSON rows [monotonic end (s), gap (s)].
_STALL_PROBE = """
import json, os, sys, threading, time
try:
    os.nice(-20)
except OSError:
    pass
done = threading.Event()
threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
gaps, last = [], time.monotonic()
while not done.is_set():
    time.sleep(0.001)
    now = time.monotonic()
    if now - last > 0.005:
        gaps.append([now, now - last])
    last = now
print(json.dumps(gaps), flush=True)
"""


class MachineStalls:
    """The machine's own stalls while it runs: a separate process sleeping 1 ms
    at a time at the highest priority it may take. A gap it sees is one no
    process of a test could have avoided (the VM or the kernel held every
    thread back); a timing check can allow for it instead of flaking on it."""

    def __init__(self) -> None:
        self._p = subprocess.Popen(
            [sys.executable, "-c", _STALL_PROBE],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        self.gaps: list[tuple[float, float]] = []

    def stop(self) -> None:
        """End the probe and collect its gaps."""
        import json

        out, _ = self._p.communicate("", timeout=10)
        self.gaps = [(float(t), float(g)) for t, g in json.loads(out)]

    def longest_s(self, t0: float, t1: float) -> float:
        """The longest stall (s) overlapping monotonic [t0, t1]; 0 if none."""
        return max((g for t, g in self.gaps if t > t0 and t - g < t1), default=0.0)


def wait_until(
    cond: Callable[[], object], timeout_s: float, what: str, poll_s: float = 0.02
) -> None:
    """Wait for ``cond()`` to be true, polling; fail naming ``what`` after ``timeout_s``."""
    import time

    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(poll_s)


def start(module: str, *args: str, cwd: Path | None = None) -> subprocess.Popen[str]:
    """Start one of the project's processes as ``python -m module``."""
    return subprocess.Popen(
        [sys.executable, "-m", module, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=cwd,
    )


def zenoh_client(endpoint: str) -> zenoh.Session:
    """A test session joined to the run at ``endpoint`` (a peer), built by the
    project's own session set-up, multicast scouting off."""
    return join(endpoint, "peer")


@pytest.fixture(scope="session", autouse=True)
def session_state_home(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The robots of fixtures wider than a test (a module's run, set up before
    :func:`robot_state_home`) keep their latch in the test session's folder,
    never in the machine's default one, which every other run there shares: a
    robot killed there, or ended latched, made the next run's robot start latched."""
    home = tmp_path_factory.mktemp("session-state")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("XDG_STATE_HOME", str(home))
        yield home


@pytest.fixture(autouse=True)
def robot_state_home(
    tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch
) -> Path:
    """Each test's robots keep their e-stop latch (``remote_site/state.py``) in a
    folder of the test's own: a robot a test killed starts latched, and must not
    do so in the next test. Processes the test starts inherit the variable."""
    home = tmp_path_factory.mktemp("state")
    monkeypatch.setenv("XDG_STATE_HOME", str(home))
    return home


@pytest.fixture
def endpoint() -> str:
    """A free loopback endpoint for the channel to listen on."""
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def procs() -> Iterator[list[subprocess.Popen[str]]]:
    """Processes a test starts; any still running at the end are killed."""
    started: list[subprocess.Popen[str]] = []
    yield started
    for p in started:
        if p.poll() is None:
            p.kill()
            p.wait()


@pytest.fixture(scope="module")
def cfg() -> RunConfig:
    """The default run configuration."""
    return load_config()


@pytest.fixture
def ca_dir(tmp_path: Path) -> Path:
    """An OUTDIR with a CA and the run's four identities, made in-process by tp-certs."""
    outdir = tmp_path / "certs"
    assert certs.main([str(outdir)]) == 0
    return outdir
