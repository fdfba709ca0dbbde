"""The main job under faults for an hour (tp_lab/faults.py): one process
SIGKILLed and restarted every 30 to 60 s. Prints, for each kind of fault, how
long the process took to be back (median, p99), the AS-EKF's error 5 s after it
against its steady error in the same run (median and p99 of the ratio), the
robot's largest motion while latched, memory growth, and every requirement
broken.

    python benchmarks/soak_faults.py [--duration 3600] [--workdir DIR] [--seed N]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

# This folder's estimator.py and channel.py would shadow the packages of those names.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)
from tp_lab.faults import FaultSoak


def _p(values: list[float]) -> str:
    a = np.array([v for v in values if math.isfinite(v)])
    if a.size == 0:
        return "-"
    return (
        f"median {np.median(a):.2f}, p99 {np.percentile(a, 99):.2f}, max {a.max():.2f} (n {a.size})"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=3600.0)
    parser.add_argument("--workdir", type=Path, default=None)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="soak-"))
    report = FaultSoak(workdir, args.duration, args.seed).run()
    print(
        f"soak: {args.duration:.0f} s, {len(report.faults)} faults, {report.operator_runs} operator runs, in {workdir}"
    )
    print(f"AS-EKF steady error (RMSE away from faults): {report.steady_rmse_mm:.2f} mm")
    for kind in ("channel", "remote", "operator"):
        fs = [f for f in report.faults if f.name == kind]
        if not fs:
            continue
        print(f"{kind}: {len(fs)} killed")
        print(f"  back after (s):                    {_p([f.back_s - f.killed_s for f in fs])}")
        ratio = [f.recovery_rmse_mm / report.steady_rmse_mm for f in fs]
        print(f"  AS-EKF 5-7 s after / steady:       {_p(ratio)}  (bound 2)")
        if kind == "remote":
            print(
                f"  latched motion (mm):               {_p([f.latched_motion_m * 1e3 for f in fs])}  (bound 2)"
            )
            print(
                f"  cleared after back (s):            {_p([f.cleared_s - f.back_s for f in fs])}"
            )
    for who, growth in report.memory.items():
        print(f"memory: {who}: {growth / 2**20:+.1f} MiB")
    bad = report.failures()
    print("requirements: " + ("all held" if not bad else f"{len(bad)} broken"))
    for line in bad:
        print(f"  {line}")
    (workdir / "report.json").write_text(json.dumps(report.as_dict(), indent=1))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
