"""Where the real processes run: ``--cpu`` pins every thread, the helpers they
start get every CPU back, and ``tp-launch`` pins the three as planned."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from test_loop import _config

from tp_common import cpu

CPUS = cpu.allowed()
two_cpus = pytest.mark.skipif(len(CPUS) < 2, reason="needs two CPUs to pin one")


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


def _threads_cpus(pid: int) -> set[tuple[int, ...]]:
    """The CPU sets of every thread of process ``pid``."""
    out = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out.add(tuple(sorted(os.sched_getaffinity(int(tid)))))
        except OSError:  # the thread ended
            pass
    return out


def _children(pid: int) -> list[int]:
    kids = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(d))
    return kids


def _module(pid: int) -> str:
    argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    return argv[argv.index(b"-m") + 1].decode() if b"-m" in argv else ""


def _placement(tmp_path: Path, endpoint: str, *flags: str) -> dict[str, set[tuple[int, ...]]]:
    """Run tp-launch with ``flags`` until the three and their helpers are up:
    the CPU sets of each process's threads, by module."""
    p = subprocess.Popen(
        [sys.executable, "-m", "tp_common.launch", "--config",
         str(_config(tmp_path, endpoint, legs=4)), *flags],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    wanted = {"channel", "remote_site", "operator_site", "remote_site.camera",
              "tp_common.model.render", "operator_site.mcap_record"}  # fmt: skip
    seen: dict[str, set[tuple[int, ...]]] = {}
    try:
        deadline = time.monotonic() + 60
        settled = 0  # samples since every process was up (a helper unpins itself)
        while time.monotonic() < deadline and settled < 3:
            time.sleep(0.5)
            settled += wanted <= seen.keys()
            for site in _children(p.pid):
                for pid in (site, *_children(site)):
                    try:
                        seen[_module(pid)] = _threads_cpus(pid)
                    except OSError:
                        pass
    finally:
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    assert wanted <= seen.keys(), seen
    return seen


@two_cpus
def test_the_launcher_keeps_the_operator_on_one_cpu_and_channel_and_robot_on_another(
    tmp_path: Path, endpoint: str
) -> None:
    seen = _placement(tmp_path, endpoint)
    assert seen["operator_site"] == {(CPUS[0],)}
    assert seen["channel"] == {(CPUS[-1],)}
    assert seen["remote_site"] == {(CPUS[-1],)}
    # The renderers and the recorder run wherever a CPU is free.
    for helper in ("remote_site.camera", "tp_common.model.render", "operator_site.mcap_record"):
        assert seen[helper] == {tuple(CPUS)}, helper


@two_cpus
def test_no_pin_lets_every_process_run_anywhere(tmp_path: Path, endpoint: str) -> None:
    seen = _placement(tmp_path, endpoint, "--no-pin")
    assert all(sets == {tuple(CPUS)} for sets in seen.values()), seen
