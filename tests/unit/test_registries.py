"""One table per extension point (estimators, command sources, display modes,
delay models): each entry is complete, and what names, draws or validates a
member reads the table, so nothing can drift from it (issue 28)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from estimator.base import EstimatorBase
from operator_site.estimators import ESTIMATORS, KINEMATIC, make_estimators
from operator_site.names import check_names
from operator_site.shown import DISPLAYS, pose_styles
from operator_site.sources import SOURCES, TASK_DRIVERS
from operator_site.web.control import hello_message
from tp_common.config import ConfigError, parse_config
from tp_common.model.delays import DELAY_MODELS, ConstantDelay
from tp_lab.experiment import LABELS, _figure_colors

CFG = parse_config({})


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_every_estimator_entry_builds_and_is_named_and_coloured(name: str) -> None:
    entry = ESTIMATORS[name]
    assert entry.label and entry.short_label
    assert len(entry.colour) == 3 and all(0 <= c <= 255 for c in entry.colour)
    est = make_estimators(CFG.estimator, np.zeros(3), 0.002, ConstantDelay(0.04).cdf, [name])
    assert isinstance(est[name], EstimatorBase)
    assert (name in KINEMATIC) == entry.kinematic


def test_the_estimators_are_told_apart_on_the_display() -> None:
    colours = [e.colour for e in ESTIMATORS.values()]
    assert len(set(colours)) == len(colours)
    assert len({e.label for e in ESTIMATORS.values()}) == len(ESTIMATORS)


def test_the_display_the_console_and_the_lab_read_the_estimators_table() -> None:
    styles = pose_styles()
    hello = json.loads(hello_message(CFG, "p"))["poses"]
    figure = _figure_colors()
    for name, entry in ESTIMATORS.items():
        assert styles[name] == (entry.label, entry.colour)
        assert hello[name] == {"label": entry.label, "color": "rgb({},{},{})".format(*entry.colour)}
        assert LABELS[name] == entry.short_label and name in figure
    assert {"truth", "landing"} <= set(hello)


def test_the_rerun_display_reads_the_table() -> None:
    code = (
        "import json; from operator_site.display import COLORS, LABELS;"
        "print(json.dumps([sorted(COLORS), sorted(LABELS)]))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    colours, labels = json.loads(out.stdout)
    assert set(ESTIMATORS) <= set(colours) and set(ESTIMATORS) <= set(labels)


@pytest.mark.parametrize("name", list(DISPLAYS))
def test_every_display_mode_draws_a_registered_estimator(name: str) -> None:
    d = DISPLAYS[name]
    assert d.estimator in ESTIMATORS and d.label


def test_every_command_source_is_labelled_and_the_task_drivers_are_flagged() -> None:
    assert all(callable(e.factory) and e.label for e in SOURCES.values())
    assert set(TASK_DRIVERS) == {"pursuit", "move_and_wait"}


def test_every_delay_model_is_registered_under_its_name_with_a_label_and_a_colour() -> None:
    for n, m in DELAY_MODELS.items():
        assert m.name == n and m.label
        assert len(m.colour) == 3 and all(0 <= c <= 255 for c in m.colour)
    assert len({m.colour for m in DELAY_MODELS.values()}) == len(DELAY_MODELS)


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"estimator": {"run": ["ekf", "psychic"]}}, "estimator.run"),
        ({"operator": {"source": "telepathy"}}, "operator.source"),
        ({"operator": {"task": {"display": "psychic"}}}, "operator.task.display"),
    ],
)
def test_the_operator_refuses_an_unregistered_name_in_one_line(table: dict, key: str) -> None:
    cfg = parse_config(table)  # the loader checks the shape only
    with pytest.raises(ConfigError) as info:
        check_names(cfg)
    assert info.value.key == key and "\n" not in str(info.value)
    check_names(CFG)


def test_an_unregistered_estimator_stops_tp_operator_with_exit_2(tmp_path) -> None:
    conf = tmp_path / "run.toml"
    conf.write_text(f'[estimator]\nrun = ["psychic"]\n[operator]\nout_dir = "{tmp_path}/runs"\n')
    out = subprocess.run([sys.executable, "-m", "operator_site", "--config", str(conf)],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert out.returncode == 2, out.stderr
    assert "estimator.run" in out.stderr and "psychic" in out.stderr
