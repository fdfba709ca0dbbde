"""What the benchmarks share: CPU time of real processes from ``/proc``, a
process's descendants, free loopback ports and a peer Zenoh session."""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

CLK_TCK = os.sysconf("SC_CLK_TCK")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    from tp_common.session import free_port as free

    return free()


def cpu_s(pid: int) -> float:
    """utime + stime of one process (s); 0 if it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    # After the command name: state is field 3; utime and stime are fields 14 and 15.
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def machine_s() -> tuple[float, float]:
    """Busy and stolen CPU time of the whole machine so far (s, summed over CPUs)."""
    fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    user, nice, system, _idle, _iowait, irq, softirq, steal = fields[:8]
    return (user + nice + system + irq + softirq) / CLK_TCK, steal / CLK_TCK


def descendants(pid: int) -> list[int]:
    """Every live descendant of ``pid`` (from the parent ids in /proc)."""
    parents: dict[int, list[int]] = defaultdict(list)
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        parents[ppid].append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def peer_session(endpoint: str):  # type: ignore[no-untyped-def]
    """A Zenoh peer session joined to the run at ``endpoint`` (multicast off).

    Zenoh is imported here: the benchmarks' worker processes import this module
    before they need it."""
    from tp_common.session import join

    return join(endpoint, "peer")
