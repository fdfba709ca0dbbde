"""asekf_dyn: the AS-EKF on the velocity-response model learns a plant's lag and
gains from delayed poses, beats the kinematic AS-EKF on it, and with known
parameters agrees with its replay reference."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from estimator.asekf import AsEkf
from estimator.asekf_dyn import AsEkfDyn
from estimator.replay_dyn import ReplayDynEkf
from operator_site.estimators import make_estimators
from tp_common.config import ConfigError, PlantConfig, RunConfig, parse_config
from tp_common.model.delays import ConstantDelay
from tp_common.model.drive import DriveLimiter
from tp_common.model.plant import Plant

DT_S = 0.002
LAG = 50  # 0.1 s, the paper's delay
NOISE = np.array([1.892e-3, 1.892e-3, 1e-3])  # the paper's motion capture


def _commands(rng: np.random.Generator, ticks: int) -> np.ndarray:
    """A person driving: a new (v, w) step every half second."""
    hold = 250
    steps = np.column_stack(
        [rng.uniform(0.0, 0.4, ticks // hold + 1), rng.uniform(-0.6, 0.6, ticks // hold + 1)]
    )
    return np.repeat(steps, hold, axis=0)[:ticks]


def _run(
    cfg: RunConfig, plant_cfg: PlantConfig, ests: dict[str, object], ticks: int, seed: int
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Truth through ``plant_cfg`` and each estimator's track, fed the commands as
    the driver applies them and every pose ``LAG`` ticks late."""
    rng = np.random.default_rng(seed)
    sent = _commands(rng, ticks)
    plant = Plant(cfg.robot, plant_cfg, DT_S, np.random.default_rng(seed + 1))
    limiter = DriveLimiter(cfg.robot)
    applied = np.array([limiter.step(float(v), float(w), DT_S) for v, w in sent])
    truth = plant.run(sent)
    z = truth + rng.normal(0.0, NOISE, truth.shape)
    tracks = {n: np.zeros((ticks + 1, 3)) for n in ests}
    for t in range(1, ticks + 1):
        for n, e in ests.items():
            e.predict(applied[t - 1], DT_S)  # type: ignore[attr-defined]
            if t >= LAG:
                e.update(z[t - LAG], LAG)  # type: ignore[attr-defined]
            tracks[n][t] = e.x  # type: ignore[attr-defined]
    return truth, tracks


def _rmse_mm(track: np.ndarray, truth: np.ndarray) -> float:
    d = track[:, :2] - truth[:, :2]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))) * 1e3)


def _estimators(cfg: RunConfig, names: list[str], **dynamics: object) -> dict[str, object]:
    est_cfg = dataclasses.replace(
        cfg.estimator, dynamics=dataclasses.replace(cfg.estimator.dynamics, **dynamics)
    )
    return dict(make_estimators(est_cfg, np.zeros(3), DT_S, ConstantDelay(LAG * DT_S).cdf, names))


def test_it_learns_a_plants_lag_and_gains_online_and_beats_the_asekf(cfg: RunConfig) -> None:
    # A plant the prior (0.1 s, unit gains) is wrong about: a slower loop and
    # 5 % small tyres, with the beam profile's disturbance.
    plant_cfg = dataclasses.replace(
        cfg.remote.plants.beam, wheel_lag_s=0.2, wheel_radius_scale=0.95
    )
    ests = _estimators(cfg, ["asekf", "asekf_dyn"], source="online")
    truth, tracks = _run(cfg, plant_cfg, ests, 10_000, seed=4)
    dyn = ests["asekf_dyn"]
    assert isinstance(dyn, AsEkfDyn) and dyn.learn
    tau, gv, gw = dyn.response
    assert tau == pytest.approx(0.2, rel=0.2)
    # The gains to 2 % (the disturbance's correlated 3 % speed error is what is
    # left): most of the prior's 5 % error is learned.
    assert gv == pytest.approx(0.95, abs=0.02)
    assert gw == pytest.approx(0.95, abs=0.02)
    half = len(truth) // 2  # after it has learned
    e_dyn = _rmse_mm(tracks["asekf_dyn"][half:], truth[half:])
    e_kin = _rmse_mm(tracks["asekf"][half:], truth[half:])
    assert e_dyn < 0.5 * e_kin, (e_dyn, e_kin)


