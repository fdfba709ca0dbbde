"""The run configuration: defaults, merging, units, and one-line errors naming the
key and the value."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tp_common.config import ConfigError, load_config, parse_config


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
