"""The run configuration: defaults, merging, units, and one-line errors naming the
key and the value."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from tp_common.config import (
    ConfigError,
    check_horizon,
    check_operator_start,
    load_config,
    parse_config,
    with_channel_update,
)
from tp_common.task import with_task_room


def test_user_file_names_only_what_differs(tmp_path: Path) -> None:
    f = tmp_path / "run.toml"
    f.write_text("[remote]\nrate_hz = 250\n[zenoh]\nrobot_id = 'r2'\n")
    cfg = load_config(f)
    assert cfg.remote.rate_hz == 250.0
    assert cfg.zenoh.robot_id == "r2"
    assert cfg.zenoh.namespace == "tp"  # from the default
    assert cfg.robot.track_width_m == pytest.approx(0.42)


def test_delay_in_steps_converts_at_the_step_rate() -> None:
    cfg = parse_config(
        {
            "channel": {
                "downlink": {"delay": {"model": "gaussian", "mean_steps": 50, "std_steps": 5}}
            }
        }
    )
    d = cfg.channel.downlink.delay
    assert (d.model, d.mean_s, d.std_s) == ("gaussian", pytest.approx(0.1), pytest.approx(0.01))


def test_constant_delay_needs_no_std() -> None:
    cfg = parse_config({"channel": {"downlink": {"delay": {"model": "constant", "mean_s": 0.05}}}})
    assert cfg.channel.downlink.delay.build().sample(None) == 0.05  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("user", "key", "value"),
    [
        ({"remote": {"rate_hz": 0}}, "remote.rate_hz", 0.0),
        ({"remote": {"rate_hz": "fast"}}, "remote.rate_hz", "fast"),
        ({"remote": {"bogus": 1}}, "remote.bogus", 1),
        ({"nosuch": {}}, "nosuch", {}),
        ({"channel": {"downlink": {"delay": {"std_s": -0.1}}}}, "channel.downlink.delay.std_s",
         -0.1),
        ({"channel": {"uplink": {"delay": {"model": "weibull"}}}}, "channel.uplink.delay.model",
         "weibull"),
        ({"channel": {"uplink": {"loss": {"model": "bernoulli", "prob": 1.5}}}},
         "channel.uplink.loss.prob", 1.5),
        ({"channel": {"uplink": {"loss": {"model": "burst"}}}}, "channel.uplink.loss.model",
         "burst"),
        ({"channel": {"uplink": {"duplicate_prob": -0.1}}}, "channel.uplink.duplicate_prob", -0.1),
        ({"channel": {"uplink": {"reorder": 1}}}, "channel.uplink.reorder", 1),
        ({"channel": {"uplink": {"delay": {"model": "trace", "trace_file": "/nonexistent.csv"}}}},
         "channel.uplink.delay.trace_file", "/nonexistent.csv"),
        ({"zenoh": {"mode": "mesh"}}, "zenoh.mode", "mesh"),
        ({"estimator": {"horizon_steps": 2.5}}, "estimator.horizon_steps", 2.5),
        ({"remote": {"seed": True}}, "remote.seed", True),
        ({"estimator": {"velocity_noise": [1e-3, 0.0, -1.0, 0.0]}}, "estimator.velocity_noise",
         (1e-3, 0.0, -1.0, 0.0)),
        ({"estimator": {"velocity_noise": [1e-3]}}, "estimator.velocity_noise", (1e-3,)),
        ({"estimator": {"command_gains": [0.97, 0.0]}}, "estimator.command_gains", (0.97, 0.0)),
        ({"estimator": {"command_gains": ["x", 1.0]}}, "estimator.command_gains[0]", "x"),
        ({"remote": {"interface": "ros"}}, "remote.interface", "ros"),
        ({"channel": {"interface": "dds"}}, "channel.interface", "dds"),
        ({"operator": {"interface": 2}}, "operator.interface", 2),
        ({"ros2": {"domain_id": 233}}, "ros2.domain_id", 233),
        ({"ros2": {"operator_domain_id": -1}}, "ros2.operator_domain_id", -1),
        ({"ros2": {"namespace": "robot 1"}}, "ros2.namespace", "robot 1"),
        ({"ros2": {"pose_topic": ""}}, "ros2.pose_topic", ""),
        ({"ros2": {"truth_topic": "a//b"}}, "ros2.truth_topic", "a//b"),
        ({"ros2": {"cmd_vel_type": "geometry_msgs/msg/Twist3"}}, "ros2.cmd_vel_type",
         "geometry_msgs/msg/Twist3"),
        ({"ros2": {"pose_type": "nav_msgs/msg/Path"}}, "ros2.pose_type", "nav_msgs/msg/Path"),
        ({"ros2": {"uplink_delay": "ping"}}, "ros2.uplink_delay", "ping"),
        ({"ros2": {"world_frame": ""}}, "ros2.world_frame", ""),
        ({"ros2": {"type_hashes": "no"}}, "ros2.type_hashes", "no"),
        ({"ros2": {"bogus": 1}}, "ros2.bogus", 1),
    ],
)  # fmt: skip
def test_bad_values_name_the_key_and_value(user: dict, key: str, value: object) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(user)
    assert info.value.key == key
    assert info.value.value == value
    assert "\n" not in str(info.value)


def test_a_model_that_is_not_a_name_or_numbers_that_overflow_are_config_errors() -> None:
    for delay, key in (
        ({"model": ["gamma"]}, "channel.downlink.delay.model"),
        ({"model": "gamma", "mean_steps": 10**400, "std_steps": 1}, "mean_steps"),
        ({"model": "gamma", "mean_steps": 1e308, "std_steps": 1e308}, "channel.downlink.delay"),
    ):
        with pytest.raises(ConfigError, match=re.escape(key)):
            parse_config({"channel": {"downlink": {"delay": delay}}})


def test_ros2_defaults_keep_the_native_protocol() -> None:
    cfg = load_config()
    assert (cfg.remote.interface, cfg.channel.interface, cfg.operator.interface) == ("native",) * 3
    assert (cfg.ros2.domain_id, cfg.ros2.operator_domain_id, cfg.ros2.namespace) == (0, 1, "")
    assert cfg.ros2.cmd_vel_type == "geometry_msgs/msg/Twist"
    assert cfg.ros2.pose_type == "geometry_msgs/msg/PoseStamped"


# -- bounds: what a configuration may make a process allocate or compute -------------


BOX = {"name": "b", "center_m": [1.0, 1.0], "size_m": [0.5, 0.5, 0.5], "yaw_rad": 0.0,
       "color_rgb": [0.5, 0.5, 0.5]}  # fmt: skip
PERSON = {"name": "p", "path_m": [[0.0, 0.0], [1.0, 0.0]], "speed_mps": 0.5, "loop": True,
          "radius_m": 0.2, "height_m": 1.7, "color_rgb": [1.0, 0.0, 0.0]}  # fmt: skip


@pytest.mark.parametrize(
    ("user", "key", "value"),
    [
        # A room 1e12 m wide hung the camera's renderer for minutes (issue 31).
        ({"remote": {"room": {"size_m": [1e12, 1e12]}}}, "remote.room.size_m", (1e12, 1e12)),
        ({"remote": {"room": {"origin_m": [-1e12, 0.0]}}}, "remote.room.origin_m", (-1e12, 0.0)),
        ({"remote": {"room": {"origin_m": [900.0, 0.0], "size_m": [200.0, 5.0]}}},
         "remote.room.size_m", (200.0, 5.0)),
        ({"remote": {"room": {"wall_height_m": 1e9}}}, "remote.room.wall_height_m", 1e9),
        ({"remote": {"room": {"boxes": [{**BOX, "size_m": [1e12, 1.0, 1.0]}]}}},
         "remote.room.boxes[0].size_m", (1e12, 1.0, 1.0)),
        ({"remote": {"room": {"boxes": [{**BOX, "center_m": [1e12, 0.0]}]}}},
         "remote.room.boxes[0].center_m", (1e12, 0.0)),
        ({"remote": {"room": {"people": [{**PERSON, "path_m": [[0.0, 0.0], [1e300, 0.0]]}]}}},
         "remote.room.people[0].path_m", ((0.0, 0.0), (1e300, 0.0))),
        ({"robot": {"base_length_m": 1e12}}, "robot.base_length_m", 1e12),
        # 4e9 tried to allocate 89 GiB (issue 31).
        ({"estimator": {"horizon_steps": 4_000_000_000}}, "estimator.horizon_steps",
         4_000_000_000),
        ({"estimator": {"horizon_steps": 2001}}, "estimator.horizon_steps", 2001),
        # 2**63 - 1 legs were accepted, and planned leg by leg (issue 31).
        ({"operator": {"raster": {"legs": 2**63 - 1}}}, "operator.raster.legs", 2**63 - 1),
        ({"operator": {"raster": {"leg_m": 1e12}}}, "operator.raster.leg_m", 1e12),
        # A scan at a micrometre a second would take a year, planned a command a tick.
        ({"operator": {"raster": {"linear_mps": 1e-6}}}, "operator.raster.legs", 4),
        ({"remote": {"rate_hz": 1e9, "truth_rate_hz": 1e9}}, "remote.rate_hz", 1e9),
        ({"operator": {"rate_hz": 1e9, "command_rate_hz": 50.0}}, "operator.rate_hz", 1e9),
        # numpy's default_rng refused them at run time.
        ({"remote": {"seed": -1}}, "remote.seed", -1),
        ({"channel": {"seed": -1}}, "channel.seed", -1),
        ({"operator": {"ui": {"speed_steps": [1.0] * 1001}}}, "operator.ui.speed_steps",
         "1001 items"),
        # A section that is not a table crashed the steps conversion.
        ({"remote": 5}, "remote", 5),
    ],
)  # fmt: skip
def test_sizes_and_counts_are_bounded(user: dict, key: str, value: object) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(user)
    assert (info.value.key, info.value.value) == (key, value)
    assert "\n" not in str(info.value)


def test_a_horizon_derived_beyond_the_bound_is_refused_for_the_operator() -> None:
    """A delay of 1000 s derives a horizon of half a million ticks (an AS-EKF of
    them would want terabytes): the operator refuses it before it starts, the
    channel may still be told it while it runs (the operator's horizon is set)."""
    long = {"channel": {"downlink": {"delay": {"model": "constant", "mean_s": 1000.0}}}}
    cfg = parse_config(long)
    with pytest.raises(ConfigError) as info:
        check_operator_start(cfg)
    assert (info.value.key, info.value.value) == ("estimator.horizon_steps", 0)
    check_horizon(parse_config({**long, "estimator": {"horizon_steps": 600}}))
    assert with_channel_update(load_config(), long["channel"]).channel.downlink.delay.mean_s == 1000


def test_the_bounds_keep_what_the_shipped_runs_use() -> None:
    cfg = parse_config({"estimator": {"horizon_steps": 2000},
                        "operator": {"raster": {"legs": 40}},
                        "remote": {"room": {"origin_m": [-500.0, -500.0],
                                            "size_m": [1000.0, 1000.0]}}})  # fmt: skip
    assert cfg.estimator.horizon_steps == 2000
    # A delay of 1 s still derives its horizon (the sweep's longest).
    check_horizon(parse_config({"channel": {"downlink": {"delay": {"model": "gaussian",
                                                                   "mean_s": 1.0,
                                                                   "std_s": 0.01}}}}))  # fmt: skip


# -- files the configuration names: read bounded, one line when they cannot be ------


def _bad_files(tmp_path: Path) -> dict[str, Path]:
    """Files no configuration may be: a directory, an endless device, a FIFO with
    no writer, a symlink loop, bytes that are not UTF-8, a file too big, a missing one."""
    (tmp_path / "dir").mkdir()
    os.mkfifo(tmp_path / "fifo")
    (tmp_path / "loop").symlink_to(tmp_path / "loop2")
    (tmp_path / "loop2").symlink_to(tmp_path / "loop")
    (tmp_path / "binary").write_bytes(b"\xff\xfe\x00\x01" * 64)
    (tmp_path / "big").write_text("# " + "x" * (1 << 20) + "\n")
    return {
        "directory": tmp_path / "dir",
        "device": Path("/dev/zero"),
        "fifo": tmp_path / "fifo",
        "symlink loop": tmp_path / "loop",
        "binary": tmp_path / "binary",
        "too big": tmp_path / "big",
        "missing": tmp_path / "missing",
    }


def test_a_config_path_that_is_not_a_config_file_is_one_line(tmp_path: Path) -> None:
    for what, path in _bad_files(tmp_path).items():
        with pytest.raises(ConfigError) as info:
            load_config(path)
        assert (info.value.key, info.value.value) == ("--config", str(path)), what
        assert "\n" not in str(info.value), what


def test_files_the_config_names_are_read_bounded(tmp_path: Path) -> None:
    """A calibration, a task or a trace of /dev/zero read until memory ran out
    (issue 31); each bad file is now one ConfigError naming the key."""
    for what, path in _bad_files(tmp_path).items():
        for user, key in (
            ({"estimator": {"calibration": str(path)}}, "estimator.calibration"),
            ({"operator": {"task": {"file": str(path)}}}, "operator.task.file"),
            ({"channel": {"downlink": {"delay": {"model": "trace", "trace_file": str(path)}}}},
             "channel.downlink.delay.trace_file"),
        ):  # fmt: skip
            with pytest.raises(ConfigError) as info:
                with_task_room(parse_config(user))  # the loader, then the task's room
            assert (info.value.key, info.value.value) == (key, str(path)), (what, key)
            assert "\n" not in str(info.value), (what, key)


def test_a_toml_file_nested_too_deeply_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "deep.toml"
    f.write_text("[remote]\nseed = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ConfigError, match="nested deeper"):
        load_config(f)
    f.write_text("[remote]\nseed = " + "[" * 40 + "]" * 40 + "\n")
    with pytest.raises(ConfigError, match="nested deeper"):
        load_config(f)


def test_the_operator_files_are_checked_and_nothing_is_made(tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("x")
    for out_dir in (tmp_path / "afile" / "runs", Path("/proc/tp-no-such/runs")):
        cfg = parse_config({"operator": {"out_dir": str(out_dir)}})
        with pytest.raises(ConfigError) as info:
            check_operator_start(cfg)
        assert (info.value.key, info.value.value) == ("operator.out_dir", str(out_dir))
    fresh = tmp_path / "new" / "runs"
    check_operator_start(parse_config({"operator": {"out_dir": str(fresh)}}))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]  # nothing made, or left
    missing = tmp_path / "missing.csv"
    cfg = parse_config({"operator": {"source": "waypoints", "out_dir": str(fresh),
                                     "waypoints": {"file": str(missing)}}})  # fmt: skip
    with pytest.raises(ConfigError) as info:
        check_operator_start(cfg)
    assert (info.value.key, info.value.value) == ("operator.waypoints.file", str(missing))
