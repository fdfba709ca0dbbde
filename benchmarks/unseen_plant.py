"""The estimators on a robot the project never saw: a trajectory CSV (commands as
sent, truth as moved) from a plant written here, apart from every model of the
project, then ``tp-experiment`` on it offline.

The plant is not :mod:`tp_common.model.plant` and shares no code or structure
with it or with any estimator's model. It has what none of them has:

* a second-order, underdamped speed loop in each wheel (natural frequency
  ``OMEGA_N``, damping ``ZETA``: a PI speed controller on a motor with inertia
  overshoots; the project's plant and ``asekf_dyn`` are first order);
* a transport dead time ``DEAD_TIME_S`` between the command and the motor
  drivers (a CAN bus and a driver's own cycle);
* a per-wheel acceleration limit (the motors' torque) and a stiction band:
  a wheel asked for less than ``STICTION_RADPS`` does not move;
* unequal wheels (``LEFT_SCALE``, ``RIGHT_SCALE``) and a wider true wheelbase
  (``WHEELBASE_SCALE``), as UMBMark's systematic errors;
* a side skid proportional to the centripetal acceleration (``SKID_S``), and a
  random heading drift while moving (a floor's unevenness).

The driver is a person at a keyboard: steps of speed and turn held from half a
second to three seconds, with stops. The script prints ``tp-experiment``'s table
and the ratio the issue asks for: ``asekf_dyn`` (learning its response online)
against the kinematic AS-EKF.

    python benchmarks/unseen_plant.py [--seconds 120] [--seeds 3] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tp_common.config import load_config  # noqa: E402
from tp_common.trajectory import Trajectory, write_trajectory  # noqa: E402

DT_S = 1.0 / 500.0
OMEGA_N = 14.0  # rad/s: the wheels' speed loop
ZETA = 0.55
DEAD_TIME_S = 0.04
WHEEL_ACCEL_RADPS2 = 12.0
STICTION_RADPS = 0.15
LEFT_SCALE, RIGHT_SCALE = 1.012, 0.985
WHEELBASE_SCALE = 1.03
SKID_S = 0.03  # lateral speed per unit of centripetal acceleration (s)
HEADING_DRIFT_RAD2_PER_M = 2e-4  # variance of the heading's random walk per metre

EXPERIMENT = """\
[experiment]
name = "unseen_plant"
seeds = {seeds}
estimators = ["measured", "ekf", "asekf", "asekf_dyn", "replay_dyn"]
baseline = "ekf"

[base.remote]
rate_hz = 500.0

[[scenario]]
name = "certain"
label = "Certain 0.1 s"
[scenario.config.channel.downlink.delay]
model = "constant"
mean_steps = 50

