"""The run guard: a child process that leaves a crashed operator's run folder
readable.

The operator records ``operator.rrd`` in its own process (rerun's file sink: the
fastest way there is), and rerun writes the file's footer, without which
``rerun rrd verify`` refuses it, only when the recording is closed. A SIGKILL, an
out-of-memory kill or a crash never closes it. So the operator starts this
guard beside each run (:class:`RunGuard`), tells it when the run has ended
cleanly, and otherwise the guard, which outlives it, finishes the folder:

* ``operator.rrd``, if it does not verify, is rewritten by ``rerun rrd merge``
  (which reads a truncated file up to its last whole message) into a file that
  does: everything the operator had flushed, a footer and nothing else;
* ``metrics.json``, the operator's snapshot of the run so far (written
  atomically every few seconds, ``"ended": "running"``), is marked
  ``"ended": "crashed"``; with no snapshot yet, one saying so is written.

Decisions: the guard learns of the operator's end from its stdin (a pipe that
only the operator holds): the line ``done`` is a clean end, an end of input
without it is a crash, however it came (no signal needs to reach the guard).
Ctrl-C and SIGTERM, which reach the whole process group, are ignored: the
operator decides, and the guard's work is bounded by :data:`SALVAGE_TIMEOUT_S`.
It runs below the operator (nice) and on any CPU (it is not pinned).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
from pathlib import Path

from tp_common import jsonio
from tp_common.cpu import unpin_child

log = logging.getLogger("tp-operator")

#: The run folder's recording, repaired if it does not verify.
RRD_NAME = "operator.rrd"
#: The run folder's metrics, marked as crashed.
METRICS_NAME = "metrics.json"
#: What the operator writes to say its run ended cleanly.
DONE = b"done\n"
#: Longest a ``rerun rrd`` command may take (s).
SALVAGE_TIMEOUT_S = 120.0
#: How long the operator waits for the guard to acknowledge a clean end (s).
STOP_TIMEOUT_S = 10.0
#: Below the operator when both want a core.
GUARD_NICE = 10


class RunGuard:
    """The guard of one run folder, as the operator holds it.

    Parameters
    ----------
    run_dir : the run's folder.
    """

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir
        self._proc = subprocess.Popen(
            [sys.executable, "-m", __name__, str(run_dir)],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
        )

    def done(self) -> None:
        """The run ended cleanly (its files are closed): the guard leaves them be."""
        stdin = self._proc.stdin
        if stdin is None or stdin.closed:
            return
        try:
            stdin.write(DONE)
            stdin.close()
        except OSError:  # the guard is gone: nothing to tell it
            pass
        try:
            self._proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()


def _rerun(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "rerun", *args],
        capture_output=True,
        text=True,
        timeout=SALVAGE_TIMEOUT_S,
    )


def repair_rrd(path: Path) -> bool:
    """Make ``path`` a recording that verifies, keeping every whole message it
    holds; whether it had to be rewritten."""
    if _rerun("rrd", "verify", str(path)).returncode == 0:
        return False
    tmp = path.with_name(f".{path.name}.repair")
    merged = _rerun("rrd", "merge", str(path), "-o", str(tmp))
    if merged.returncode != 0 or _rerun("rrd", "verify", str(tmp)).returncode != 0:
        tmp.unlink(missing_ok=True)
        raise OSError(f"rerun rrd merge could not repair it: {merged.stderr.strip()[-300:]}")
    os.replace(tmp, path)
    return True


def mark_crashed(path: Path) -> None:
    """Mark the metrics snapshot at ``path`` as the figures of a crashed run."""
    try:
        summary = json.loads(path.read_text())
        if not isinstance(summary, dict):
            raise ValueError("not an object")
    except FileNotFoundError:
        summary = {"note": "the operator ended before its first snapshot of the figures"}
    except ValueError:
        summary = {"note": "the operator's snapshot of the figures was unreadable"}
    summary["ended"] = "crashed"
    jsonio.write_atomic(path, summary)


def salvage(run_dir: Path) -> list[str]:
    """Leave the run folder of a crashed operator readable; what was done, a
    phrase each."""
    did = []
    rrd = run_dir / RRD_NAME
    if rrd.exists():
        try:
            did.append(f"{RRD_NAME} repaired" if repair_rrd(rrd) else f"{RRD_NAME} intact")
        except (OSError, subprocess.TimeoutExpired) as exc:
            did.append(f"{RRD_NAME} NOT repaired ({exc})")
    mark_crashed(run_dir / METRICS_NAME)
    did.append(f"{METRICS_NAME} marked crashed")
    return did


def serve(run_dir: Path) -> int:
    """The guard process: wait for the operator's end; salvage the folder unless
    it ended cleanly."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    os.nice(GUARD_NICE)
    unpin_child()
    said = sys.stdin.buffer.read()
    if said.endswith(DONE):
        return 0
    did = salvage(run_dir)
    print(
        f"tp-operator: the operator ended without finishing its run: {run_dir}: {', '.join(did)}",
        file=sys.stderr,
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(serve(Path(sys.argv[1])))


__all__ = ["DONE", "RunGuard", "mark_crashed", "repair_rrd", "salvage"]
