"""Model mismatch against the gate: does gating (and its lockout recovery) ever
make the AS-EKF worse than the EKF?

Offline, on the raster path with the gamma(0.1 s, 0.02 s) downlink delay, over a
grid of the plant's wheel lag (0-0.3 s), its tyres' scale error (0-8 %) and the
filters' process noise q (three decades, 0.01-10x the default), with the gate as
configured: each cell prints the EKF's and the AS-EKF's RMSE, the AS-EKF's gate
refusals and lockout recoveries and its mean NIS, and the cells where the
AS-EKF is worse than the EKF.

    python benchmarks/mismatch.py [--seeds 1]
"""

from __future__ import annotations

import argparse
import itertools
import multiprocessing
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

LAGS_S = (0.0, 0.1, 0.2, 0.3)
SCALES = (1.0, 0.96, 0.92)
Q_FACTORS = (0.01, 0.1, 1.0, 10.0)


def cell(args: tuple[float, float, float, int]) -> tuple[float, float, float, int, dict]:
    """One grid cell: (lag, scale, q factor, seed) -> the two filters' figures."""
    lag, scale, qf, seed = args
    from tp_common.config import load_config
    from tp_lab.experiment import parse_experiment, run_offline

    est = load_config().estimator
    raw = {
        "experiment": {"name": "mismatch", "seeds": 1, "estimators": ["ekf", "asekf"]},
        "base": {
            "operator": {"raster": {"leg_m": 2.0, "step_m": 0.5, "legs": 2, "linear_mps": 0.3}},
            "remote": {"plants": {"beam": {"wheel_lag_s": lag, "wheel_radius_scale": scale}}},
            "estimator": {
                "q_xy_m2_per_s": est.q_xy_m2_per_s * qf,
                "q_yaw_rad2_per_s": est.q_yaw_rad2_per_s * qf,
            },
        },
        "scenario": [
            {
                "name": "gamma",
                "config": {
                    "channel": {
                        "downlink": {"delay": {"model": "gamma", "mean_s": 0.1, "std_s": 0.02}}
                    }
                },
            }
        ],
    }
    exp = parse_experiment(raw)
    oc = run_offline(exp, exp.scenarios[0], seed)
    return lag, scale, qf, seed, {n: {**oc.metrics[n], **oc.stats[n]} for n in oc.metrics}


def _one_thread() -> None:
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=1)
    args = parser.parse_args()
    jobs = list(itertools.product(LAGS_S, SCALES, Q_FACTORS, range(args.seeds)))
    # One BLAS thread a worker, as tp-experiment does: BLAS's own threads would
    # spin against the other worker.
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(os.cpu_count() or 1, mp_context=ctx, initializer=_one_thread) as pool:
        results = list(pool.map(cell, jobs))
    print(f"{'lag s':>6} {'scale':>6} {'q x':>5} {'EKF mm':>8} {'AS-EKF mm':>10} "
          f"{'ratio':>6} {'refused':>8} {'recov.':>6} {'NIS':>6}")  # fmt: skip
    worse = 0
    ratios = []
    for lag, scale, qf, _seed, m in sorted(results):
        e, a = m["ekf"]["rmse_mm"], m["asekf"]["rmse_mm"]
        st = m["asekf"]
        ratios.append(a / e)
        flag = "  AS-EKF WORSE" if a > e else ""
        worse += a > e
        print(f"{lag:>6.2f} {scale:>6.2f} {qf:>5g} {e:>8.2f} {a:>10.2f} {a / e:>6.3f} "
              f"{st.get('rejected_gate', 0):>8} {st.get('gate_recoveries', 0):>6} "
              f"{st.get('mean_nis', float('nan')):>6.2f}{flag}")  # fmt: skip
    ratios.sort()
    print(
        f"AS-EKF / EKF RMSE over {len(ratios)} cells: median {ratios[len(ratios) // 2]:.3f}, "
        f"worst {ratios[-1]:.3f}; cells where the AS-EKF is worse: {worse}"
    )


if __name__ == "__main__":
    main()
