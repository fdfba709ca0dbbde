"""The task study's offline closed loop: the live operator's loop and an
operator model driving the plant over the channel's delay models."""

from __future__ import annotations

import numpy as np
import pytest

from tp_common.config import parse_config
from tp_lab.experiment import load_experiment
from tp_lab.task import run_task_offline, task_config


def _cfg(delay_s: float, display: str, task: str = "config/tasks/stop.toml"):
    delay = {"model": "constant", "mean_s": delay_s}
    cfg = parse_config({
        "operator": {"source": "move_and_wait", "settle_s": 2.5, "task": {"file": task}},
        "estimator": {"run": ["measured"]},
        "channel": {"uplink": {"delay": delay}, "downlink": {"delay": delay}},
    })  # fmt: skip
    return task_config(cfg, display, "move_and_wait")


def test_without_delay_the_model_stops_on_the_mark_without_waiting() -> None:
    oc = run_task_offline(_cfg(0.0, "delayed"), np.random.default_rng(0))
    m = oc.metrics
    assert m["completed"] == 1.0 and m["collisions"] == 0 and m["stops"] == 0
    # 2 m at up to 0.5 m/s, accelerating and braking: a few seconds.
    assert 4.0 < m["completion_time_s"] < 10.0
    # Past the mark by what a reaction time (0.25 s) and the wheels' lag (0.15 s)
    # add to the braking it planned: at most 0.25 m.
    assert m["final_error_mm"] < 250.0
    assert m["driver_waits"] == 0


def test_on_the_delayed_pose_the_model_moves_and_waits_on_the_landing_pose_it_does_not() -> None:
    delayed = run_task_offline(_cfg(0.25, "delayed"), np.random.default_rng(0)).metrics
    landing = run_task_offline(_cfg(0.25, "landing"), np.random.default_rng(0)).metrics
    assert delayed["completed"] == landing["completed"] == 1.0
    assert delayed["stops"] >= 2 and delayed["driver_waits"] >= 2
    assert landing["stops"] == 0 and landing["driver_waits"] == 0
    assert delayed["completion_time_s"] > landing["completion_time_s"] + 2.0


def test_an_offline_task_run_is_deterministic_for_a_seed() -> None:
    a = run_task_offline(_cfg(0.1, "asekf"), np.random.default_rng(3))
    b = run_task_offline(_cfg(0.1, "asekf"), np.random.default_rng(3))
    np.testing.assert_array_equal(a.truth, b.truth)
    assert a.metrics == b.metrics


def test_the_task_experiment_file_parses_into_its_scenarios() -> None:
    exp = load_experiment("config/experiments/task.toml")
    assert exp.task == "config/tasks/course.toml" and exp.driver == "move_and_wait"
    assert exp.displays == ("delayed", "ekf", "asekf", "asekf_dyn", "landing")
    delays = [sc.cfg.channel.downlink.delay.mean_s for sc in exp.scenarios]
    assert delays == [0.0, 0.1, 0.25, 0.5, 1.0]
    ups = [sc.cfg.channel.uplink.delay.mean_s for sc in exp.scenarios]
    assert ups == delays
    assert all(sc.cfg.operator.source == "move_and_wait" for sc in exp.scenarios)
    # The course's doorway is in every scenario's room.
    assert all("door_wall_west" in {b.name for b in sc.cfg.remote.room.boxes}
               for sc in exp.scenarios)  # fmt: skip


def test_a_bad_display_in_a_task_experiment_is_refused() -> None:
    from tp_common.config import ConfigError
    from tp_lab.experiment import parse_experiment

    with pytest.raises(ConfigError, match=r"experiment\.displays"):
        parse_experiment({"experiment": {"task": "config/tasks/stop.toml", "displays": ["x"]}})
    with pytest.raises(ConfigError, match=r"operator\.task\.file"):
        parse_experiment({"experiment": {"task": "config/tasks/missing.toml"}})


def test_driver_override_applies_to_every_scenario_and_needs_a_task_study(capsys) -> None:
    from tp_lab.experiment import main, with_driver

    exp = with_driver(load_experiment("config/experiments/task.toml"), "pursuit")
    assert exp.driver == "pursuit"
    assert all(sc.cfg.operator.source == "pursuit" for sc in exp.scenarios)
    assert main(["config/experiments/table1.toml", "--driver", "pursuit"]) == 2
    assert "--driver" in capsys.readouterr().err


def test_the_task_table_marks_runs_not_completed() -> None:
    from tp_lab.experiment import format_task_table

    exp = load_experiment("config/experiments/task_live.toml")
    stat = {"mean": 1.0, "std": 0.0, "per_seed": [1.0]}
    gave_up = {**stat, "mean": None}
    row = {"completion_time_s": gave_up, "collisions": stat, "path_error_rmse_mm": stat,
           "stops": stat, "final_error_mm": stat, "completed": {**stat, "mean": 0.0}}  # fmt: skip
    results = {"d0": {"delay_each_way_s": 0.0, "displays": dict.fromkeys(exp.displays, row)}}
    lines = format_task_table(exp, results).splitlines()[3:]
    assert len(lines) == len(exp.displays)
    assert all(line.split()[2] == "-" and line.endswith("0%") for line in lines)
