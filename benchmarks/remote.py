"""CPU share and loop timing of the real ``tp-remote`` process.

Starts ``python -m remote_site --config FILE`` on a free loopback port, with this
benchmark listening on that endpoint in the channel's place and subscribed to
everything the robot publishes (so every topic is really serialised and sent, as
when the channel forwards it), lets it run for ``--duration-s`` (default 20 s)
after a warm-up, stops it with SIGINT and prints:

* the robot's CPU share over the measured window, from ``/proc/<pid>/stat``
  (utime + stime over wall time, in % of one core), for the robot's main process
  (its loop and Zenoh's threads) and for its children (the camera renderer);
* the rate and size of every topic as received;
* the loop's own summary line (period error p50/p99 over the whole run) and the
  per-second loop statistics it published on ``remote/out/stats`` (the worst
  second's p99 and the mean time per step of each section of the loop).

Targets (2-core development machine): at most 30 % of one core in total, and a
p99 period error of at most 0.5 ms, with pose, truth and odometry at 500 Hz and
the camera at 10 Hz.

    python benchmarks/remote.py [--duration-s 20] [--odom-rate-hz 500] [--camera-rate-hz 10]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

# Run from anywhere without this folder shadowing a package (channel, estimator)
# or the standard library (operator); the folder is on the path only for _proc.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)
sys.path.insert(0, str(Path(__file__).resolve().parent))  # for _proc alone
from _proc import cpu_s as _cpu_s
from _proc import descendants as _descendants
from _proc import free_port as _free_port
from _proc import machine_s as _machine_s

sys.path.pop(0)

import msgpack
import numpy as np
import zenoh

#: Time given to the robot to start and settle before the window opens (s).
WARMUP_S = 3.0


class Probe:
    """Counts every sample under the robot's root, by topic, and keeps the stats."""

    def __init__(self, session: zenoh.Session, root: str) -> None:
        self._root = root
        self._lock = threading.Lock()
        self.counting = False
        self.counts: dict[str, int] = defaultdict(int)
        self.bytes: dict[str, int] = defaultdict(int)
        self.stats: list[dict[str, object]] = []
        self.first = threading.Event()
        self._sub = session.declare_subscriber(f"{root}/**", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        topic = str(sample.key_expr)[len(self._root) + 1 :]
        payload = sample.payload.to_bytes()
        self.first.set()
        with self._lock:
            if not self.counting:
                return
            self.counts[topic] += 1
            self.bytes[topic] += len(payload)
            if topic == "remote/out/stats":
                self.stats.append(msgpack.unpackb(payload))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=20.0, help="measured window (s)")
    parser.add_argument("--odom-rate-hz", type=float, default=500.0, help="0: off")
    parser.add_argument("--camera-rate-hz", type=float, default=10.0, help="0: off")
    args = parser.parse_args()

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "bench.toml"
        # The rates are spelled out so that the benchmark keeps measuring the same
        # load if the defaults change.
        cfg.write_text(
            f'[zenoh]\nendpoint = "{endpoint}"\n[remote]\nrate_hz = 500.0\n'
            f"odom_rate_hz = {args.odom_rate_hz}\ncamera_rate_hz = {args.camera_rate_hz}\n"
        )
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
        session = zenoh.open(conf)
        probe = Probe(session, "tp/robot1")
        proc = subprocess.Popen(
            [sys.executable, "-m", "remote_site", "--config", str(cfg)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            deadline = time.monotonic() + 30.0
            while not probe.first.wait(0.1):
                if proc.poll() is not None or time.monotonic() > deadline:
                    proc.kill()
                    _, err = proc.communicate()
                    raise SystemExit(f"benchmark: the robot published nothing:\n{err}")
            time.sleep(WARMUP_S)
            pids = [proc.pid, *_descendants(proc.pid)]
            cpu0 = {pid: _cpu_s(pid) for pid in pids}
            me0, (busy0, steal0) = _cpu_s(os.getpid()), _machine_s()
            t0 = time.monotonic()
            with probe._lock:
                probe.counting = True
            time.sleep(args.duration_s)
            with probe._lock:
                probe.counting = False
            wall = time.monotonic() - t0
            cpu1 = {pid: _cpu_s(pid) for pid in pids}
            me1, (busy1, steal1) = _cpu_s(os.getpid()), _machine_s()
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            session.close()

    print(f"tp-remote benchmark: {wall:.1f} s window after {WARMUP_S:.0f} s warm-up, "
          f"{os.cpu_count()} CPUs")  # fmt: skip
    main_share = (cpu1[proc.pid] - cpu0[proc.pid]) / wall * 100.0
    child_share = sum(cpu1[p] - cpu0[p] for p in pids[1:]) / wall * 100.0
    total = main_share + child_share
    print(f"CPU: main process {main_share:.1f} %, children ({len(pids) - 1}) "
          f"{child_share:.1f} %, total {total:.1f} % of one core (target <= 30 %)")  # fmt: skip
    # What else ran meanwhile: this benchmark (the subscriber in the channel's
    # place) and anything else on the machine compete with the robot for the cores.
    mine = (me1 - me0) / wall * 100.0
    others = (busy1 - busy0) / wall * 100.0 - total - mine
    print(f"meanwhile: this benchmark {mine:.1f} %, other processes {max(others, 0.0):.1f} %, "
          f"stolen by the hypervisor {(steal1 - steal0) / wall * 100.0:.1f} % of one core")  # fmt: skip
    print("topics received:")
    for topic in sorted(probe.counts):
        n = probe.counts[topic]
        print(f"  {topic:28s} {n / wall:8.1f} Hz  {probe.bytes[topic] / n:9.0f} B/msg")
    summary = [line for line in out.splitlines() if line.startswith("tp-remote:")]
    print("robot's exit summary:")
    for line in summary:
        print(f"  {line}")
    m = re.search(r"period error p50 ([\d.]+) ms p99 ([\d.]+) ms", out)
    if m:
        p99 = float(m.group(2))
        verdict = "met" if p99 <= 0.5 and total <= 30.0 else "MISSED"
        print(f"period error p50 {m.group(1)} ms, p99 {p99} ms (target <= 0.5 ms); "
              f"targets {verdict}")  # fmt: skip
    if probe.stats:
        worst = max(float(s["period_p99_ms"]) for s in probe.stats)  # type: ignore[arg-type]
        print(f"per-second stats ({len(probe.stats)} s): worst second's p99 {worst:.3f} ms")
        sections = probe.stats[-1].get("section_us", {})
        if isinstance(sections, dict):
            means = {
                k: float(np.mean([s["section_us"][k] for s in probe.stats]))  # type: ignore[index]
                for k in sections
            }
            cost = ", ".join(
                f"{k} {v:.1f}" for k, v in sorted(means.items(), key=lambda kv: -kv[1])
            )
            print(f"mean time per step by section (µs): {cost}")
    if proc.returncode != 0:
        print(f"tp-remote exited with {proc.returncode}:\n{err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