[[scenario]]
name = "gamma"
label = "Uncertain (Gamma) 0.1 s"
[scenario.config.channel.downlink.delay]
model = "gamma"
mean_steps = 50
std_steps = 10
"""


def keyboard_commands(seconds: float, rng: np.random.Generator) -> np.ndarray:
    """A person's key presses (k, 2) (m/s, rad/s), one a tick: forward, turns,
    arcs and stops, each held 0.5-3 s."""
    cfg = load_config().robot
    k = round(seconds / DT_S)
    out = np.zeros((k, 2))
    i = 0
    while i < k:
        hold = round(rng.uniform(0.5, 3.0) / DT_S)
        v = rng.choice([0.0, 0.5, 1.0, 1.0, -0.4]) * cfg.max_linear_mps
        w = rng.choice([0.0, 0.0, 1.0, -1.0, 0.5, -0.5]) * cfg.max_angular_radps
        out[i : i + hold] = (v, w)
        i += hold
    out[-round(2.0 / DT_S) :] = 0.0  # and it ends at rest
    return out


def drive(commands: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The truth (k+1, 3) of the unseen robot given ``commands`` (k, 2)."""
    robot = load_config().robot
    r, b = robot.wheel_radius_m, robot.track_width_m
    dead = round(DEAD_TIME_S / DT_S)
    # The drivers' view of the command: dead time, then the nominal inverse
    # kinematics (the drivers know the datasheet's geometry).
    late = np.vstack([np.zeros((dead, 2)), commands])[: len(commands)]
    target = np.column_stack(
        [(late[:, 0] - 0.5 * b * late[:, 1]) / r, (late[:, 0] + 0.5 * b * late[:, 1]) / r]
    )
    target[np.abs(target) < STICTION_RADPS] = 0.0
    speed = np.zeros(2)  # wheel speeds (rad/s)
    accel = np.zeros(2)
    pose = np.zeros(3)
    truth = np.zeros((len(commands) + 1, 3))
    drift = rng.standard_normal(len(commands))
    radii = r * np.array([LEFT_SCALE, RIGHT_SCALE])
    wheelbase = b * WHEELBASE_SCALE
    for i in range(len(commands)):
        # The speed loop: x'' = wn^2 (u - x) - 2 zeta wn x', its acceleration limited.
        jerk = OMEGA_N**2 * (target[i] - speed) - 2.0 * ZETA * OMEGA_N * accel
        accel = np.clip(accel + jerk * DT_S, -WHEEL_ACCEL_RADPS2, WHEEL_ACCEL_RADPS2)
        speed = speed + accel * DT_S
        rim = speed * radii
        v = 0.5 * (rim[0] + rim[1])
        w = (rim[1] - rim[0]) / wheelbase
        w += drift[i] * math.sqrt(HEADING_DRIFT_RAD2_PER_M * abs(v) / DT_S)
        lateral = SKID_S * v * w  # a skid outward of the turn
        c, s = math.cos(pose[2]), math.sin(pose[2])
        pose = pose + DT_S * np.array([v * c + lateral * s, v * s - lateral * c, w])
        pose[2] = math.remainder(pose[2], 2.0 * math.pi)
        truth[i + 1] = pose
    return truth


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=120.0, help="length of the drive (s)")
    parser.add_argument("--seeds", type=int, default=3, help="tp-experiment's seeds")
    parser.add_argument("--out", type=Path, help="keep the CSV and results here")
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="unseen-"))
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(2026)
    commands = keyboard_commands(args.seconds, rng)
    truth = drive(commands, rng)
    csv = out / "unseen_plant.csv"
    write_trajectory(csv, Trajectory(truth, commands, DT_S))
    toml = out / "unseen_plant.toml"
    toml.write_text(EXPERIMENT.format(seeds=args.seeds))
    path_m = float(np.sum(np.hypot(*np.diff(truth[:, :2], axis=0).T)))
    print(f"unseen plant: {args.seconds:g} s, {path_m:.1f} m driven, trajectory {csv}")
    res = out / "results"
    done = subprocess.run(
        [sys.executable, "-m", "tp_lab.experiment", str(toml), "--trajectory", str(csv),
         "--out", str(res), "--force"],
        cwd=ROOT,
        check=False,
    )  # fmt: skip
    if done.returncode:
        return done.returncode
    scenarios = json.loads((res / "results.json").read_text())["scenarios"]
    worst = 0.0
    for name, sc in scenarios.items():
        rmse = {n: e["rmse_mm"]["mean"] for n, e in sc["estimators"].items()}
        ratio = rmse["asekf_dyn"] / rmse["asekf"]
        worst = max(worst, ratio)
        print(f"{name}: asekf_dyn {rmse['asekf_dyn']:.2f} mm / asekf {rmse['asekf']:.2f} mm "
              f"= {ratio:.2f} (replay_dyn {rmse['replay_dyn']:.2f} mm, ekf {rmse['ekf']:.2f} mm)")  # fmt: skip
    print(f"worst asekf_dyn / asekf: {worst:.2f} (target <= 0.5)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
