"""``tp-launch`` killed outright (SIGKILL) takes every process of its run with
it: the channel, the robot, the operator and the helpers they started (the
camera's renderer, the predicted view's renderer, the ``run.mcap`` writer), and
the next ``tp-launch`` on the same port runs (``tp_common/children.py``)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from test_loop import _config
from test_operator_process import LineWatcher

from tp_common.session import free_port

#: The modules of a run's processes (``python -m MODULE``): what the run must have
#: started before the launcher is killed (every process below it must end, these
#: and any other).
RUN_MODULES = {
    "channel",
    "remote_site",
    "operator_site",
    "remote_site.camera",
    "tp_common.model.render",
    "operator_site.mcap_record",
}


def _stat(pid: int) -> tuple[str, int, int] | None:
    """(state, parent pid, start time in clock ticks) of ``pid``; None if gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()
    return fields[0], int(fields[1]), int(fields[19])


def _module(pid: int) -> str:
    """The ``-m`` module ``pid`` runs, or ""."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return ""
    return argv[argv.index(b"-m") + 1].decode() if b"-m" in argv[:-1] else ""


def _descendants(root: int) -> dict[int, tuple[int, str]]:
    """Every process below ``root``: pid -> (start time, module)."""
    parents: dict[int, int] = {}
    starts: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and (st := _stat(int(entry))) is not None:
            parents[int(entry)], starts[int(entry)] = st[1], st[2]
    found: dict[int, tuple[int, str]] = {}
    frontier = [root]
    while frontier:
        parent = frontier.pop()
        for pid, ppid in parents.items():
            if ppid == parent and pid not in found:
                found[pid] = (starts[pid], _module(pid))
                frontier.append(pid)
    return found


def _running(pid: int, start: int) -> bool:
    """Whether the process ``pid`` that started at ``start`` still runs (a zombie does not)."""
    st = _stat(pid)
    return st is not None and st[2] == start and st[0] != "Z"


def test_sigkill_of_tp_launch_leaves_no_process_and_the_port_free(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    long_run = tmp_path / "long"
    long_run.mkdir()
    cfg = str(_config(long_run, endpoint, legs=20, leg_m=4.0))
    launcher = subprocess.Popen(
        [sys.executable, "-m", "tp_common.launch", "--config", cfg],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    run: dict[int, tuple[int, str]] = {}
    try:
        log = LineWatcher(launcher.stderr)
        log.wait_for("driving with the raster source", 0.0, 120)
        deadline = time.monotonic() + 30
        while not RUN_MODULES <= {m for _, m in run.values()} and time.monotonic() < deadline:
            run = _descendants(launcher.pid)
            time.sleep(0.1)
        assert RUN_MODULES <= {m for _, m in run.values()}, run
        launcher.send_signal(signal.SIGKILL)
        launcher.wait()
        # Each ends cleanly on its SIGTERM, or ends itself 10 s later.
        deadline = time.monotonic() + 40
        while any(_running(p, s) for p, (s, _) in run.items()) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = {p: m for p, (s, m) in run.items() if _running(p, s)}
        assert not left, f"still running after tp-launch was killed: {left}"
        assert launcher.stdout is not None
        out = launcher.stdout.read()  # to its end: every holder of the pipe has gone
        assert "steps" in out, out  # the robot stopped as on a Ctrl-C, and reported
    finally:
        for pid, (start, _) in run.items():
            if _running(pid, start):
                os.kill(pid, signal.SIGKILL)
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    # The port, the CPUs and the robot's name are free for the next run.
    cfg = str(_config(tmp_path, endpoint, leg_m=0.5))
    again = subprocess.run(
        [sys.executable, "-m", "tp_common.launch", "--config", cfg],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert again.returncode == 0, again.stderr[-3000:]
    assert "exit codes: channel 0, remote 0, operator 0" in again.stdout
