"""Errors of each estimator against ground truth, and the table printed at exit."""

from __future__ import annotations

import math

import numpy as np

from estimator import motion


def interpolate_truth(t_ns: np.ndarray, truth_t_ns: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Truth (k, 3) at times ``t_ns``, linear in x, y and in unwrapped yaw.

    ``truth_t_ns`` must be increasing; times outside its span give NaN rows.
    """
    t0 = truth_t_ns[0]
    tt = (truth_t_ns - t0).astype(float)
    tq = (t_ns - t0).astype(float)
    out = np.empty((len(t_ns), 3))
    out[:, 0] = np.interp(tq, tt, truth[:, 0])
    out[:, 1] = np.interp(tq, tt, truth[:, 1])
    out[:, 2] = np.interp(tq, tt, np.unwrap(truth[:, 2]))
    outside = (tq < tt[0]) | (tq > tt[-1])
    out[outside] = np.nan
    return out


def pose_errors(est: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """RMSE, mean and max position error (mm) and heading error (deg) of ``est``
    (k, 3) against ``truth`` (k, 3); rows with NaN are skipped."""
    ok = np.all(np.isfinite(est), axis=1) & np.all(np.isfinite(truth), axis=1)
    if not np.any(ok):
        nan = math.nan
        return {"rmse_mm": nan, "mean_mm": nan, "max_mm": nan, "heading_rmse_deg": nan,
                "heading_mean_deg": nan, "heading_max_deg": nan, "n": 0}  # fmt: skip
    d = np.hypot(est[ok, 0] - truth[ok, 0], est[ok, 1] - truth[ok, 1]) * 1e3
    dyaw = np.abs(motion.wrap_angles(est[ok, 2] - truth[ok, 2]))
    return {
        "rmse_mm": float(np.sqrt(np.mean(d**2))),
        "mean_mm": float(np.mean(d)),
        "max_mm": float(np.max(d)),
        "heading_rmse_deg": float(np.degrees(np.sqrt(np.mean(dyaw**2)))),
        "heading_mean_deg": float(np.degrees(np.mean(dyaw))),
        "heading_max_deg": float(np.degrees(np.max(dyaw))),
        "n": int(ok.sum()),
    }


def format_table(metrics: dict[str, dict[str, float]], baseline: str = "ekf") -> str:
    """A console table of :func:`pose_errors` results per estimator."""
    lines = [
        f"{'estimator':<12} {'RMSE mm':>9} {'mean mm':>9} {'max mm':>9} {'yaw RMSE °':>11}"
        f" {'vs ' + baseline:>9}",
    ]
    base = metrics.get(baseline, {}).get("rmse_mm", math.nan)
    for name, m in metrics.items():
        gain = (1.0 - m["rmse_mm"] / base) * 100.0 if base and math.isfinite(base) else math.nan
        gain_s = "" if name == baseline or not math.isfinite(gain) else f"{gain:+.1f}%"
        lines.append(
            f"{name:<12} {m['rmse_mm']:>9.2f} {m['mean_mm']:>9.2f} {m['max_mm']:>9.2f}"
            f" {m['heading_rmse_deg']:>11.3f} {gain_s:>9}"
        )
    return "\n".join(lines)
