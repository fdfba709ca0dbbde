"""Cost per step (one predict plus one update) of the estimators against N.

Prints a table and writes JSON (``--out``, default ``benchmarks/results/estimator.json``):
µs per step of the fast AS-EKF, the dense reference AS-EKF and the replay
filter for N = 50, 150, 500, the exponent of the fast AS-EKF's cost against N,
and its speed-up over the dense reference, all measured in the same run.

Targets (2-core development machine): N = 150 at most 250 µs a step; N = 500 at
most 2 ms a step; at least 30x faster than the dense reference at N = 150.

    python benchmarks/estimator.py [--out FILE] [--quick]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

# This file's name would shadow the `estimator` package: drop its folder from the path.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)

import numpy as np
from threadpoolctl import threadpool_limits

from estimator import AsEkf, ReplayEkf, motion
from estimator.reference import DenseAsEkf

DT = 1.0 / 500.0
Q = motion.process_noise(1e-4, 1e-4, DT)
R = np.diag([3.58e-6, 3.58e-6, 1e-6])
P0 = np.diag([1e-4, 1e-4, 1e-4])
HORIZONS = (50, 150, 500)


def _time_steps(f: object, steps: int, lag: int, warmup: int) -> np.ndarray:
    """Seconds of each of ``steps`` predict+update pairs after ``warmup`` pairs."""
    rng = np.random.default_rng(0)
    out = np.empty(steps)
    predict = f.predict  # type: ignore[attr-defined]
    update = f.update  # type: ignore[attr-defined]
    for k in range(warmup + steps):
        u = np.array([0.3, 0.3 * np.sin(k / 100)])
        z = rng.normal(0.0, 2e-3, 3)
        t0 = time.perf_counter()
        predict(u, DT)
        update(z, lag)
        t1 = time.perf_counter()
        if k >= warmup:
            out[k - warmup] = t1 - t0
    return out


def _summary(s: np.ndarray) -> dict[str, float]:
    us = s * 1e6
    return {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)), "n": len(us)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/estimator.json"))
    parser.add_argument("--quick", action="store_true", help="fewer steps (a smoke run)")
    args = parser.parse_args()
    threadpool_limits(1)  # as the processes run: one BLAS thread
    scale = 0.1 if args.quick else 1.0
    results: dict[str, dict[str, dict[str, float]]] = {"asekf": {}, "dense": {}, "replay": {}}
    x0 = np.zeros(3)
    for N in HORIZONS:
        lag = min(50, N)
        fast_steps = max(50, int(3000 * scale))
        dense_steps = {50: 200, 150: 20, 500: 3}[N]
        results["asekf"][str(N)] = _summary(
            _time_steps(AsEkf(x0, P0=P0, Q=Q, R=R, horizon_steps=N), fast_steps, lag, 200)
        )
        results["replay"][str(N)] = _summary(
            _time_steps(
                ReplayEkf(x0, P0=P0, Q=Q, R=R, horizon_steps=N, dt_s=DT), fast_steps, lag, 200
            )
        )
        results["dense"][str(N)] = _summary(
            _time_steps(DenseAsEkf(x0, P0=P0, Q=Q, R=R, horizon_steps=N), dense_steps, lag, 2)
        )
    ns = np.array(HORIZONS, dtype=float)
    cost = np.array([results["asekf"][str(N)]["median_us"] for N in HORIZONS])
    exponent = float(np.polyfit(np.log(ns), np.log(cost), 1)[0])
    speedup = results["dense"]["150"]["median_us"] / results["asekf"]["150"]["median_us"]
    targets = {
        "asekf_N150_le_250us": results["asekf"]["150"]["median_us"] <= 250.0,
        "asekf_N500_le_2000us": results["asekf"]["500"]["median_us"] <= 2000.0,
        "speedup_N150_ge_30x": speedup >= 30.0,
    }
    print("µs per step (predict + update), median / p99")
    print(f"{'N':>5} {'AS-EKF (fast)':>22} {'dense reference':>22} {'replay':>22}")
    for N in HORIZONS:
        cells = [
            f"{results[k][str(N)]['median_us']:9.1f} / {results[k][str(N)]['p99_us']:9.1f}"
            for k in ("asekf", "dense", "replay")
        ]
        print(f"{N:>5} {cells[0]:>22} {cells[1]:>22} {cells[2]:>22}")
    print(f"fitted exponent of AS-EKF cost vs N: {exponent:.2f}")
    print(f"speed-up over the dense reference at N = 150: {speedup:.0f}x")
    for name, ok in targets.items():
        print(f"target {name}: {'met' if ok else 'MISSED'}")
    report = {
        "machine": {"python": platform.python_version(), "processor": platform.machine()},
        "results": results,
        "fitted_exponent": exponent,
        "speedup_dense_over_fast_N150": speedup,
        "targets_met": targets,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(report, indent=2))
    tmp.replace(args.out)
    print(f"written: {args.out}")


if __name__ == "__main__":
    main()
