"""Keeping a process on one CPU (``--cpu``), as tp-launch does, and its helpers off it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from tp_common import cpu

CPUS = cpu.allowed()
two_cpus = pytest.mark.skipif(len(CPUS) < 2, reason="needs two CPUs to pin one")


def test_one_cpu_is_not_pinned() -> None:
    assert cpu.plan(["channel", "remote", "operator"], [3]) == {}


def test_the_operator_keeps_to_one_cpu_and_the_channel_and_the_robot_to_another() -> None:
    names = ["channel", "remote", "operator"]
    assert cpu.plan(names, [0, 1]) == {"operator": 0, "channel": 1, "remote": 1}
    assert cpu.plan(names, [2, 5, 7]) == {"operator": 2, "channel": 7, "remote": 7}


def test_a_cpu_this_process_may_not_use_is_refused_in_one_line() -> None:
    bad = max(CPUS) + 1
    with pytest.raises(cpu.CpuError, match=rf"^--cpu {bad}: not one of this process's CPUs"):
        cpu.pin(bad)
    assert cpu.allowed() == CPUS  # nothing changed


def test_a_bad_cpu_flag_exits_with_status_2_naming_it() -> None:
    bad = max(CPUS) + 1
    r = subprocess.run(
        [sys.executable, "-m", "remote_site", "--cpu", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"tp-remote: --cpu {bad}: "), r.stderr


CHILD = textwrap.dedent(
    """
    import json, os, subprocess, sys, threading, time
    from tp_common import cpu

    started = threading.Event()
    t = threading.Thread(target=lambda: (started.set(), time.sleep(5)), daemon=True)
    t.start()  # a thread that exists before the pin, as BLAS's do
    started.wait()
    cpu.pin(int(sys.argv[1]))
    sliced = cpu.short_slices()
    later = threading.Thread(target=lambda: time.sleep(5), daemon=True)
    later.start()

    def slice_ns(tid):
        for line in open(f"/proc/self/task/{tid}/sched"):
            if line.startswith("se.slice"):
                return int(line.split(":")[1])
        return None

    tids = os.listdir("/proc/self/task")
    helper = subprocess.run(
        [sys.executable, "-c",
         "import os; from tp_common import cpu; b = sorted(os.sched_getaffinity(0)); "
         "cpu.unpin_child(); "
         "s = [l for l in open('/proc/self/sched') if l.startswith('se.slice')]; "
         "print(b, sorted(os.sched_getaffinity(0)), int(s[0].split(':')[1]) if s else None)"],
        capture_output=True, text=True, check=True,
    )
    print(json.dumps({
        "threads": [sorted(os.sched_getaffinity(int(t))) for t in tids],
        "slices": [slice_ns(t) for t in tids], "sliced": sliced,
        "helper": helper.stdout.split(),
    }))
    """
)


@two_cpus
def test_every_thread_is_pinned_and_sliced_and_a_helper_gets_both_back() -> None:
    target = CPUS[-1]
    env = {k: v for k, v in os.environ.items() if k != cpu.ENV_BEFORE}
    r = subprocess.run(
        [sys.executable, "-c", CHILD, str(target)],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        check=True,
    )
    out = json.loads(r.stdout)
    assert len(out["threads"]) >= 3  # main, the earlier thread, the later one
    assert all(mask == [target] for mask in out["threads"]), out
    # The helper started pinned (inherited) and took back the parent's CPUs.
    assert " ".join(out["helper"]).startswith(f"[{target}] {CPUS}"), out
    if out["sliced"]:  # a kernel that takes custom slices (Linux 6.6+)
        short = round(cpu.SLICE_S * 1e9)
        # Every thread, the one started after too, has the short slice ...
        assert all(s == short for s in out["slices"]), out
        # ... and the helper is back on the scheduler's default.
        assert int(out["helper"][-1]) != short, out


def test_unpin_child_without_a_pinned_parent_changes_nothing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv(cpu.ENV_BEFORE, raising=False)
    cpu.unpin_child()
    assert cpu.allowed() == CPUS
