"""Trajectory CSV files: truth and the commands applied, one row per tick.

Columns (``docs/experiments.md``): ``t`` (s), ``x``, ``y`` (m), ``yaw`` (rad),
``linear`` (m/s), ``angular`` (rad/s): the pose at ``t`` and the command applied
from ``t`` to the next row. Extra columns are ignored. A bad file is refused
with the row and column named.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Trajectory:
    """Truth at every tick and the command applied in each.

    Attributes
    ----------
    truth : (k+1, 3) poses (m, m, rad) at ticks 0..k.
    commands : (k, 2) commands (m/s, rad/s) applied from tick i to i+1.
    dt_s : tick (s).
    """

    truth: np.ndarray
    commands: np.ndarray
    dt_s: float


COLUMNS = ("t", "x", "y", "yaw", "linear", "angular")
#: Ticks may vary by this fraction around their median before a file is refused.
TICK_TOLERANCE = 0.05


class TrajectoryError(ValueError):
    """A trajectory file that cannot be used; the message names row and column."""


def read_trajectory(path: str | Path) -> Trajectory:
    """Read a trajectory CSV.

    Raises
    ------
    TrajectoryError
        Missing columns, a non-number, NaN or inf, time not increasing, uneven
        ticks, or fewer than two rows; the message names the row (1-based,
        counting the header) and the column.
    """
    path = Path(path)
    try:
        f = path.open(newline="", encoding="utf-8")
    except OSError as exc:
        raise TrajectoryError(f"{path}: {exc.strerror}") from None
    with f:
        reader = csv.DictReader(f)
        header = reader.fieldnames or []
        missing = [c for c in COLUMNS if c not in header]
        if missing:
            raise TrajectoryError(f"{path}: missing column(s): {', '.join(missing)}")
        rows: list[list[float]] = []
        for i, rec in enumerate(reader, start=2):
            row = []
            for c in COLUMNS:
                cell = rec.get(c)
                try:
                    v = float(cell) if cell is not None else math.nan
                except ValueError:
                    msg = f"{path}: row {i}, column {c}: not a number: {cell!r}"
                    raise TrajectoryError(msg) from None
                if not math.isfinite(v):
                    raise TrajectoryError(f"{path}: row {i}, column {c}: {cell!r} is not finite")
                row.append(v)
            if rows and row[0] <= rows[-1][0]:
                raise TrajectoryError(f"{path}: row {i}, column t: time does not increase")
            rows.append(row)
    if len(rows) < 2:
        raise TrajectoryError(f"{path}: needs at least two rows")
    a = np.array(rows)
    dts = np.diff(a[:, 0])
    dt = float(np.median(dts))
    bad = np.flatnonzero(np.abs(dts - dt) > TICK_TOLERANCE * dt)
    if bad.size:
        i = int(bad[0]) + 3
        raise TrajectoryError(
            f"{path}: row {i}, column t: uneven tick (rows must be {dt:.6g} s apart)"
        )
    return Trajectory(truth=a[:, 1:4], commands=a[:-1, 4:6], dt_s=dt)


def write_trajectory(path: str | Path, traj: Trajectory, t0_s: float = 0.0) -> None:
    """Write a trajectory CSV atomically (a temporary file, then a rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    k = len(traj.truth)
    commands = np.vstack([traj.commands, np.zeros((1, 2))])[:k]
    with tmp.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        for i in range(k):
            x, y, yaw = traj.truth[i]
            v, om = commands[i]
            w.writerow([f"{t0_s + i * traj.dt_s:.6f}", f"{x:.6f}", f"{y:.6f}", f"{yaw:.6f}",
                        f"{v:.6f}", f"{om:.6f}"])  # fmt: skip
    os.replace(tmp, path)
