"""Child processes end with the process that started them, however it ends.

``tp-launch`` starts the channel, the robot and the operator; the robot starts
its camera's renderer, the operator its predicted view's renderer and the
``run.mcap`` writer. A parent that is killed outright (SIGKILL, a crash) runs no
clean-up, and a child left running holds the run's port, its CPU and, for the
robot, a simulated robot nobody drives: the next ``tp-launch`` on that port
fails.

Each such child is started with :func:`die_with_parent` as its ``preexec_fn``:
the kernel sends it a signal (``PR_SET_PDEATHSIG``) the moment its parent ends,
SIGTERM by default so that it ends cleanly (the robot brakes, the operator
writes its figures). A process of a run so started also calls
:func:`end_after_parent` (``tp_common.cli.run_main`` does): if it has not ended
:data:`STOP_GRACE_S` after its parent, it ends itself with SIGKILL.

Two cautions, both Linux's. The signal comes when the *thread* that started
the child ends, not the process: start such children from a thread that lives
as long as the process (every site starts them from its main thread). And a
parent that ends between ``fork`` and ``prctl`` would send nothing: the child
checks, once the signal is armed, that its parent is still the one that
started it, and ends at once if not.
"""

from __future__ import annotations

import ctypes
import os
import select
import signal
import threading
import time
from collections.abc import Callable

#: How long a process of a run may take to end after its parent ended (s), as
#: long as ``tp-launch`` gives it after a Ctrl-C.
STOP_GRACE_S = 10.0
#: ``prctl`` options (linux/prctl.h).
_PR_SET_PDEATHSIG = 1
_PR_GET_PDEATHSIG = 2


def _prctl() -> Callable[..., int] | None:
    """libc's ``prctl``, or None where there is none."""
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


def die_with_parent(sig: int = signal.SIGTERM) -> Callable[[], None]:
    """A ``preexec_fn`` for :class:`subprocess.Popen`: the child gets ``sig``
    when the calling thread (its parent) ends.

    Everything it needs is bound here, in the parent: between ``fork`` and
    ``exec`` the child only calls ``prctl`` and ``getppid``.
    """
    parent = os.getpid()
    prctl = _prctl()

    def arm() -> None:
        if prctl is not None:
            prctl(_PR_SET_PDEATHSIG, sig, 0, 0, 0)
        if os.getppid() != parent:  # the parent ended before the signal was armed
            os.kill(os.getpid(), signal.SIGKILL)

    return arm


def death_signal() -> int:
    """The signal this process gets when its parent ends (0: none)."""
    prctl = _prctl()
    if prctl is None:
        return 0
    sig = ctypes.c_int(0)
    if prctl(_PR_GET_PDEATHSIG, ctypes.byref(sig), 0, 0, 0) != 0:
        return 0
    return sig.value


def end_after_parent(grace_s: float = STOP_GRACE_S) -> bool:
    """In a child started with :func:`die_with_parent`: end this process with
    SIGKILL if it still runs ``grace_s`` (s) after its parent ended (the
    parent's signal, SIGTERM, should have ended it cleanly by then). Whether
    it watches (only a child so started does: a process started from a shell
    outlives it, as a daemon should).

    A thread waits on a pidfd of the parent: no polling.
    """
    if death_signal() == 0:
        return False
    parent = os.getppid()
    try:
        pidfd = os.pidfd_open(parent)
    except (OSError, AttributeError):  # gone already, or no pidfd (Linux < 5.3)
        pidfd = -1
    if os.getppid() != parent:  # it ended meanwhile: the pidfd may be another's
        if pidfd >= 0:
            os.close(pidfd)
        pidfd = -1

    def watch() -> None:
        if pidfd >= 0:
            select.select([pidfd], [], [])
        else:
            while os.getppid() == parent:
                time.sleep(0.5)
        time.sleep(grace_s)
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, name="end-after-parent", daemon=True).start()
    return True


__all__ = ["STOP_GRACE_S", "death_signal", "die_with_parent", "end_after_parent"]
