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
    later = threading.Thread(target=lambda: time.sleep(5), daemon=True)
    later.start()
    masks = {tid: sorted(os.sched_getaffinity(int(tid))) for tid in os.listdir("/proc/self/task")}
    helper = subprocess.run(
        [sys.executable, "-c",
         "import os; from tp_common import cpu; b = sorted(os.sched_getaffinity(0)); "
         "cpu.unpin_child(); print(b, sorted(os.sched_getaffinity(0)))"],
        capture_output=True, text=True, check=True,
    )
    print(json.dumps({"threads": list(masks.values()), "helper": helper.stdout.strip()}))
    """
)


@two_cpus
def test_every_thread_is_pinned_and_a_helper_gets_the_cpus_back() -> None:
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
    assert out["helper"] == f"[{target}] {CPUS}"


def test_unpin_child_without_a_pinned_parent_changes_nothing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv(cpu.ENV_BEFORE, raising=False)
    cpu.unpin_child()
    assert cpu.allowed() == CPUS
