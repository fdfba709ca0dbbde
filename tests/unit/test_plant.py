"""The plant on its own: the robot as it really moves (tp_common.model.plant),
which the remote's simulation and the offline lab share and the estimators
never see."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from estimator import motion
from remote_site.sim import RobotSim
from tp_common.config import PlantConfig, RunConfig
from tp_common.model.drive import DriveLimiter
from tp_common.model.plant import INSTANT, Plant, WheelDrive

DT_S = 0.002


def _quiet(plant: PlantConfig) -> PlantConfig:
    return dataclasses.replace(plant, disturbance_speed_rel=0.0, disturbance_curvature_per_m=0.0)


def test_each_wheel_lags_its_command_first_order(cfg: RunConfig) -> None:
    beam = _quiet(cfg.remote.plants.beam)
    drive = WheelDrive(cfg.robot, beam, DT_S, np.random.default_rng(0), limit=False)
    target = 0.2 / cfg.robot.wheel_radius_m  # both wheels, for 0.2 m/s
    speeds = [drive.step(0.2, 0.0)[0] for _ in range(round(3 * beam.wheel_lag_s / DT_S))]
    at_tau = speeds[round(beam.wheel_lag_s / DT_S) - 1]
    assert at_tau / target == pytest.approx(1 - math.exp(-1), abs=0.01)  # 63 % at tau
    assert speeds[-1] / target == pytest.approx(1 - math.exp(-3), abs=0.01)  # 95 % at 3 tau


def test_the_motors_saturate(cfg: RunConfig) -> None:
    beam = _quiet(cfg.remote.plants.beam)
    drive = WheelDrive(cfg.robot, beam, DT_S, np.random.default_rng(0), limit=False)
    for _ in range(2000):
        left, right = drive.step(0.0, 10.0)  # a spin no motor can give
    assert max(abs(left), abs(right)) == pytest.approx(beam.max_wheel_speed_radps)


def test_the_drivers_limits_hold_whatever_it_is_sent(cfg: RunConfig) -> None:
    """A person at the keyboard sends steps; the robot accelerates at its limits."""
    plant = Plant(cfg.robot, INSTANT, DT_S, np.random.default_rng(0))
    prev = (0.0, 0.0)
    for k in range(1000):
        plant.step(5.0 if (k // 300) % 2 == 0 else -5.0, 3.0)
        v, w = plant.body
        assert abs(v) <= cfg.robot.max_linear_mps + 1e-12
        assert abs(w) <= cfg.robot.max_angular_radps + 1e-12
        assert abs(v - prev[0]) <= cfg.robot.max_linear_accel_mps2 * DT_S + 1e-12
        assert abs(w - prev[1]) <= cfg.robot.max_angular_accel_radps2 * DT_S + 1e-12
        prev = (v, w)


def test_the_ideal_plant_is_the_estimators_own_model(cfg: RunConfig) -> None:
    rng = np.random.default_rng(3)
    commands = np.column_stack([rng.uniform(-0.5, 0.5, 3000), rng.uniform(-0.5, 0.5, 3000)])
    plant = Plant(cfg.robot, cfg.remote.plants.ideal, DT_S, np.random.default_rng(0))
    truth = plant.run(commands)
    limiter = DriveLimiter(cfg.robot)
    x = np.zeros(3)
    for i, (v, w) in enumerate(commands):
        x = motion.step(x, np.array(limiter.step(v, w, DT_S)), DT_S)
        np.testing.assert_allclose(truth[i + 1], x, rtol=0, atol=1e-12)


def test_small_tyres_cover_less_ground_than_commanded(cfg: RunConfig) -> None:
    beam = _quiet(cfg.remote.plants.beam)
    plant = Plant(cfg.robot, beam, DT_S, np.random.default_rng(0))
    truth = plant.run(np.tile([0.3, 0.0], (2500, 1)))  # 5 s at 0.3 m/s
    ideal = Plant(cfg.robot, _quiet(dataclasses.replace(beam, wheel_radius_scale=1.0)),
                  DT_S, np.random.default_rng(0)).run(np.tile([0.3, 0.0], (2500, 1)))  # fmt: skip
    assert truth[-1, 0] / ideal[-1, 0] == pytest.approx(beam.wheel_radius_scale, rel=1e-9)


def test_the_disturbance_is_correlated_stationary_and_seeded(cfg: RunConfig) -> None:
    beam = cfg.remote.plants.beam
    n = 200_000

    def disturbances(seed: int) -> np.ndarray:
        drive = WheelDrive(cfg.robot, beam, DT_S, np.random.default_rng(seed), limit=False)
        out = np.empty((n, 2))
        for i in range(n):
            drive.step(0.0, 0.0)
            out[i] = drive.disturbance
        return out

    d = disturbances(1)
    assert np.array_equal(d, disturbances(1)) and not np.array_equal(d, disturbances(2))
    assert d[:, 0].std() == pytest.approx(beam.disturbance_speed_rel, rel=0.15)
    assert d[:, 1].std() == pytest.approx(beam.disturbance_curvature_per_m, rel=0.15)
    lag = round(beam.disturbance_tau_s / DT_S)  # autocorrelation e^-1 at one tau
    r = np.corrcoef(d[:-lag, 0], d[lag:, 0])[0, 1]
    assert r == pytest.approx(math.exp(-1), abs=0.08)


def test_the_disturbance_moves_the_simulated_robot_not_only_its_encoders(
    cfg: RunConfig,
) -> None:
    """In pybullet: the disturbance turns the robot off its straight line, and the
    encoders read the wheels' own speed, while the ground moves 3 % less."""
    beam = cfg.remote.plants.beam
    runs = {}
    for name, plant in (("quiet", _quiet(beam)), ("disturbed", beam)):
        with RobotSim(cfg.robot, DT_S, plant=plant, rng=np.random.default_rng(5)) as sim:
            turned = 0.0
            enc = 0.0
            for _ in range(2500):
                sim.step(0.3, 0.0)
                left, right = sim.wheel_speeds()
                enc += 0.5 * (left + right) * cfg.robot.wheel_radius_m * DT_S
                turned = max(turned, abs(sim.pose()[2]))
            runs[name] = (sim.pose(), enc, turned)
    (qx, _, _), q_enc, q_turn = runs["quiet"]
    assert qx / q_enc == pytest.approx(beam.wheel_radius_scale, abs=0.01)
    assert q_turn < 0.005
    assert runs["disturbed"][2] > 5 * q_turn  # the disturbance turned it


def test_a_robot_at_rest_stays_at_rest_whatever_the_disturbance(cfg: RunConfig) -> None:
    """The disturbance acts on motion: a stopped (watchdog, e-stop) robot does not creep."""
    beam = cfg.remote.plants.beam
    drive = WheelDrive(cfg.robot, beam, DT_S, np.random.default_rng(9), limit=True)
    for _ in range(500):
        drive.step(0.4, 0.3)
    for _ in range(2000):  # brake to a stop and stay there for 3 s
        left, right = drive.step(0.0, 0.0)
    assert abs(left) < 1e-9 and abs(right) < 1e-9
    poses = []
    for plant in (beam, _quiet(beam)):  # in pybullet: exactly as an undisturbed one
        with RobotSim(cfg.robot, DT_S, plant=plant, rng=np.random.default_rng(9)) as sim:
            for _ in range(1500):
                sim.step(0.0, 0.0)
            poses.append(sim.pose())
    assert poses[0] == poses[1]