def test_it_learns_that_an_ideal_plant_has_no_lag(cfg: RunConfig) -> None:
    ests = _estimators(cfg, ["asekf", "asekf_dyn"], source="online")
    truth, tracks = _run(cfg, cfg.remote.plants.ideal, ests, 6_000, seed=5)
    tau, gv, gw = ests["asekf_dyn"].response  # type: ignore[attr-defined]
    assert tau < 0.03 and gv == pytest.approx(1.0, abs=0.01) and gw == pytest.approx(1.0, abs=0.01)
    half = len(truth) // 2
    e_dyn = _rmse_mm(tracks["asekf_dyn"][half:], truth[half:])
    assert e_dyn <= 1.2 * _rmse_mm(tracks["asekf"][half:], truth[half:])


def test_with_calibrated_parameters_it_equals_replay_dyn(cfg: RunConfig) -> None:
    """Known lag, known response: the AS-EKF's augmented state and the replay of
    history are the same filter up to the replay's re-linearisation, which is
    second order in the corrections: under a micrometre here (measured: 7e-8 m),
    not the 1e-9 of a linear model."""
    plant_cfg = dataclasses.replace(
        cfg.remote.plants.beam, disturbance_speed_rel=0.0, disturbance_curvature_per_m=0.0
    )
    ests = _estimators(
        cfg, ["asekf_dyn", "replay_dyn"], source="calibration", lag_s=plant_cfg.wheel_lag_s,
        linear_gain=plant_cfg.wheel_radius_scale, angular_gain=plant_cfg.wheel_radius_scale,
    )  # fmt: skip
    assert isinstance(ests["replay_dyn"], ReplayDynEkf) and not ests["asekf_dyn"].learn  # type: ignore[attr-defined]
    truth, tracks = _run(cfg, plant_cfg, ests, 3_000, seed=6)
    np.testing.assert_allclose(tracks["asekf_dyn"], tracks["replay_dyn"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(
        ests["asekf_dyn"].P,
        ests["replay_dyn"].P,
        rtol=0,
        atol=1e-10,  # type: ignore[attr-defined]
    )
    assert _rmse_mm(tracks["asekf_dyn"], truth) < 2.0


def test_calibrated_without_lag_or_scale_error_it_predicts_as_the_asekf(cfg: RunConfig) -> None:
    est = _estimators(cfg, ["asekf_dyn"], source="calibration", lag_s=0.0)["asekf_dyn"]
    kin = AsEkf(
        np.zeros(3), P0=np.eye(3) * 1e-4, Q=np.eye(3) * 1e-9, R=np.eye(3) * 1e-6, horizon_steps=60
    )
    rng = np.random.default_rng(7)
    for u in _commands(rng, 1000):
        est.predict(u, DT_S)  # type: ignore[attr-defined]
        kin.predict(u, DT_S)
    np.testing.assert_allclose(est.x, kin.x, rtol=0, atol=1e-12)  # type: ignore[attr-defined]


def test_the_dynamics_source_is_checked(cfg: RunConfig) -> None:
    with pytest.raises(ConfigError, match=r"estimator\.dynamics\.source"):
        parse_config({"estimator": {"dynamics": {"source": "guess"}}})
    online = _estimators(cfg, ["asekf_dyn"], source="online")["asekf_dyn"]
    fixed = _estimators(cfg, ["asekf_dyn"], source="calibration")["asekf_dyn"]
    assert online.learn and not fixed.learn  # type: ignore[attr-defined]
