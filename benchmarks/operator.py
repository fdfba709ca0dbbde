"""CPU share and pose-to-estimate latency of the real ``tp-operator`` process.

Starts ``python -m operator_site`` on a free loopback port, with this benchmark
in the place of the channel and the robot: a small unicycle robot that obeys the
operator's commands 0.1 s late and publishes its pose at 500 Hz with a stamp
0.1 s old (the delayed downlink), its truth, a liveliness token and 10 Hz
camera frames, so the operator runs exactly as in a live run: the AS-EKF at
N = 150 (with the EKF and the delayed display), the round-trip compensation,
the rerun display at 30 Hz, the predicted view and the view error.

Three runs in one invocation, so the ratios are measured under the same load:

* ``baseline``: only the delayed display (``measured``), no predicted view;
* ``asekf``: the target's case: ``measured`` and ``asekf`` at N = 150, views on;
* ``asekf+ekf``: the same with the EKF baseline as well (the default
  live comparison).

Printed per run: the operator's CPU share over the measured window (its main
process, and its children: the renderer and run.mcap's writer), and the time
from a pose's arrival (in the subscriber callback) to the estimate that
includes it (p50, p99, from the operator's own metrics.json). Targets (2-core
machine): at most 40 % of one core for the operator process, p99 at most 2 ms.

With ``--mcap``, instead: the target's case with ``run.mcap`` off and on
(``[operator.record] mcap``), three times each, alternated, so that its cost is
measured under the same load.

    python benchmarks/operator.py [--duration-s 20] [--mcap]
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

# Run from anywhere without this folder shadowing a package (channel, estimator)
# or the standard library (operator); the folder is on the path only for _proc.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)
sys.path.insert(0, str(Path(__file__).resolve().parent))  # for _proc alone
from _proc import cpu_s, descendants, free_port

sys.path.pop(0)

import numpy as np
import zenoh

from tp_common.wire import (
    CameraFrame,
    Keys,
    Pose,
    WireError,
    decode_cmd_vel,
    encode_camera,
    encode_pose,
)

DELAY_S = 0.1
RATE_HZ = 500.0
#: Time given to the operator to start and settle before the window opens (s).
WARMUP_S = 4.0


class FakeRobot:
    """A unicycle that applies the operator's commands ``DELAY_S`` late and
    publishes its pose ``DELAY_S`` late, at 500 Hz, from a thread."""

    def __init__(self, session: zenoh.Session, keys: Keys, truth: bool = True) -> None:
        self._keys = keys
        self._with_truth = truth
        self._lock = threading.Lock()
        self._cmds: list[tuple[int, int, float, float]] = []
        self._sub = session.declare_subscriber(keys.out("operator", "cmd_vel"), self._on_cmd)
        self._pose = session.declare_publisher(keys.inp("operator", "pose"))
        self._truth = session.declare_publisher(keys.truth)
        self._camera = session.declare_publisher(keys.inp("operator", "camera"))
        self._token = session.liveliness().declare_token(keys.remote_alive)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        try:
            c = decode_cmd_vel(sample.payload.to_bytes())
        except WireError:
            return
        with self._lock:
            self._cmds.append((time.time_ns() + int(DELAY_S * 1e9), c.seq, c.linear, c.angular))

    def _run(self) -> None:
        dt = 1.0 / RATE_HZ
        x = y = yaw = 0.0
        v = w = 0.0
        cmd_seq = -1
        history: list[tuple[int, int, float, float, float, int]] = []
        rng = np.random.default_rng(1)
        frame = CameraFrame(0, 0, 0, 160, 120, bytes(rng.integers(0, 255, 160 * 120 * 3,
                            dtype=np.uint8)))  # fmt: skip
        step = 0
        start = time.monotonic()
        while not self._stop.is_set():
            now = time.time_ns()
            with self._lock:
                while self._cmds and self._cmds[0][0] <= now:
                    _, cmd_seq, v, w = self._cmds.pop(0)
            mid = yaw + 0.5 * w * dt
            x += v * dt * math.cos(mid)
            y += v * dt * math.sin(mid)
            yaw = math.remainder(yaw + w * dt, 2 * math.pi)
            step += 1
            history.append((step, now, x, y, yaw, cmd_seq))
            if self._with_truth:
                self._truth.put(encode_pose(Pose(step, now, step, x, y, yaw, cmd_seq)))
            # The pose taken DELAY_S ago arrives now.
            lag = round(DELAY_S * RATE_HZ)
            if len(history) > lag:
                s, t, px, py, pyaw, cs = history[-1 - lag]
                self._pose.put(encode_pose(Pose(s, t, s, px, py, pyaw, cs)))
                del history[: -lag - 1]
                if s % 50 == 0:
                    f = CameraFrame(s, t, s, frame.width, frame.height, frame.data)
                    self._camera.put(encode_camera(f))
            sleep = start + step * dt - time.monotonic()
            if sleep > 0:
                time.sleep(sleep)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._token.undeclare()


#: The runs: name -> (estimators, views on).
RUNS = {
    "baseline": (["measured"], False),
    "asekf": (["measured", "asekf"], True),
    "asekf+ekf": (["measured", "ekf", "asekf"], True),
}


def _config(tmp: Path, endpoint: str, run: str, duration_s: float, mcap: bool = True) -> Path:
    legs = max(1, math.ceil(duration_s / 10.0) + 1)
    names, views = RUNS[run]
    text = f"""
