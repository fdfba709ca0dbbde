"""``tp_common.children``: a child ends with its parent, killed outright, even
one that ignores the SIGTERM it is sent (it ends itself after its grace)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

#: A parent that starts one child with die_with_parent, prints the child's pid and
#: waits. The child ignores SIGTERM (as the run.mcap writer does) and watches its
#: parent with a grace of 1 s.
_PARENT = """
import subprocess, sys, time
from tp_common.children import die_with_parent
child = subprocess.Popen([sys.executable, "-c", sys.argv[1]], preexec_fn=die_with_parent())
print(child.pid, flush=True)
time.sleep(600)
"""
_CHILD = """
import signal, sys, time
signal.signal(signal.SIGTERM, signal.SIG_IGN)
from tp_common.children import death_signal, end_after_parent
assert death_signal() == signal.SIGTERM
assert end_after_parent(1.0)
print("watching", flush=True)
time.sleep(600)
"""


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_child_that_ignores_sigterm_ends_itself_after_its_grace() -> None:
    parent = subprocess.Popen(
        [sys.executable, "-c", _PARENT, _CHILD], stdout=subprocess.PIPE, text=True
    )
    assert parent.stdout is not None
    child = int(parent.stdout.readline())
    try:
        # The child's, on the same pipe: its watch is in place (a pidfd of the parent).
        assert parent.stdout.readline().strip() == "watching"
        t_kill = time.monotonic()
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        # Not at once (it ignores SIGTERM), and not long after its grace.
        while _running(child) and time.monotonic() - t_kill < 20:
            time.sleep(0.02)
        gone_s = time.monotonic() - t_kill
        assert not _running(child)
        assert 0.9 < gone_s < 10.0, gone_s
    finally:
        if _running(child):
            os.kill(child, signal.SIGKILL)
        if parent.poll() is None:
            parent.kill()
            parent.wait()
