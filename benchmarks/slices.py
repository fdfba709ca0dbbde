"""What a short scheduler slice buys a loop that shares its CPU with a busy one.

Every process of a run asks for a time slice of ``tp_common.cpu.SLICE_S``
(``tp_common.cpu.short_slices``). This measures why: a thread sleeping 2 ms
again and again (as the robot's and the operator's loops do), on CPU 0 with a
busy loop in another session (as ``tp-launch`` starts each process), measured
with the scheduler's default slice and with the short one, alternately, in the
same run. It prints the wake-up lateness (the sleep's overshoot) p50, p99 and
max of each, how many were over 1 ms (a wake-up that waited for the busy
loop's slice to end; the max alone may be a stall of the VM's host), and the
ratios.

    python benchmarks/slices.py [--seconds S] [--rounds N]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

# Run from anywhere without this folder shadowing a package.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)

import numpy as np

from tp_common import cpu

PERIOD_S = 0.002
BUSY = "import os\nos.sched_setaffinity(0, {%d})\nwhile True:\n    pass\n"


def lateness_ms(seconds: float) -> np.ndarray:
    """Oversleeps (ms) of 2 ms sleeps for ``seconds``."""
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        t0 = time.monotonic()
        time.sleep(PERIOD_S)
        out.append(time.monotonic() - t0 - PERIOD_S)
    return np.asarray(out) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0, help="per measurement")
    parser.add_argument("--rounds", type=int, default=2, help="alternations of the two")
    args = parser.parse_args()
    where = cpu.allowed()[0]
    if not cpu.set_slice(cpu.SLICE_S):
        raise SystemExit("this kernel takes no custom slice (Linux 6.6+ with EEVDF is needed)")
    busy = subprocess.Popen([sys.executable, "-c", BUSY % where], start_new_session=True)
    try:
        os.sched_setaffinity(0, {where})
        time.sleep(0.5)
        got: dict[str, list[np.ndarray]] = {"default": [], "short": []}
        for _ in range(args.rounds):
            for name, slice_s in (("default", 0.0), ("short", cpu.SLICE_S)):
                cpu.set_slice(slice_s)
                got[name].append(lateness_ms(args.seconds))
    finally:
        busy.kill()
        busy.wait()
    print(
        f"a 2 ms sleeper on CPU {where} beside a busy loop, {args.rounds} x {args.seconds:g} s each"
    )
    stats = {}
    for name, runs in got.items():
        a = np.concatenate(runs)
        stats[name] = (np.percentile(a, 50), np.percentile(a, 99), np.percentile(a, 99.9),
                       a.max(), int(np.sum(a > 1.0)))  # fmt: skip
        label = f"{name} slice" + (f" ({cpu.SLICE_S * 1e3:g} ms)" if name == "short" else "")
        p50, p99, p999, top, over = stats[name]
        print(f"{label:22s} wake-up lateness p50 {p50:.3f} ms, p99 {p99:.3f} ms, "
              f"p99.9 {p999:.3f} ms, max {top:.2f} ms; over 1 ms: {over} of {len(a)}")  # fmt: skip
    d, s = stats["default"], stats["short"]
    print(f"short / default: p50 {s[0] / d[0]:.2f}x, p99 {s[1] / d[1]:.2f}x, "
          f"p99.9 {s[2] / d[2]:.2f}x, over 1 ms {s[4]} against {d[4]}")  # fmt: skip


if __name__ == "__main__":
    main()