[zenoh]
endpoint = "{endpoint}"
[channel.uplink.delay]
model = "constant"
mean_s = {DELAY_S}
[channel.downlink.delay]
model = "constant"
mean_s = {DELAY_S}
[operator]
out_dir = "{tmp / ("runs-" + run)}"
view_rate_hz = {10.0 if views else 0.0}
view_error_rate_hz = {2.0 if views else 0.0}
[operator.raster]
legs = {legs}
[operator.record]
mcap = {json.dumps(mcap)}
[estimator]
run = {json.dumps(names)}
horizon_steps = 150
"""
    path = tmp / f"{run}.toml"
    path.write_text(text)
    return path


def _listen(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    return zenoh.open(conf)


def run_once(tmp: Path, run: str, duration_s: float, mcap: bool = True) -> dict[str, float]:
    """One operator run against the fake robot; its CPU share and latency."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = _config(tmp, endpoint, run, duration_s, mcap)
    session = _listen(endpoint)
    robot = FakeRobot(session, Keys("tp", "robot1"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "operator_site", "--config", str(cfg)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        time.sleep(WARMUP_S)
        pids = [proc.pid, *descendants(proc.pid)]
        cpu0 = {p: cpu_s(p) for p in pids}
        t0 = time.monotonic()
        time.sleep(duration_s)
        cpu1 = {p: cpu_s(p) for p in pids}
        wall = time.monotonic() - t0
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        robot.close()
        session.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if proc.returncode != 0:
        raise SystemExit(f"tp-operator exited with {proc.returncode}:\n{err}")
    run_dir = next((tmp / ("runs-" + run)).iterdir())
    metrics = json.loads((run_dir / "metrics.json").read_text())
    shutil.rmtree(tmp / ("runs-" + run))  # the next run of the same case starts afresh
    lat = metrics["pose_to_estimate_latency_ms"]
    children = sum(cpu1[p] - cpu0[p] for p in pids[1:])
    return {
        "cpu_main_pct": (cpu1[proc.pid] - cpu0[proc.pid]) / wall * 100.0,
        "cpu_children_pct": children / wall * 100.0,
        "latency_p50_ms": lat["p50"],
        "latency_p99_ms": lat["p99"],
        "deadline_misses": metrics["loop"]["deadline_misses"],
        "ticks_caught_up": metrics["loop"]["ticks_caught_up"],
        "period_error_p99_ms": metrics["loop"]["period_error_p99_ms"],
        "asekf_rmse_mm": metrics["metrics"].get("asekf", {}).get("rmse_mm", math.nan),
        "mcap_messages": sum(metrics.get("mcap", {}).get("messages", {}).values()),
        "mcap_dropped": metrics.get("mcap", {}).get("dropped_queue_full", 0),
    }


def compare_mcap(duration_s: float) -> int:
    """The target's case with run.mcap off and on, alternated three times."""
    rows: list[tuple[bool, dict[str, float]]] = []
    with tempfile.TemporaryDirectory() as d:
        # Off first, then on first, then off first: a drift of the machine's load
        # over the runs falls on both.
        for mcap in (False, True, True, False, False, True):
            rows.append((mcap, run_once(Path(d), "asekf", duration_s, mcap)))
    for mcap, r in rows:
        print(
            f"run.mcap {'on ' if mcap else 'off'}: CPU main {r['cpu_main_pct']:.1f} % of one core "
            f"+ children (renderer, run.mcap writer) {r['cpu_children_pct']:.1f} %; "
            f"pose->estimate latency p50 {r['latency_p50_ms']:.3f} ms, p99 {r['latency_p99_ms']:.3f} ms; "
            f"period error p99 {r['period_error_p99_ms']:.2f} ms; ticks caught up {r['ticks_caught_up']}; "
            f"{r['mcap_messages']} messages recorded, {r['mcap_dropped']} dropped"
        )

    def mean(key: str, on: bool) -> float:
        vals = [r[key] for mcap, r in rows if mcap == on]
        return sum(vals) / len(vals)

    print(
        f"run.mcap costs the operator's process {mean('cpu_main_pct', True) - mean('cpu_main_pct', False):+.1f} % "
        f"of one core, its children {mean('cpu_children_pct', True) - mean('cpu_children_pct', False):+.1f} % "
        f"(mean of 3 runs each, AS-EKF N=150 with the display and the views); period error p99 "
        f"{mean('period_error_p99_ms', False):.2f} ms off, {mean('period_error_p99_ms', True):.2f} ms on"
    )
    out = Path(__file__).parent / "results" / "operator_mcap.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps([{"mcap": mcap, **r} for mcap, r in rows], indent=2))
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration-s", type=float, default=20.0)
    parser.add_argument("--mcap", action="store_true", help="run.mcap's cost: off and on")
    args = parser.parse_args()
    if args.mcap:
        return compare_mcap(args.duration_s)
    with tempfile.TemporaryDirectory() as d:
        results = {run: run_once(Path(d), run, args.duration_s) for run in RUNS}
    base = results["baseline"]
    for name, r in results.items():
        print(
            f"{name:>10}: CPU main {r['cpu_main_pct']:.1f} % + children (renderer, run.mcap) "
            f"{r['cpu_children_pct']:.1f} % of one core; pose->estimate latency "
            f"p50 {r['latency_p50_ms']:.3f} ms, p99 {r['latency_p99_ms']:.3f} ms; "
            f"deadline misses {r['deadline_misses']}, ticks caught up {r['ticks_caught_up']}; "
            f"CPU {r['cpu_main_pct'] / max(base['cpu_main_pct'], 1e-9):.2f}x baseline"
        )
    target = results["asekf"]
    ok = target["cpu_main_pct"] <= 40.0 and target["latency_p99_ms"] <= 2.0
    print(
        f"targets, AS-EKF N=150 with the display (CPU <= 40 % of one core, p99 <= 2 ms): "
        f"{'met' if ok else 'NOT met'}; AS-EKF RMSE {target['asekf_rmse_mm']:.2f} mm"
    )
    out = Path(__file__).parent / "results" / "operator.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
