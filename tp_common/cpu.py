"""Where and how the scheduler runs a run's processes: one CPU each (``--cpu N``),
short time slices.

**One CPU.** A message crossing one of our processes changes threads several
times (Zenoh's receiving thread runs the Python callback, which hands it to the
loop's thread, which hands the reply to Zenoh's sending thread). When those
threads sit on different CPUs, every hand-off is a wake-up across CPUs: an
inter-processor interrupt, which on a virtual machine is a VM exit. On the
2-core development VM, ``benchmarks/system.py`` measured the main job at 0.76
cores pinned against 0.85 unpinned in one invocation (the channel 0.12 against
0.16, the operator 0.31 against 0.35), and the channel's zero-delay overhead
p99 at 436 µs against 465 µs. ``tp-launch`` pins by default (:func:`plan`:
the operator on one CPU, the channel and the robot on another) when it may use
two or more CPUs; ``tp-launch --no-pin`` lets them roam. The helper processes
the sites start (the renderers, the recorder) are not held to a CPU: they run
at the lowest priority wherever one is free (:func:`unpin_child`).

**Short slices.** Every thread of a run's processes asks the scheduler (Linux
6.6+, EEVDF; no privilege needed) for a time slice of :data:`SLICE_S` instead
of its default of a few ms: a loop that wakes on a CPU where a busy process
runs then preempts it at once instead of waiting for its slice to end.
``benchmarks/slices.py``: a 2 ms sleeper beside a busy loop woke up p99.9
0.30 ms late with the short slice against 3.0 ms with the default one.
"""

from __future__ import annotations

import ctypes
import functools
import os
import platform
import struct
from collections.abc import Sequence

#: The CPUs a process could use before it was pinned, for its children (a
#: comma-separated list in the environment, which children inherit).
ENV_BEFORE = "TP_CPUS_BEFORE_PIN"


#: The time slice each thread of a run's processes asks the scheduler for (s).
SLICE_S = 0.3e-3
#: ``sched_setattr``'s syscall number, by machine (Linux).
_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274}
#: ``SCHED_FLAG_KEEP_POLICY``: the thread keeps its policy (SCHED_IDLE stays idle).
_KEEP_POLICY = 0x08


class CpuError(ValueError):
    """A CPU this process may not use; ``str()`` is one line."""


def allowed() -> list[int]:
    """The CPUs this process may run on, in order."""
    return sorted(os.sched_getaffinity(0))


def pin(cpu: int) -> None:
    """Keep every thread of this process, and those it starts later, on ``cpu``.

    Raises
    ------
    CpuError
        ``cpu`` is not one this process may use.
    """
    cpus = allowed()
    if cpu not in cpus:
        listed = ", ".join(str(c) for c in cpus)
        raise CpuError(f"--cpu {cpu}: not one of this process's CPUs ({listed})")
    os.environ.setdefault(ENV_BEFORE, ",".join(str(c) for c in cpus))
    # Threads started before this (BLAS's, at numpy's import) each have their own mask.
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), {cpu})
        except (OSError, ValueError):  # the thread has ended
            pass


def set_slice(slice_s: float, tid: int = 0) -> bool:
    """Ask the scheduler for a time slice of ``slice_s`` (0: its default) for
    thread ``tid`` (0: the calling one), which the threads it starts later
    inherit; whether it took it (Linux 6.6+, EEVDF; no privilege needed).

    A thread with a short slice gets an early deadline when it wakes, so it
    preempts a thread in the middle of a long slice at once instead of waiting
    for that slice to end.
    """
    number = _SCHED_SETATTR.get(platform.machine())
    if number is None:
        return False
    # struct sched_attr: size, policy, flags, nice (kept), priority, runtime
    # (the slice, ns), deadline, period, util_min, util_max.
    attr = struct.pack("=IIQiIQQQII", 56, 0, _KEEP_POLICY, os.getpriority(os.PRIO_PROCESS, tid),
                       0, round(slice_s * 1e9), 0, 0, 0, 0)  # fmt: skip
    try:
        return int(_libc().syscall(number, tid, ctypes.create_string_buffer(attr), 0)) == 0
    except (OSError, AttributeError):
        return False


@functools.cache
def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def short_slices() -> bool:
    """Give every thread of this process the short slice :data:`SLICE_S`; whether
    the scheduler took it."""
    ok = False
    for tid in os.listdir("/proc/self/task"):
        ok = set_slice(SLICE_S, int(tid)) or ok
    return ok


def unpin_child() -> None:
    """In a helper process started by a pinned one: every thread back on the
    scheduler's default slice and on the CPUs the parent could use before it was
    pinned (a no-op when it was not)."""
    before = os.environ.get(ENV_BEFORE)
    cpus = {int(c) for c in before.split(",")} if before else None
    for tid in os.listdir("/proc/self/task"):
        set_slice(0.0, int(tid))
        if cpus is not None:
            try:
                os.sched_setaffinity(int(tid), cpus)
            except (OSError, ValueError):  # ended, or CPUs gone since: keep the parent's
                pass


def plan(names: Sequence[str], cpus: Sequence[int]) -> dict[str, int]:
    """The CPU each process of a one-host run keeps to, from ``names`` (channel,
    remote, operator) and the CPUs ``cpus`` the launcher may use; empty (no
    pinning) with fewer than two.

    The operator, the busiest, keeps to the first CPU; the channel and the robot
    share the last one (on two CPUs, the other one).
    """
    if len(cpus) < 2:
        return {}
    out = {n: cpus[-1] for n in names if n in ("channel", "remote")}
    if "operator" in names:
        out["operator"] = cpus[0]
    return out


__all__ = ["ENV_BEFORE", "CpuError", "allowed", "pin", "plan", "unpin_child"]
