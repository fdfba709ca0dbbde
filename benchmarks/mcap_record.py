"""What run.mcap costs the operator: the loop thread's calls a wake-up, the operator
process's other CPU (the sender thread) and the writer process's, fed at a live run's
rates for a while.

The rates are the default run's: a wake-up every 4 ms handing over the 2 poses (500 Hz)
that arrived, a truth batch of 10 every 20 ms, a display frame of three estimators at
30 Hz, a command at 50 Hz and a 160x120 camera frame at 10 Hz. The inputs are built
before the clock starts, so the figures are the recorder's alone.

    python benchmarks/mcap_record.py [--duration-s 10]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

# Run from anywhere without this folder shadowing a package or the standard library;
# the folder is on the path only for _proc.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _proc import cpu_s

sys.path.pop(0)

import numpy as np

from operator_site.mcap_record import Frames, McapRecord
from tp_common.wire import CameraFrame, CmdVel, Pose

WAKE_S = 0.004
STEP_NS = 2_000_000


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration-s", type=float, default=10.0)
    args = parser.parse_args()
    wakes = round(args.duration_s / WAKE_S)
    t0 = time.time_ns()
    # A rendered view compresses; random bytes would not (the camera's frames are views).
    rgb = np.zeros((120, 160, 3), dtype=np.uint8)
    rgb[60:, :, 1] = 120
    rgb[:, 80:, 0] = 200
    img = rgb.tobytes()
    poses = [Pose(k, t0 + k * STEP_NS, k, 0.001 * k, 0.0, 0.0) for k in range(2 * wakes)]
    cmds = [CmdVel(k, t0 + k * 20_000_000, 0.3, 0.1, "op") for k in range(wakes // 5 + 1)]
    x, P = np.array([1.0, 2.0, 0.3]), np.diag([1e-4, 1e-4, 1e-5])
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "run.mcap"
        rec = McapRecord.open(
            path, ["measured", "ekf", "asekf"], Frames(), pose_period_s=1 / 30, flush_period_s=1.0
        )
        assert rec is not None, "the writer did not start"
        writer_pid = rec.writer_pid
        writer0 = cpu_s(writer_pid)
        per_wake_ns = np.zeros(wakes, dtype=np.int64)
        cpu0, main0, wall0 = time.process_time(), time.thread_time(), time.monotonic()
        for i in range(wakes):
            now = t0 + i * 4_000_000
            a = time.perf_counter_ns()
            rec.pose(poses[2 * i], now)
            rec.pose(poses[2 * i + 1], now)
            if i % 5 == 0:
                rec.truth(poses[max(0, 2 * i - 10) : 2 * i])
                rec.command(cmds[i // 5])
            if i % 8 == 0:
                for name in ("measured", "ekf", "asekf"):
                    rec.estimate(name, now, now, x, P)
            if i % 25 == 0:
                rec.camera(CameraFrame(i, now, i, 160, 120, img), now)
            per_wake_ns[i] = time.perf_counter_ns() - a
            time.sleep(max(0.0, wall0 + (i + 1) * WAKE_S - time.monotonic()))
        wall = time.monotonic() - wall0
        main_cpu = time.thread_time() - main0
        sender_cpu = time.process_time() - cpu0 - main_cpu
        writer_cpu = cpu_s(writer_pid) - writer0
        summary = rec.close()
        size_mb = path.stat().st_size / 1e6
    p50, p99 = np.percentile(per_wake_ns, [50, 99]) / 1e3
    n = sum(summary["messages"].values())
    print(
        f"loop thread: {p50:.1f} us a wake-up (p50), p99 {p99:.1f} us, max "
        f"{per_wake_ns.max() / 1e3:.0f} us; sender thread {sender_cpu / wall * 100:.2f} %, "
        f"writer process {writer_cpu / wall * 100:.2f} % of one core; {n} messages, {n / wall:.0f}/s, "
        f"{size_mb / wall:.2f} MB/s on disk (lz4), dropped {summary['dropped_queue_full']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
