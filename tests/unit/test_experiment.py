"""tp-experiment's files on their own: trajectory CSVs round-trip, bad ones name the
row and column, and an interrupted run leaves nothing half written; its offline
runs: scheduled longest first, each estimator independent of the others."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from estimator.base import Estimator
from operator_site.estimators import make_estimators
from tp_common.trajectory import Trajectory, TrajectoryError, read_trajectory, write_trajectory
from tp_lab import experiment as ex
from tp_lab.offline import late_measurements, run_estimators, simulate_trajectory

SMALL = """
[experiment]
name = "small"
seeds = 2
estimators = ["measured", "ekf", "asekf", "replay"]

[base.operator.raster]
legs = 1
leg_m = 0.6

[[scenario]]
name = "certain"
paper = { ekf = 114.82, asekf = 30.84, improvement = 73.15 }
[scenario.config.channel.downlink.delay]
model = "constant"
mean_steps = 50

[[scenario]]
name = "gamma"
[scenario.config.channel.downlink.delay]
model = "gamma"
mean_steps = 50
std_steps = 10
"""


def test_trajectory_csv_round_trip(tmp_path: Path) -> None:
    t = np.linspace(0, 1, 11)
    traj = Trajectory(np.column_stack([t, 2 * t, 0.1 * t]), np.full((10, 2), [0.3, 0.1]), 0.1)
    write_trajectory(tmp_path / "t.csv", traj)
    back = read_trajectory(tmp_path / "t.csv")
    np.testing.assert_allclose(back.truth, traj.truth, atol=1e-6)
    np.testing.assert_allclose(back.commands, traj.commands, atol=1e-6)
    assert back.dt_s == pytest.approx(0.1)


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ("t,x,y,yaw,linear\n0,0,0,0,0\n", "missing column(s): angular"),
        ("t,x,y,yaw,linear,angular\n0,0,0,0,0,0\n0.1,nan,0,0,0,0\n", "row 3, column x"),
        ("t,x,y,yaw,linear,angular\n0,0,0,0,0,0\n0.1,0,0,0,fast,0\n", "row 3, column linear"),
        ("t,x,y,yaw,linear,angular\n0,0,0,0,0,0\n0.1,0,0,0,0,0\n0.1,0,0,0,0,0\n",
         "row 4, column t: time does not increase"),
        ("t,x,y,yaw,linear,angular\n0,0,0,0,0,0\n", "at least two rows"),
    ],
)  # fmt: skip
def test_bad_trajectory_files_name_row_and_column(tmp_path: Path, body: str, message: str) -> None:
    f = tmp_path / "bad.csv"
    f.write_text(body)
    with pytest.raises(TrajectoryError) as info:
        read_trajectory(f)
    assert message in str(info.value)


# A scenario's own outputs are written while the other runs go on; the table's
# after all of them.
@pytest.mark.parametrize("writer", ["write_scenario_outputs", "write_csv"])
def test_an_interrupted_run_leaves_nothing_half_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, writer: str
) -> None:
    exp = ex.parse_experiment(__import__("tomllib").loads(SMALL.replace("seeds = 2", "seeds = 1")))

    def boom(*_a: object, **_k: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(ex, writer, boom)
    with pytest.raises(KeyboardInterrupt):
        ex.run_experiment(exp, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    assert list(tmp_path.iterdir()) == []  # no temporary directory left behind


def test_offline_seed_zero_runs_first_and_longest_first() -> None:
    """Each scenario's seed 0 starts first (its outputs are written while the rest
    run); within that, and among the others, the longest runs (the uncertain
    delay's longer horizon) start first."""
    exp = ex.parse_experiment(__import__("tomllib").loads(SMALL))
    jobs = [(sc, seed) for sc in exp.scenarios for seed in range(exp.seeds)]
    order = [(sc.name, seed) for sc, seed in ex._schedule(jobs, None)]
    assert order == [("gamma", 0), ("certain", 0), ("gamma", 1), ("certain", 1)]


def test_an_estimator_gives_the_same_estimates_run_alone_or_with_the_others() -> None:
    """run_estimators runs each estimator over the whole trajectory in turn: the
    estimates must not depend on which others run beside it."""
    exp = ex.parse_experiment(__import__("tomllib").loads(SMALL))
    sc = exp.scenarios[1]
    rng = np.random.default_rng(5)
    dt = 1.0 / sc.cfg.remote.rate_hz
    commands = np.column_stack([np.full(600, 0.3), 0.5 * np.sin(np.arange(600) / 40)])
    traj = simulate_trajectory(commands, dt, rng)
    delay = sc.cfg.channel.downlink.delay.build()
    arrivals = late_measurements(traj, delay, rng)
    names = ["measured", "ekf", "asekf", "asekf_dyn", "asekf_pmf", "replay", "dead_reckoning"]

    def estimators(only: list[str]) -> dict[str, Estimator]:
        return make_estimators(sc.cfg.estimator, traj.truth[0], dt, delay.cdf, only)

    together = run_estimators(estimators(names), traj, arrivals)
    for n in names:
        alone = run_estimators(estimators([n]), traj, arrivals)[n]
        np.testing.assert_array_equal(alone, together[n], err_msg=n)


@pytest.mark.parametrize(
    ("raw", "key"),
    [
        ({"experiment": 5}, "experiment"),
        ({"experiment": {"estimators": 5}}, "experiment.estimators"),
        ({"experiment": {"name": {"a": 1}}}, "experiment.name"),
        ({"experiment": {"name": "../../elsewhere"}}, "experiment.name"),
        ({"experiment": {"trajectory": 5}}, "experiment.trajectory"),
        ({"experiment": {"seeds": 10**18}}, "experiment.seeds"),
        ({"experiment": {"slip_std": [float("inf"), 0.0, 0.0]}}, "experiment.slip_std"),
        ({"experiment": {"task": "config/tasks/course.toml", "displays": 5}},
         "experiment.displays"),
        ({"experiment": {"task": "/dev/zero"}}, "base.operator.task.file"),
        ({"base": 5}, "base"),
        ({"base": {"remote": {"room": {"size_m": [1e12, 1e12]}}}}, "base.remote.room.size_m"),
        ({"scenario": [1]}, "scenario[0]"),
        ({"scenario": [{"name": ["a"]}]}, "scenario[0].name"),
        ({"scenario": [{"name": "a", "config": 5}]}, "scenario.a.config"),
        ({"scenario": [{"name": "a", "paper": {"x": "y"}}]}, "scenario.a.paper.x"),
        ({"scenario": [{"name": "a", "label": {"x": 1}}]}, "scenario.a.label"),
        ({"sweep": 5}, "sweep"),
        ({"sweep": {"key": "remote.seed", "values": ["a"]}}, "sweep.values[0]"),
        ({"sweep": {"key": "remote.seed", "values": list(range(100_000))}}, "scenario"),
        ({"scenario": [{"name": f"s{i}"} for i in range(100_000)]}, "scenario"),
    ],
)  # fmt: skip
def test_a_bad_experiment_file_is_one_config_error_naming_the_key(raw: dict, key: str) -> None:
    """Wrong types crashed the parser (TypeError, AttributeError, ValueError), and
    100 000 scenarios or seeds were taken on (each scenario a whole config)."""
    with pytest.raises(ex.ConfigError) as info:
        ex.parse_experiment(raw)
    assert info.value.key == key
    assert "\n" not in str(info.value)


def test_a_swept_integer_key_keeps_its_values_integers() -> None:
    exp = ex.parse_experiment({"sweep": {"key": "remote.seed", "values": [1, 2]}})
    assert [sc.cfg.remote.seed for sc in exp.scenarios] == [1, 2]


def test_a_scenario_whose_horizon_cannot_be_derived_is_refused() -> None:
    long = {"channel": {"downlink": {"delay": {"model": "constant", "mean_s": 1000.0}}}}
    with pytest.raises(ex.ConfigError) as info:
        ex.parse_experiment({"scenario": [{"name": "far", "config": long}]})
    assert info.value.key == "scenario.far.estimator.horizon_steps"
