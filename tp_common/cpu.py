"""Keeping each process of a run on one CPU of its own (``--cpu N``).

A message crossing one of our processes changes threads several times (Zenoh's
receiving thread runs the Python callback, which hands it to the loop's thread,
which hands the reply to Zenoh's sending thread). When those threads sit on
different CPUs, every hand-off is a wake-up across CPUs: an inter-processor
interrupt, which on a virtual machine is a VM exit. Measured on the 2-core
development VM, running the main job: keeping each process's threads on one CPU
cut the three processes' CPU from 0.65 to 0.55 cores, the channel's by a third
(``benchmarks/system.py --no-pin`` measures it without).

``tp-launch`` does it by default (:func:`plan`): the operator on one CPU, the
channel and the robot on another, when it may use two or more. The helper
processes the sites start (the renderers, the recorder) are not held to a CPU:
they run at the lowest priority wherever a CPU is free (:func:`unpin_child`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

#: The CPUs a process could use before it was pinned, for its children (a
#: comma-separated list in the environment, which children inherit).
ENV_BEFORE = "TP_CPUS_BEFORE_PIN"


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
        raise CpuError(f"--cpu {cpu}: not one of this process's CPUs ({_ranges(cpus)})")
    os.environ.setdefault(ENV_BEFORE, ",".join(str(c) for c in cpus))
    # Threads started before this (BLAS's, at numpy's import) each have their own mask.
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), {cpu})
        except (OSError, ValueError):  # the thread has ended
            pass


def unpin_child() -> None:
    """In a helper process started by a pinned one: run on the CPUs the parent
    could use before it was pinned (a no-op when it was not)."""
    before = os.environ.get(ENV_BEFORE)
    if not before:
        return
    try:
        os.sched_setaffinity(0, {int(c) for c in before.split(",")})
    except (OSError, ValueError):  # CPUs gone since (hotplug, cgroup change): keep the parent's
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


def _ranges(cpus: Sequence[int]) -> str:
    return ", ".join(str(c) for c in cpus)


__all__ = ["ENV_BEFORE", "CpuError", "allowed", "pin", "plan", "unpin_child"]
