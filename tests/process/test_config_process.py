"""The configuration from the console scripts: the default loads from any
directory, and a bad config exits 2 with one line.

Every bad input of the table below (the malformed files of issue 31, and what a
careless user or an attacker would try: directories, endless devices, symlink
loops, bytes that are not text, sizes that would exhaust memory) is run
against the real console scripts. Each must exit with status 2 at once, before
anything starts: exactly one line on stderr naming the key, nothing on stdout,
and no run folder (nor robot state) left behind. A timeout on every process
makes a hang fail instead of hanging the suite.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

#: Longest a refusal may take (s): the scripts' imports on a busy machine; a hang
#: (the huge room rendered for over 12 minutes) is far beyond it.
REFUSAL_TIMEOUT_S = 60.0

#: The console scripts that load a run configuration, and those of them that
#: check the operator's own files (out_dir, the waypoints) before starting.
RUN_SCRIPTS = ("remote_site", "channel", "operator_site", "tp_common.launch")
OPERATOR_SCRIPTS = ("operator_site", "tp_common.launch")


def test_default_config_loads_from_any_directory(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-c", "from tp_common.config import load_config; "
         "print(load_config().remote.rate_hz)"],
        cwd=tmp_path, capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert out.stdout.strip() == "500.0"


@pytest.mark.parametrize("script", ["remote_site", "channel", "operator_site", "tp_common.launch"])
def test_bad_config_exits_2_with_one_line(tmp_path: Path, script: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text("[channel.downlink.delay]\nstd_s = -1.0\n")
    out = subprocess.run(
        [sys.executable, "-m", script, "--config", str(f)], capture_output=True, text=True,
        timeout=60,
    )  # fmt: skip
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert "channel.downlink.delay.std_s" in lines[0] and "-1.0" in lines[0]


def _config(text: str) -> Callable[[Path], list[str]]:
    """A bad input that is a config file with ``text`` (``{tmp}``: the test's folder)."""

    def argv(tmp: Path) -> list[str]:
        f = tmp / "bad.toml"
        f.write_text(text.replace("{tmp}", str(tmp)))
        return ["--config", str(f)]

    return argv


def _config_path(make: Callable[[Path], Path]) -> Callable[[Path], list[str]]:
    """A bad input that is a path given as ``--config``, made by ``make``."""
    return lambda tmp: ["--config", str(make(tmp))]


def _directory(tmp: Path) -> Path:
    (tmp / "a-directory").mkdir()
    return tmp / "a-directory"


def _symlink_loop(tmp: Path) -> Path:
    (tmp / "loop").symlink_to(tmp / "loop2")
    (tmp / "loop2").symlink_to(tmp / "loop")
    return tmp / "loop"


def _binary(tmp: Path) -> Path:
    (tmp / "binary.toml").write_bytes(bytes(range(256)) * 16)
    return tmp / "binary.toml"


def _fifo(tmp: Path) -> Path:
    os.mkfifo(tmp / "fifo")
    return tmp / "fifo"


#: name: (the script's arguments in the test's folder, the key its line names,
#: the scripts that must refuse it).
BAD_INPUTS: dict[str, tuple[Callable[[Path], list[str]], str, tuple[str, ...]]] = {
    # The cases of issue 31, item 8 and item 10.
    "huge room": (_config("[remote.room]\nsize_m = [1e12, 1e12]\n"), "remote.room.size_m",
                  RUN_SCRIPTS),
    "config is a directory": (_config_path(_directory), "--config", RUN_SCRIPTS),
    "task file is /dev/zero": (_config('[operator.task]\nfile = "/dev/zero"\n'),
                               "operator.task.file", RUN_SCRIPTS),
    "missing waypoints file": (_config('[operator]\nsource = "waypoints"\nout_dir = "{tmp}/runs"\n'
                                       '[operator.waypoints]\nfile = "{tmp}/missing.csv"\n'),
                               "operator.waypoints.file", OPERATOR_SCRIPTS),
    "unwritable out_dir": (_config('[operator]\nout_dir = "{tmp}/bad.toml/runs"\n'),
                           "operator.out_dir", OPERATOR_SCRIPTS),
    "trace_file is /dev/zero": (_config('[channel.downlink.delay]\nmodel = "trace"\n'
                                        'trace_file = "/dev/zero"\n'),
                                "channel.downlink.delay.trace_file", RUN_SCRIPTS),
    "calibration is /dev/zero": (_config('[estimator]\ncalibration = "/dev/zero"\n'),
                                 "estimator.calibration", RUN_SCRIPTS),
    "horizon_steps = 4e9": (_config("[estimator]\nhorizon_steps = 4000000000\n"),
                            "estimator.horizon_steps", RUN_SCRIPTS),
    "raster.legs = 2**63-1": (_config("[operator.raster]\nlegs = 9223372036854775807\n"),
                              "operator.raster.legs", RUN_SCRIPTS),
    # More of the same kind.
    "config is /dev/zero": (_config_path(lambda tmp: Path("/dev/zero")), "--config",
                            RUN_SCRIPTS),
    "config is a FIFO": (_config_path(_fifo), "--config", ("tp_common.launch",)),
    "config is a symlink loop": (_config_path(_symlink_loop), "--config", ("tp_common.launch",)),
    "config is binary": (_config_path(_binary), "--config", ("tp_common.launch",)),
    "a section is not a table": (_config("remote = 5\n"), "remote", ("tp_common.launch",)),
    "a delay that derives a huge horizon": (_config('[channel.downlink.delay]\nmodel = '
                                                    '"constant"\nmean_s = 1000.0\n'),
                                            "estimator.horizon_steps", ("tp_common.launch",)),
    "negative seed": (_config("[remote]\nseed = -1\n"), "remote.seed", ("remote_site",)),
    "negative channel seed": (_config("[channel]\nseed = -1\n"), "channel.seed", ("channel",)),
    "operator at 1 GHz": (_config("[operator]\nrate_hz = 1e9\n"), "operator.rate_hz",
                          ("operator_site",)),
    "--zenoh-config is /dev/zero": (lambda tmp: ["--zenoh-config", "/dev/zero"],
                                    "--zenoh-config", RUN_SCRIPTS),
}  # fmt: skip


def _refuses(
    script: str, argv: list[str], tmp: Path
) -> tuple[str, subprocess.CompletedProcess[str], Path]:
    """Run ``script`` with ``argv`` in a folder of its own; the robot's state in another."""
    cwd = tmp / f"cwd-{script}"
    cwd.mkdir()
    env = {**os.environ, "XDG_STATE_HOME": str(tmp / f"state-{script}")}
    out = subprocess.run(
        [sys.executable, "-m", script, *argv], cwd=cwd, env=env, capture_output=True,
        text=True, timeout=REFUSAL_TIMEOUT_S,
    )  # fmt: skip
    return script, out, cwd


@pytest.mark.parametrize("name", list(BAD_INPUTS))
def test_bad_input_is_one_line_and_exit_2_with_nothing_left(tmp_path: Path, name: str) -> None:
    make_argv, key, scripts = BAD_INPUTS[name]
    argv = make_argv(tmp_path)
    before = set(tmp_path.iterdir())
    with ThreadPoolExecutor(len(scripts)) as pool:
        results = list(pool.map(lambda s: _refuses(s, argv, tmp_path), scripts))
    for script, out, cwd in results:
        lines = out.stderr.strip().splitlines()
        assert out.returncode == 2, (script, out.stderr[-2000:])
        assert len(lines) == 1 and key in lines[0], (script, out.stderr[-2000:])
        assert out.stdout == "", (script, out.stdout)
        assert list(cwd.iterdir()) == [], (script, "left behind")
        assert not (tmp_path / f"state-{script}").exists(), (script, "robot state made")
    made = set(tmp_path.iterdir()) - before
    assert all(p.name.startswith(("cwd-", "state-")) for p in made), made


EXPERIMENT_OK = '[experiment]\nname = "bad"\nseeds = 1\n[base.operator.raster]\nlegs = 1\n'


def _experiment(text: str, *flags: str) -> Callable[[Path], list[str]]:
    """A bad input that is an experiment file of ``text`` and ``flags`` (``{tmp}``:
    the test's folder)."""

    def argv(tmp: Path) -> list[str]:
        f = tmp / "exp.toml"
        f.write_text(text)
        return [str(f), *(flag.replace("{tmp}", str(tmp)) for flag in flags)]

    return argv


#: name: (tp-experiment's arguments in the test's folder, the key (or path) its
#: line names).
BAD_EXPERIMENTS: dict[str, tuple[Callable[[Path], list[str]], str]] = {
    "file is /dev/zero": (lambda tmp: ["/dev/zero"], "FILE"),
    "file is a directory": (lambda tmp: [str(_directory(tmp))], "FILE"),
    "file is binary": (lambda tmp: [str(_binary(tmp))], "FILE"),
    "huge room": (_experiment(EXPERIMENT_OK + "[base.remote.room]\nsize_m = [1e12, 1e12]\n"),
                  "base.remote.room.size_m"),
    "a scenario that is not a table": (_experiment("scenario = [1]\n" + EXPERIMENT_OK),
                                       "scenario[0]"),
    "seeds = 10**18": (_experiment(EXPERIMENT_OK, "--seeds", str(10**18)), "--seeds"),
    "--out under a file": (_experiment(EXPERIMENT_OK, "--out", "{tmp}/exp.toml/out"), "--out"),
    "--trajectory is /dev/zero": (_experiment(EXPERIMENT_OK, "--trajectory", "/dev/zero"),
                                  "/dev/zero"),
}  # fmt: skip


@pytest.mark.parametrize("name", list(BAD_EXPERIMENTS))
def test_a_bad_experiment_is_one_line_and_exit_2_with_nothing_left(
    tmp_path: Path, name: str
) -> None:
    make_argv, key = BAD_EXPERIMENTS[name]
    _, out, cwd = _refuses("tp_lab.experiment", make_argv(tmp_path), tmp_path)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2, out.stderr[-2000:]
    assert len(lines) == 1 and key in lines[0], out.stderr[-2000:]
    assert list(cwd.iterdir()) == [], "left behind"
