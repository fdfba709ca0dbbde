"""The main job itself, measured: CPU, the operator's timing, braking, drops.

Runs the README's main job exactly as a user does (``tp-launch``, the default
configuration, from an empty working directory) and reads what the processes
themselves report:

* CPU per process (channel, remote, operator, and the renderer children the
  remote and operator start) and in total, children included, over the
  driving window (from "driving" to "the source is done"; start-up and the
  exit report are left out) and over the whole run;
* from the operator's own ``metrics.json``: the longest loop period, ticks
  caught up, and the pose-to-estimate latency p50, p99 and max;
* watchdog trips before the source ended (from the remote's log, timed by
  this script as the lines arrive), and commands dropped by the robot, by
  reason (its exit report);
* the channel's release error (its exit report);
* the channel's zero-delay overhead over a direct hop, with the main job's
  traffic: two probe processes of this script, one publishing 50 stamped
  messages a second both through the channel's (zero-delay) uplink and
  directly, the other receiving both; the overhead is each probe's
  difference between the two paths (and, for comparison, the difference of
  the two paths' percentiles);
* each CPU's own stalls: on each CPU, a process sleeping 1 ms again and
  again at the highest priority it may take (nice -20 as root); its longest
  oversleep is a stall no process kept to that CPU could have avoided (this
  VM's host deschedules a virtual CPU for tens of ms at times); the
  operator's longest period is reported with how much of it its CPU (or, not
  pinned, both CPUs at once) was stalled, and with the longest of its 16
  longest periods (``metrics.json`` ``loop.longest_periods``) in which its CPU
  was not stalled at all: the loop's own;
* the AS-EKF's and the EKF's RMSE in that run.

Three runs, in one invocation (the machine is shared and noisy, so the
baseline is measured beside the result):

1. ``main``: the main job as the README runs it;
2. ``busy``: the same with one busy-loop process competing for a core;
3. ``unpinned``: the main job with ``tp-launch --no-pin``: every process may
   run on any CPU, as before each kept to one (``--no-unpinned`` skips it);
4. ``legacy``: the baseline: the same with the rates of before issue 14
   (commands and odometry at 500 Hz, the operator waking on every pose)
   (``--no-legacy`` skips it).

Targets (issue 14): the whole loop at most 0.8 core; operator longest period
at most 30 ms and pose-to-estimate p99 at most 5 ms; no watchdog trip before
the source is done and no command dropped as out of order; zero-delay channel
overhead p99 at most 600 µs; with the competitor no watchdog trip and a
pose-to-estimate p99 at most 20 ms. Results go to
``benchmarks/results/system.json``.

    python benchmarks/system.py [--no-legacy] [--no-unpinned] [--no-busy] [--config FILE]

``--config FILE`` runs ``main`` and ``busy`` with that file (merged over the
default, as ``tp-launch --config`` does): what a configuration costs.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

# Run from anywhere without this folder shadowing a package.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)
sys.path.insert(0, str(Path(__file__).resolve().parent))  # for _proc alone
from _proc import cpu_s, descendants, peer_session

sys.path.pop(0)

import msgpack
import numpy as np

#: The main job's endpoint (config/default.toml) and robot.
ENDPOINT = "tcp/127.0.0.1:7447"
ROBOT = "tp/robot1"
#: Probe messages a second on each path.
PROBE_HZ = 50.0
#: How long the probes and stall detectors get to start before the job does (s).
PROBE_WARMUP_S = 3.0
#: A period stalled less than this is the loop's own (s).
STALL_FREE_S = 1e-3
#: How often the processes' CPU times are sampled (s).
SAMPLE_S = 0.25
#: The configuration of before issue 14 (the baseline run).
LEGACY_TOML = """\
[operator]
command_rate_hz = 500.0
fuse_interval_s = 0.0
[remote]
odom_rate_hz = 500.0
"""
RESULTS = Path(__file__).resolve().parent / "results" / "system.json"


def _role(cmdline: list[str], parent_role: str | None) -> str | None:
    """Which part of the run a process is: a child of a site is its renderer
    (or the operator's run.mcap writer); else from its command line."""
    joined = " ".join(cmdline)
    if parent_role in ("remote", "operator"):
        return f"{parent_role} {'recorder' if 'mcap_record' in joined else 'renderer'}"
    for module, role in (
        ("channel", "channel"),
        ("remote_site", "remote"),
        ("operator_site", "operator"),
    ):
        if f"-m {module}" in joined:
            return role
    return None


def _cmdline(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return []


def _ppid(pid: int) -> int:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return -1


class CpuSampler:
    """Samples the CPU time of every process below a launcher, by role."""

    def __init__(self, root: int) -> None:
        self.root = root
        self.roles: dict[int, str] = {}
        #: The CPU the operator keeps to (its ``--cpu``), if it does.
        self.operator_cpu: int | None = None
        #: (monotonic time, {pid: cpu s}) samples.
        self.samples: list[tuple[float, dict[int, float]]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            pids = descendants(self.root)
            for pid in sorted(pids):
                if pid not in self.roles:
                    cmd = _cmdline(pid)
                    role = _role(cmd, self.roles.get(_ppid(pid)))
                    if role is not None:
                        self.roles[pid] = role
                    if role == "operator" and "--cpu" in cmd:
                        self.operator_cpu = int(cmd[cmd.index("--cpu") + 1])
            now = time.monotonic()
            self.samples.append((now, {p: cpu_s(p) for p in self.roles if p in pids}))
            self._stop.wait(SAMPLE_S)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def _at(self, t: float) -> dict[int, float]:
        """Each process's CPU time at the last sample before ``t`` (a gone process
        keeps its last value)."""
        out: dict[int, float] = {}
        for ts, vals in self.samples:
            if ts > t:
                break
            out.update(vals)
        return out

    def cores(self, t0: float, t1: float) -> dict[str, float]:
        """CPU per role over [t0, t1] (cores: CPU s per wall s)."""
        a, b = self._at(t0), self._at(t1)
        wall = max(1e-9, t1 - t0)
        out: dict[str, float] = {}
        for pid, role in self.roles.items():
            out[role] = out.get(role, 0.0) + (b.get(pid, 0.0) - a.get(pid, 0.0)) / wall
        out["total"] = sum(out.values())
        return out


def probe_sender(go: Any, done: Any) -> None:
    """Publish stamped probes through the channel's uplink and directly."""
    s = peer_session(ENDPOINT)
    via = s.declare_publisher(f"{ROBOT}/operator/out/bench_probe")
    direct = s.declare_publisher("bench/system/direct")
    seq = -1
    while not done.is_set():
        stamp = time.time_ns()
        for p in (via, direct):
            p.put(msgpack.packb({"ver": 1, "seq": seq if go.is_set() else -1, "stamp_ns": stamp}))
        seq += 1 if go.is_set() else 0
        time.sleep(1.0 / PROBE_HZ)
    s.close()


def probe_receiver(go: Any, done: Any, out: Any) -> None:
    """Receive the probes; put {path: [(seq, one-way latency s)]} on ``out`` at the end."""
    s = peer_session(ENDPOINT)
    rows: dict[str, list[tuple[int, float]]] = {"via": [], "direct": []}

    def cb(path: str):  # type: ignore[no-untyped-def]
        def on(sample) -> None:  # type: ignore[no-untyped-def]
            now = time.time_ns()
            m = msgpack.unpackb(sample.payload.to_bytes())
            if m["seq"] >= 0:
                rows[path].append((m["seq"], (now - m["stamp_ns"]) * 1e-9))

        return on

    subs = [
        s.declare_subscriber(f"{ROBOT}/remote/in/bench_probe", cb("via")),
        s.declare_subscriber("bench/system/direct", cb("direct")),
    ]
    done.wait()
    time.sleep(0.2)
    for sub in subs:
        sub.undeclare()
    out.put(rows)
    s.close()


def stall_detector(cpu: int, go: Any, done: Any, out: Any) -> None:
    """The stalls of one CPU: on ``cpu`` alone, sleep 1 ms again and again at the
    highest priority this user may take, and put ``(cpu, result)`` on ``out``,
    of the time from ``go`` to ``done``:
    the oversleeps beyond 5 ms, with the longest, each as its
    ``time.monotonic()`` interval (the clock is the machine's: the operator's
    longest period is stamped with it too). A gap here is one no process kept to
    that CPU could avoid (the VM's host or the kernel held the CPU back)."""
    os.sched_setaffinity(0, {cpu})
    try:
        os.nice(-20)
    except OSError:
        pass
    last = time.monotonic()
    worst, gaps = 0.0, []
    while not done.is_set():
        time.sleep(0.001)
        now = time.monotonic()
        gap = now - last
        if go.is_set():
            worst = max(worst, gap)
            if gap > 0.005:
                gaps.append((last + 0.001, now))  # what was stalled beyond the sleep
        last = now
    out.put((cpu, {"longest_gap_ms": worst * 1e3, "gaps_over_5ms": len(gaps),
                   "gaps_over_20ms": sum(1 for a, b in gaps if b - a > 0.019),
                   "intervals": gaps}))  # fmt: skip


def _intersect(
    a: list[tuple[float, float]], b: list[tuple[float, float]]
) -> list[tuple[float, float]]:
    """The intervals in both ``a`` and ``b`` (each sorted, disjoint)."""
    out, i, j = [], 0, 0
    while i < len(a) and j < len(b):
        lo, hi = max(a[i][0], b[j][0]), min(a[i][1], b[j][1])
        if lo < hi:
            out.append((lo, hi))
        if a[i][1] < b[j][1]:
            i += 1
        else:
            j += 1
    return out


def stalled_within(intervals: list[tuple[float, float]], t0: float, t1: float) -> float:
    """How long (s) the stall ``intervals`` cover of ``[t0, t1]`` (monotonic s)."""
    return sum(max(0.0, min(b, t1) - max(a, t0)) for a, b in intervals)


def _busy() -> None:  # pragma: no cover - a competitor, killed from outside
    while True:
        pass


def _tp_launch() -> list[str]:
    exe = Path(sys.executable).with_name("tp-launch")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("tp-launch")
    if found is None:
        raise SystemExit("tp-launch not found: install the project (pip install -e .)")
    return [found]


def run_once(
    name: str, workdir: Path, extra_toml: str | None, busy: bool, pin: bool = True
) -> dict[str, Any]:
    """One main job (``tp-launch``, with ``--no-pin`` unless ``pin``); what it measured."""
    workdir.mkdir(parents=True)
    argv = _tp_launch() + ([] if pin else ["--no-pin"])
    if extra_toml is not None:
        (workdir / "run.toml").write_text(extra_toml)
        argv += ["--config", "run.toml"]
    ctx = mp.get_context("spawn")
    competitor = ctx.Process(target=_busy, daemon=True) if busy else None
    if competitor is not None:
        competitor.start()
    go, done = ctx.Event(), ctx.Event()
    q: Any = ctx.Queue()
    stalls_q: Any = ctx.Queue()
    cpus = sorted(os.sched_getaffinity(0))
    detectors = [
        ctx.Process(target=stall_detector, args=(c, go, done, stalls_q), daemon=True) for c in cpus
    ]
    probes = [
        ctx.Process(target=probe_receiver, args=(go, done, q)),
        ctx.Process(target=probe_sender, args=(go, done)),
    ]
    # Started (and their imports done) before the job: starting four Python
    # processes once it drives would take the CPUs from it for a second.
    for p in (*probes, *detectors):
        p.start()
    time.sleep(PROBE_WARMUP_S)
    t_start = time.monotonic()
    proc = subprocess.Popen(
        argv, cwd=workdir, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1
    )
    sampler = CpuSampler(proc.pid)
    lines: list[tuple[float, str]] = []
    t_drive = t_done = None
    assert proc.stdout is not None
    for line in proc.stdout:
        now = time.monotonic()
        lines.append((now, line.rstrip("\n")))
        if t_drive is None and "driving with the" in line:
            t_drive = now
            go.set()
        if t_done is None and "source is done" in line:
            t_done = now
            done.set()
    rc = proc.wait()
    t_end = time.monotonic()
    sampler.stop()
    done.set()
    probe_rows = q.get(timeout=30)
    per_cpu = dict(stalls_q.get(timeout=30) for _ in cpus)
    for p in (*probes, *detectors):
        p.join(10)
    if competitor is not None:
        competitor.kill()
        competitor.join()
    text = "\n".join(line for _, line in lines)
    (workdir / "launch.log").write_text(
        "".join(f"{t - t_start:9.3f} {line}\n" for t, line in lines)
    )  # what the run printed, timed from its start
    if rc != 0 or t_drive is None or t_done is None:
        print(text[-4000:], file=sys.stderr)
        raise SystemExit(f"{name}: the main job failed (exit {rc})")
    result = _measure(name, workdir, lines, sampler, probe_rows, (t_start, t_drive, t_done, t_end))
    intervals = {c: r.pop("intervals") for c, r in per_cpu.items()}
    result["cpu_stalls"] = {str(c): r for c, r in per_cpu.items()}
    whole: list[tuple[float, float]] | None = None
    for c in cpus:
        whole = intervals.get(c, []) if whole is None else _intersect(whole, intervals.get(c, []))
    op = result["operator"]
    end = op.pop("longest_period_end_monotonic_s", 0.0)
    op_cpu = sampler.operator_cpu
    op["cpu"] = op_cpu
    # The operator's longest period, and how much of it its CPU (when it keeps
    # to one) or the whole machine was stalled for: what the operator could not
    # have avoided.
    stalls = intervals.get(op_cpu, []) if op_cpu is not None else (whole or [])
    op["longest_period_stall_ms"] = (
        stalled_within(stalls, end - op["longest_period_ms"] * 1e-3, end) * 1e3 if end else None
    )
    # The loop's own longest: the longest period none of which was stalled
    # (None when every period kept was).
    op["longest_unstalled_period_ms"] = next(
        (
            ms
            for ms, end_s in op.pop("longest_periods")
            if stalled_within(stalls, end_s - ms * 1e-3, end_s) < STALL_FREE_S
        ),
        None,
    )
    return result


def _pct(x: list[float] | np.ndarray, q: float) -> float:
    return float(np.percentile(np.asarray(x), q)) if len(x) else float("nan")


def _measure(
    name: str,
    workdir: Path,
    lines: list[tuple[float, str]],
    sampler: CpuSampler,
    probe: dict[str, list[float]],
    times: tuple[float, float, float, float],
) -> dict[str, Any]:
    t_start, t_drive, t_done, t_end = times
    text = "\n".join(line for _, line in lines)
    m = re.search(r"^metrics:\s+(\S+)", text, re.M)
    if m is None:
        raise SystemExit(f"{name}: no metrics.json in the output")
    metrics = json.loads((workdir / m.group(1)).read_text())
    trips_before = sum(
        1 for t, line in lines if "watchdog: no valid command" in line and t < t_done
    )
    dropped: dict[str, int] = {}
    d = re.search(r"tp-remote: dropped commands: (\{.*\})", text)
    if d is not None:
        dropped = json.loads(d.group(1).replace("'", '"'))
    release = {
        g[0]: {"p50_us": float(g[1]), "p99_us": float(g[2])}
        for g in re.findall(r"tp-channel: (\w+): .*release error p50 (\d+) µs p99 (\d+) µs", text)
    }
    # Each probe went both ways at one instant: the overhead of each is its own
    # difference (what both paths suffered alike, a stalled receiver, cancels).
    via_by_seq, direct_by_seq = dict(probe["via"]), dict(probe["direct"])
    both = sorted(via_by_seq.keys() & direct_by_seq.keys())
    paired = np.array([via_by_seq[k] - direct_by_seq[k] for k in both])
    via, direct = np.array(list(via_by_seq.values())), np.array(list(direct_by_seq.values()))
    overhead: dict[str, Any] = {
        "probes": [len(via), len(direct)],
        "paired_p50_us": _pct(paired, 50) * 1e6,
        "paired_p99_us": _pct(paired, 99) * 1e6,
        "direct_p50_us": _pct(direct, 50) * 1e6,
        "direct_p99_us": _pct(direct, 99) * 1e6,
        "channel_p50_us": _pct(via, 50) * 1e6,
        "channel_p99_us": _pct(via, 99) * 1e6,
    }
    overhead["overhead_p50_us"] = overhead["channel_p50_us"] - overhead["direct_p50_us"]
    overhead["overhead_p99_us"] = overhead["channel_p99_us"] - overhead["direct_p99_us"]
    rmse = {k: v.get("rmse_mm") for k, v in metrics["metrics"].items()}
    return {
        "name": name,
        "cpu_driving_cores": sampler.cores(t_drive + 2.0, t_done),
        "cpu_whole_run_cores": sampler.cores(t_start, t_end),
        "driving_s": t_done - t_drive,
        "operator": {
            "longest_period_ms": metrics["loop"]["longest_period_ms"],
            "longest_period_end_monotonic_s": metrics["loop"].get(
                "longest_period_end_monotonic_s", 0.0
            ),
            "longest_periods": metrics["loop"].get("longest_periods", []),
            "ticks_caught_up": metrics["loop"]["ticks_caught_up"],
            "pose_to_estimate_ms": metrics["pose_to_estimate_latency_ms"],
        },
        "watchdog_trips_before_done": trips_before,
        "commands_dropped": dropped,
        "channel_release_error": release,
        "channel_overhead": overhead,
        "rmse_mm": rmse,
    }


def _fmt(r: dict[str, Any], base: dict[str, Any] | None) -> str:
    cpu = r["cpu_driving_cores"]
    op = r["operator"]
    lat = op["pose_to_estimate_ms"]
    ov = r["channel_overhead"]
    rel = r["channel_release_error"]

    def ratio(path: tuple[str, ...]) -> str:
        if base is None:
            return ""
        a: Any = r
        b: Any = base
        for k in path:
            a, b = a[k], b[k]
        return f"  ({a / b:.2f}x {base['name']})" if b else ""

    roles = ", ".join(f"{k} {v:.2f}" for k, v in sorted(cpu.items()) if k != "total")
    where = "the whole machine" if op.get("cpu") is None else f"its CPU ({op['cpu']})"
    lines = [
        f"== {r['name']} ({r['driving_s']:.0f} s driving)",
        f"CPU while driving: total {cpu['total']:.2f} cores{ratio(('cpu_driving_cores', 'total'))}"
        f" [{roles}]; whole run {r['cpu_whole_run_cores']['total']:.2f}",
        f"operator: longest period {op['longest_period_ms']:.1f} ms"
        f"{ratio(('operator', 'longest_period_ms'))}"
        + (
            f" ({where} stalled {stall:.1f} ms of it)"
            if (stall := op.get("longest_period_stall_ms")) is not None
            else ""
        )
        + f"; the longest {where} was not stalled in: "
        + (f"{own:.1f} ms" if (own := op.get("longest_unstalled_period_ms")) is not None else "-")
        + f"; ticks caught up {op['ticks_caught_up']}",
        "the CPUs' own stalls (a 1 ms sleeper at top priority on each): "
        + "; ".join(
            f"CPU {c}: longest {st['longest_gap_ms']:.1f} ms, {st['gaps_over_5ms']} over 5 ms, "
            f"{st['gaps_over_20ms']} over 20 ms"
            for c, st in r["cpu_stalls"].items()
        ),
        f"pose-to-estimate: p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms"
        f"{ratio(('operator', 'pose_to_estimate_ms', 'p99'))}, max {lat['max']:.1f} ms"
        f" ({lat['n']} poses)",
        f"watchdog trips before the source was done: {r['watchdog_trips_before_done']}; "
        f"commands dropped: {r['commands_dropped'] or 'none'}",
        "channel release error: "
        + ", ".join(
            f"{k} p50 {v['p50_us']:.0f} µs p99 {v['p99_us']:.0f} µs" for k, v in rel.items()
        ),
        f"channel zero-delay overhead over a direct hop, probe by probe: p50 "
        f"{ov['paired_p50_us']:.0f} µs, p99 {ov['paired_p99_us']:.0f} µs (difference of the "
        f"percentiles: p50 {ov['overhead_p50_us']:.0f} µs, p99 {ov['overhead_p99_us']:.0f} µs; "
        f"direct p50 {ov['direct_p50_us']:.0f} µs p99 {ov['direct_p99_us']:.0f} µs; "
        f"{ov['probes'][0]} probes)",
        "RMSE: " + ", ".join(f"{k} {v:.2f} mm" for k, v in r["rmse_mm"].items() if v is not None),
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-legacy", action="store_true", help="skip the baseline run")
    parser.add_argument("--no-busy", action="store_true", help="skip the run with a competitor")
    parser.add_argument(
        "--no-unpinned", action="store_true", help="skip the run with tp-launch --no-pin"
    )
    parser.add_argument("--config", metavar="FILE", help="a run configuration for main and busy")
    args = parser.parse_args()
    mine = Path(args.config).read_text() if args.config else None
    tmp = Path(tempfile.mkdtemp(prefix="tp-system-"))
    print(f"machine: {os.cpu_count()} CPUs; runs in {tmp}", flush=True)
    plan: list[tuple[str, str | None, bool, bool]] = [("main", mine, False, True)]
    if not args.no_busy:
        plan.append(("busy", mine, True, True))
    if not args.no_unpinned:
        plan.append(("unpinned", mine, False, False))
    if not args.no_legacy:
        plan.append(("legacy", LEGACY_TOML, False, True))
    results: dict[str, dict[str, Any]] = {}
    for name, toml, busy, pin in plan:
        results[name] = run_once(name, tmp / name, toml, busy, pin)
        base = results.get("legacy") if name != "legacy" else None
        print(_fmt(results[name], base), flush=True)
    for against in ("unpinned", "legacy"):
        if against in results:
            print(f"\n(ratios against {against}, measured in this invocation)")
            for name in results:
                if name not in (against, "legacy"):
                    print(_fmt(results[name], results[against]), flush=True)
    RESULTS.parent.mkdir(exist_ok=True)
    from tp_common import jsonio

    RESULTS.write_text(jsonio.dumps(results, indent=2))
    print(f"results: {RESULTS}")


if __name__ == "__main__":
    main()
