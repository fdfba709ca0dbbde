"""Path CSV files: trajectories and waypoints.

A trajectory holds the truth and the commands applied, one row per tick. Columns
(``docs/experiments.md``): ``t`` (s), ``x``, ``y`` (m), ``yaw`` (rad),
``linear`` (m/s), ``angular`` (rad/s): the pose at ``t`` and the command applied
from ``t`` to the next row. Extra columns are ignored.

A waypoints file (``[operator.waypoints] file``) holds columns ``x``, ``y`` (m),
one waypoint a row.

Both are read bounded (:func:`tp_common.files.read_text`); a bad file is
refused with the row and column named.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tp_common.config import MAX_EXTENT_M, ConfigError
from tp_common.files import MAX_CSV_BYTES, FileError, read_text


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
        text = read_text(path, MAX_CSV_BYTES)
    except FileError as exc:
        raise TrajectoryError(f"{path}: {exc.reason}") from None
    with io.StringIO(text, newline="") as f:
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


def read_waypoints(path: Path) -> np.ndarray:
    """Waypoints (k, 2) from a CSV file with columns ``x``, ``y`` (m).

    Raises
    ------
    ConfigError
        Naming ``operator.waypoints.file``, the file and the row and column of
        the first bad value (or why the file cannot be read).
    """
    key = "operator.waypoints.file"
    try:
        text = read_text(path, MAX_CSV_BYTES)
    except FileError as exc:
        raise ConfigError(key, str(path), exc.reason) from None
    reader = csv.DictReader(io.StringIO(text, newline=""))
    cols = reader.fieldnames or []
    for c in ("x", "y"):
        if c not in cols:
            raise ConfigError(key, str(path), f"no column {c!r} (columns: x, y)")
    rows = []
    for i, row in enumerate(reader, start=2):
        pt = []
        for c in ("x", "y"):
            try:
                v = float(row[c])
            except (TypeError, ValueError):
                raise ConfigError(key, str(path), f"row {i}, column {c}: "
                                  f"{row[c]!r} is not a number") from None  # fmt: skip
            if not (math.isfinite(v) and abs(v) <= MAX_EXTENT_M):
                raise ConfigError(key, str(path), f"row {i}, column {c}: not within "
                                  f"{MAX_EXTENT_M:g} m")  # fmt: skip
            pt.append(v)
        rows.append(pt)
    if not rows:
        raise ConfigError(key, str(path), "no waypoints")
    return np.array(rows)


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
