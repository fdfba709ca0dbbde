"""``tp-experiment``: scripted delay experiments, the paper's Table 1 in one command.

An experiment file (``config/experiments/*.toml``, format in
``docs/experiments.md``) names scenarios, each a set of overrides of the run
configuration (the same keys as ``config/default.toml``), the estimators to
compare, the number of seeds, and optionally a sweep of one key over values.

``--mode offline`` is the paper's workflow made exact: a trajectory (the raster
path simulated, or a recorded CSV) goes through the channel's delay and loss
models and the estimator package, tick by tick, deterministic for a seed.
``--mode live`` runs the real three processes for each scenario and seed.

Outputs in ``--out DIR`` (written to a temporary directory and renamed when
complete; an existing DIR is never replaced unless ``--force``): results.json,
results.csv, one .rrd per scenario, PNG figures, and a trajectory CSV per
scenario.
"""

from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import json
import logging
import math
import multiprocessing
import os
import shutil
import subprocess
import sys
import tempfile
import time
import zlib
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from operator_site.estimators import (
    ESTIMATORS,
    check_estimator_names,
    make_estimators,
    resolve_horizon,
)
from operator_site.metrics import pose_errors
from operator_site.names import check_names
from operator_site.paths import raster_path
from operator_site.shown import DISPLAYS, check_display
from operator_site.sources import TASK_DRIVERS
from tp_common import jsonio, tomlfile
from tp_common.cli import EXIT_USAGE
from tp_common.config import (
    ConfigError,
    RunConfig,
    as_table,
    check_horizon,
    parse_config,
    read_toml,
)
from tp_common.files import FileError, check_writable_dir
from tp_common.model.plant import Plant
from tp_common.session import free_port
from tp_common.task import TASK_METRICS, with_task_room
from tp_common.trajectory import Trajectory, TrajectoryError, read_trajectory, write_trajectory
from tp_lab.offline import (
    applied_commands,
    compensated_commands,
    late_measurements,
    robot_gate,
    run_estimators,
    simulate_trajectory,
)

#: Names used in the printed Table 1 and the figures (the estimators' registry).
LABELS = {n: e.short_label for n, e in ESTIMATORS.items()}
METRICS = ("rmse_mm", "mean_mm", "max_mm", "heading_rmse_deg")
#: The estimators a live operator runs (their registry's ``live`` flag); the
#: others are compared offline, where time is not real.
LIVE_ESTIMATORS = tuple(n for n, e in ESTIMATORS.items() if e.live)


@dataclass(frozen=True)
class Scenario:
    """One scenario: a name, a label and the run configuration it describes."""

    name: str
    label: str
    cfg: RunConfig
    paper: dict[str, float] = field(default_factory=dict)
    sweep_value: float | None = None


@dataclass(frozen=True)
class Experiment:
    """A parsed experiment file."""

    name: str
    seeds: int
    estimators: tuple[str, ...]
    baseline: str
    trajectory: str
    slip_std: tuple[float, float, float]
    moving_mean_steps: int
    scenarios: tuple[Scenario, ...]
    sweep_key: str | None
    #: A task study (``[experiment] task``): the task file, the display modes
    #: the operator model steers on, and the model (a task driver source).
    task: str | None = None
    displays: tuple[str, ...] = ()
    driver: str = "move_and_wait"


#: Most seeds an experiment may ask for, and most scenarios (each swept value
#: one): every scenario is a run configuration parsed before the first run, and
#: every (scenario, seed) pair is a run that simulates a whole path (offline) or
#: takes its real time (live). The shipped studies use 3 seeds and 8 scenarios.
MAX_SEEDS = 1000
MAX_SCENARIOS = 1000


def _table(value: Any, key: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ConfigError(key, value, "must be a table")
    return value


def _string(value: Any, key: str) -> str:
    if not isinstance(value, str):
        raise ConfigError(key, value, "must be a string")
    return value


def _strings(value: Any, key: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ConfigError(key, value, "must be an array of strings")
    return tuple(value)


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(key, value, "must be a finite number")
    return float(value)


def check_seeds(seeds: Any, key: str) -> None:
    """Refuse a number of seeds that is not an integer from 1 to :data:`MAX_SEEDS`."""
    if isinstance(seeds, bool) or not isinstance(seeds, int) or not 1 <= seeds <= MAX_SEEDS:
        raise ConfigError(key, seeds, f"must be an integer from 1 to {MAX_SEEDS}")


def _set_dotted(table: dict[str, Any], key: str, value: Any) -> dict[str, Any]:
    out = copy.deepcopy(table)
    node = out
    parts = key.split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ConfigError(f"sweep.key = {key!r}", key, f"{p} is not a table")
    node[parts[-1]] = value
    return out


def _parse_scenarios(
    raw: dict[str, Any], base_dir: Path | None = None
) -> tuple[list[Scenario], str | None]:
    """The scenarios of an experiment file (each swept value its own) and the
    sweep key; a relative ``[base.estimator] calibration`` is taken from
    ``base_dir``, the experiment file's directory."""
    try:
        base = parse_config(_table(raw.get("base", {}), "base"), base_dir=base_dir)
        base_table = as_table(with_task_room(base))
    except ConfigError as exc:
        key = exc.key if exc.key == "base" else f"base.{exc.key}"
        raise ConfigError(key, exc.value, exc.reason) from None
    scen_raw = raw.get("scenario", [{"name": "default"}])
    if not isinstance(scen_raw, list) or not scen_raw:
        raise ConfigError("scenario", scen_raw, "must be a non-empty array of tables")
    sweep = raw.get("sweep")
    values: list[float | None] = [None]
    sweep_key = None
    if sweep is not None:
        sweep_key = _table(sweep, "sweep").get("key")
        swept = sweep.get("values")
        if not (isinstance(sweep_key, str) and sweep_key and isinstance(swept, list) and swept):
            raise ConfigError("sweep", sweep, "needs key (a dotted config key) and values")
        for i, v in enumerate(swept):
            _number(v, f"sweep.values[{i}]")  # an integer stays one (a swept seed)
        values = swept
    if len(scen_raw) * len(values) > MAX_SCENARIOS:
        raise ConfigError("scenario", f"{len(scen_raw)} scenarios x {len(values)} values",
                          f"at most {MAX_SCENARIOS} scenarios")  # fmt: skip
    scenarios = []
    names: set[str] = set()
    for i, s in enumerate(scen_raw):
        _table(s, f"scenario[{i}]")
        sname = _string(s.get("name", f"scenario{i}"), f"scenario[{i}].name")
        for k, v in s.items():
            if k not in {"name", "label", "config", "paper"}:
                raise ConfigError(f"scenario.{sname}.{k}", v, "unknown key")
        over_raw = _table(s.get("config", {}), f"scenario.{sname}.config")
        paper_raw = _table(s.get("paper", {}), f"scenario.{sname}.paper")
        paper = {k: _number(v, f"scenario.{sname}.paper.{k}") for k, v in paper_raw.items()}
        label0 = _string(s.get("label", sname), f"scenario.{sname}.label")
        for value in values:
            full = f"{sname}@{value:g}" if value is not None else sname
            if full in names:
                raise ConfigError("scenario.name", sname, "appears twice")
            names.add(full)
            over = over_raw
            if value is not None and sweep_key is not None:
                over = _set_dotted(over, sweep_key, value)
            try:
                # The config loader's own merge, twice: the base over the defaults,
                # the scenario over the base (a delay table naming its model
                # replaces the one below it whole, in both).
                cfg = with_task_room(parse_config(over, default=base_table))
                check_horizon(cfg)  # the offline estimators' horizon
                check_names(cfg)  # the operator's registries: the loader has no lists
            except ConfigError as exc:
                raise ConfigError(f"scenario.{sname}.{exc.key}", exc.value, exc.reason) from None
            label = label0
            if value is not None:
                label = f"{label} @ {value:g}"
            scenarios.append(Scenario(full, label, cfg, paper, value))
    return scenarios, sweep_key


def parse_experiment(raw: dict[str, Any], where: str = "experiment") -> Experiment:
    """Build an :class:`Experiment` from the TOML table of an experiment file.

    Raises
    ------
    ConfigError
        Naming the bad key (prefixed with the scenario) and its value.
    """
    known = {"experiment", "base", "scenario", "sweep"}
    for k, v in raw.items():
        if k not in known:
            raise ConfigError(k, v, "unknown section")
    e = _table(raw.get("experiment", {}), "experiment")
    _table(raw.get("base", {}), "base")
    allowed = {
        "name",
        "seeds",
        "estimators",
        "baseline",
        "trajectory",
        "slip_std",
        "moving_mean_steps",
        "task",
        "displays",
        "driver",
    }
    for k, v in e.items():
        if k not in allowed:
            raise ConfigError(f"experiment.{k}", v, "unknown key")
    name = _string(e.get("name", Path(where).stem), "experiment.name")
    # It names the output folder (runs/<name>-<time>): a name, not a path.
    if not name or name.startswith(".") or any(c in name for c in "/\\\0"):
        raise ConfigError("experiment.name", name, "must be a file name (no / or leading .)")
    seeds = e.get("seeds", 3)
    check_seeds(seeds, "experiment.seeds")
    estimators = _strings(e.get("estimators", list(ESTIMATORS)), "experiment.estimators")
    check_estimator_names(estimators, "experiment.estimators")
    baseline = e.get("baseline", "ekf")
    if baseline not in estimators:
        raise ConfigError("experiment.baseline", baseline, "must be one of the estimators")
    slip = e.get("slip_std", [2e-5, 2e-5, 5e-5])
    if not (
        isinstance(slip, list)
        and len(slip) == 3
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in slip)
        and all(0 <= v < math.inf for v in slip)
    ):
        raise ConfigError(
            "experiment.slip_std", slip, "must be 3 numbers >= 0 (m, m, rad per tick)"
        )
    window = e.get("moving_mean_steps", 200)
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ConfigError("experiment.moving_mean_steps", window, "must be an integer >= 1")
    task = e.get("task")
    if task is not None and (not isinstance(task, str) or not task):
        raise ConfigError("experiment.task", task, "must be a task file (config/tasks/*.toml)")
    displays = _strings(e.get("displays", list(DISPLAYS) if task is not None else []),
                        "experiment.displays")  # fmt: skip
    for d in displays:
        check_display(d, "experiment.displays")
    driver = e.get("driver", "move_and_wait")
    if driver not in TASK_DRIVERS:
        raise ConfigError("experiment.driver", driver, f"not one of {', '.join(TASK_DRIVERS)}")
    if task is not None:
        # Every scenario's operator drives the task; a bad file stops here.
        raw = copy.deepcopy(raw)
        op = _table(raw.setdefault("base", {}).setdefault("operator", {}), "base.operator")
        op["source"] = driver
        _table(op.setdefault("task", {}), "base.operator.task")["file"] = task
    here = Path(where)
    scenarios, sweep_key = _parse_scenarios(raw, here.resolve().parent if here.is_file() else None)
    return Experiment(
        name=name,
        seeds=seeds,
        estimators=estimators,
        baseline=baseline,
        trajectory=_string(e.get("trajectory", "raster"), "experiment.trajectory"),
        slip_std=(float(slip[0]), float(slip[1]), float(slip[2])),
        moving_mean_steps=window,
        scenarios=tuple(scenarios),
        sweep_key=sweep_key,
        task=task,
        displays=displays,
        driver=str(driver),
    )


def load_experiment(path: str | Path) -> Experiment:
    """Read and parse an experiment file."""
    return parse_experiment(read_toml(path, "FILE"), str(path))


# -- one run ---------------------------------------------------------------------


@dataclass
class RunOutcome:
    """Errors of every estimator in one (scenario, seed) run."""

    metrics: dict[str, dict[str, float]]
    errors_mm: dict[str, np.ndarray]
    tracks: dict[str, np.ndarray]
    traj: Trajectory
    #: Each estimator's counters (refusals, gate recoveries, NIS).
    stats: dict[str, dict[str, float | int | None]] = field(default_factory=dict)


def _seed(seed: int, name: str) -> np.random.Generator:
    # A scenario's randomness depends on its name, not its position in the file.
    return np.random.default_rng([seed, zlib.crc32(name.encode())])


def run_offline(
    exp: Experiment, scenario: Scenario, seed: int, recorded: Trajectory | None = None
) -> RunOutcome:
    """One offline run: trajectory, late measurements, every estimator."""
    cfg = scenario.cfg
    rng = _seed(seed, scenario.name)
    dt = 1.0 / cfg.remote.rate_hz
    uplink = cfg.channel.uplink
    noise = (math.sqrt(cfg.remote.pose_noise_var_m2),) * 2 + (
        math.sqrt(cfg.remote.yaw_noise_var_rad2),
    )
    down = cfg.channel.downlink
    delay = down.delay.build()
    if recorded is None:
        sent = raster_path(cfg.operator.raster, cfg.robot, dt).commands
        plant = Plant(
            cfg.robot,
            cfg.remote.plant_config,
            dt,
            np.random.default_rng(rng.integers(2**63)),
            wheel_diameter_ratio=cfg.remote.wheel_diameter_ratio,
            wheelbase_scale=cfg.remote.wheelbase_scale,
        )
        up = uplink.delay.build()
        applied, applied_seq = applied_commands(sent, dt, uplink, rng, robot_gate(cfg))
        truth = simulate_trajectory(applied, dt, rng, exp.slip_std, plant=plant)
        arrivals = late_measurements(truth, down, rng, noise)
        # Round-trip compensation as the live operator does it: the estimators
        # predict with each command as the robot will apply it, learnt from the
        # cmd_seq echoes of the measurements as they arrive.
        predicted = compensated_commands(sent, applied_seq, arrivals, cfg.robot, dt, up)
        traj = Trajectory(truth.truth, predicted, dt)
    else:
        traj = recorded
        dt = traj.dt_s
        arrivals = late_measurements(traj, down, rng, noise)
    ests = make_estimators(cfg.estimator, traj.truth[0], dt, delay.cdf, exp.estimators)
    tracks = run_estimators(ests, traj, arrivals)
    metrics, errors = {}, {}
    for n, tr in tracks.items():
        metrics[n] = pose_errors(tr, traj.truth)
        nis = ests[n].stats.mean_nis
        if nis is not None:
            metrics[n]["mean_nis"] = nis
        errors[n] = np.hypot(tr[:, 0] - traj.truth[:, 0], tr[:, 1] - traj.truth[:, 1]) * 1e3
    return RunOutcome(
        metrics, errors, tracks, traj, {n: e.stats.as_dict() for n, e in ests.items()}
    )


def _launch(
    table: dict[str, Any], seed: int, workdir: Path, name: str, timeout_s: float
) -> tuple[dict[str, Any], Path]:
    """Run the real processes (``tp-launch``) on the run configuration ``table``
    with a free port of their own and ``seed``, into ``workdir/name``; the
    operator's ``metrics.json`` and its run directory."""
    table["zenoh"]["endpoint"] = f"tcp/127.0.0.1:{free_port()}"
    table["channel"]["seed"] = int(seed)
    table["remote"]["seed"] = int(seed)
    out_dir = workdir / name
    table["operator"]["out_dir"] = str(out_dir)
    # Each run is a robot of its own: its e-stop latch (remote_site/state.py)
    # is neither another run's nor the user's robot's.
    table["remote"]["state_dir"] = str(workdir / f"{name}.robot-state")
    cfg_path = workdir / f"{name}.toml"
    cfg_path.write_text(tomlfile.dumps(table))
    proc = subprocess.run(
        [sys.executable, "-m", "tp_common.launch", "--config", str(cfg_path)],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"live run {name} failed:\n{proc.stderr[-2000:]}")
    run_dir = next(out_dir.iterdir())
    return json.loads((run_dir / "metrics.json").read_text()), run_dir


def run_live(
    exp: Experiment, scenario: Scenario, seed: int, workdir: Path
) -> tuple[dict[str, dict[str, float]], Path]:
    """One live run of the real processes; the operator's metrics and its trajectory CSV."""
    table = as_table(scenario.cfg)
    table["estimator"]["run"] = list(exp.estimators)
    summary, run_dir = _launch(table, seed, workdir, f"live-{scenario.name}-{seed}", 600.0)
    metrics = summary["metrics"]
    for n, st in summary.get("estimator_stats", {}).items():
        if n in metrics and st.get("mean_nis") is not None:
            metrics[n]["mean_nis"] = st["mean_nis"]
    return metrics, run_dir / "trajectory.csv"


# -- aggregation and outputs ------------------------------------------------------------


def _stat(values: list[float]) -> dict[str, Any]:
    a = np.array(values, dtype=float)
    return {
        "mean": round(float(a.mean()), 6),
        "std": round(float(a.std(ddof=1)) if len(a) > 1 else 0.0, 6),
        "per_seed": [round(float(v), 6) for v in a],
    }


def aggregate(
    exp: Experiment, per_seed: dict[str, list[dict[str, dict[str, float]]]]
) -> dict[str, Any]:
    """Mean and std over seeds of every metric and of the improvement over the baseline."""
    out: dict[str, Any] = {}
    for sc in exp.scenarios:
        runs = per_seed[sc.name]
        ests: dict[str, Any] = {}
        for n in exp.estimators:
            row = {m: _stat([r[n][m] for r in runs]) for m in METRICS}
            if all(r[n].get("mean_nis") is not None for r in runs):
                # The filter's consistency: 3 for 3-dof measurements.
                row["mean_nis"] = _stat([r[n]["mean_nis"] for r in runs])
            base = [r[exp.baseline]["rmse_mm"] for r in runs]
            row[f"improvement_over_{exp.baseline}_pct"] = _stat(
                [(1.0 - r[n]["rmse_mm"] / b) * 100.0 for r, b in zip(runs, base, strict=True)]
            )
            ests[n] = row
        out[sc.name] = {
            "label": sc.label,
            "sweep_value": sc.sweep_value,
            "downlink": as_table(sc.cfg.channel.downlink),
            "uplink": as_table(sc.cfg.channel.uplink),
            "paper": sc.paper,
            "estimators": ests,
        }
    return out


def format_table1(exp: Experiment, results: dict[str, Any]) -> str:
    """Table 1 of the paper beside this run's figures."""
    b = exp.baseline
    head = (
        f"{'scenario':<30} {'EKF RMSE mm':>16} {'AS-EKF RMSE mm':>16} {'improvement':>14}"
        f" | {'paper EKF':>9} {'AS-EKF':>7} {'impr.':>7}"
    )
    lines = [f"Table 1: position RMSE, mean ± std over {exp.seeds} seed(s)", head, "-" * len(head)]
    for _name, sc in results.items():
        e = sc["estimators"]
        ekf, ase = e[b]["rmse_mm"], e.get("asekf", e[b])["rmse_mm"]
        imp = e.get("asekf", e[b])[f"improvement_over_{b}_pct"]
        p = sc["paper"]
        paper = (
            f"{p['ekf']:>9.2f} {p['asekf']:>7.2f} {p['improvement']:>6.2f}%"
            if p
            else f"{'':>9} {'':>7} {'':>7}"
        )
        lines.append(
            f"{sc['label'][:30]:<30} {ekf['mean']:>8.2f} ± {ekf['std']:<5.2f} "
            f"{ase['mean']:>8.2f} ± {ase['std']:<5.2f} "
            f"{imp['mean']:>6.1f} ± {imp['std']:<4.1f}% | {paper}"
        )
    lines.append("")
    names = list(next(iter(results.values()))["estimators"]) if results else []
    lines.append("All estimators, RMSE mm (mean over seeds):")
    lines.append(f"{'scenario':<30} " + " ".join(f"{LABELS.get(n, n):>11}" for n in names))
    for _name, sc in results.items():
        e = sc["estimators"]
        lines.append(
            f"{sc['label'][:30]:<30} "
            + " ".join(f"{e[n]['rmse_mm']['mean']:>11.2f}" for n in names)
        )
    lines.append("")
    lines.append("Mean NIS (a consistent filter: 3 for 3-dof measurements):")
    for _name, sc in results.items():
        e = sc["estimators"]
        lines.append(
            f"{sc['label'][:30]:<30} "
            + " ".join(
                f"{e[n]['mean_nis']['mean']:>11.2f}" if "mean_nis" in e[n] else f"{'-':>11}"
                for n in names
            )
        )
    return "\n".join(lines)


def write_csv(path: Path, exp: Experiment, results: dict[str, Any]) -> None:
    """One row per scenario, estimator and seed, plus mean and std rows."""
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        imp = f"improvement_over_{exp.baseline}_pct"
        w.writerow(["scenario", "sweep_value", "estimator", "seed", *METRICS, imp])
        for name, sc in results.items():
            for n, row in sc["estimators"].items():
                for i in range(exp.seeds):
                    w.writerow(
                        [
                            name,
                            sc["sweep_value"],
                            n,
                            i,
                            *[row[m]["per_seed"][i] for m in METRICS],
                            row[imp]["per_seed"][i],
                        ]
                    )
                for agg in ("mean", "std"):
                    w.writerow(
                        [
                            name,
                            sc["sweep_value"],
                            n,
                            agg,
                            *[row[m][agg] for m in METRICS],
                            row[imp][agg],
                        ]
                    )


def _moving_mean(x: np.ndarray, w: int) -> np.ndarray:
    c = np.cumsum(np.insert(x, 0, 0.0))
    out = np.empty_like(x)
    for i in range(len(x)):
        lo = max(0, i - w + 1)
        out[i] = (c[i + 1] - c[lo]) / (i + 1 - lo)
    return out


def _figure_colors() -> dict[str, str]:
    # The display's colours, but replay's light grey would vanish on white paper.
    colors = {n: "#{:02x}{:02x}{:02x}".format(*e.colour) for n, e in ESTIMATORS.items()}
    colors["replay"] = "#444444"
    return colors


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_scenario_figures(
    out: Path, exp: Experiment, name: str, label: str, oc: RunOutcome
) -> list[str]:
    """PNG figures of one scenario's run ``oc`` (seed 0): moving-mean error (as the
    paper's Figs 6, 9, 12) and trajectories. Returns the file names."""
    plt = _pyplot()
    colors = _figure_colors()
    files = []
    fig, ax = plt.subplots(figsize=(8, 4), dpi=110)
    for n in ("ekf", "asekf"):
        if n in oc.errors_mm:
            ax.plot(
                _moving_mean(oc.errors_mm[n], exp.moving_mean_steps),
                label=LABELS[n],
                color=colors[n],
            )
    ax.set_xlabel("time step")
    ax.set_ylabel(f"moving-mean position error (mm, {exp.moving_mean_steps} steps)")
    ax.set_title(f"{label}: EKF vs AS-EKF (seed 0)")
    ax.grid(alpha=0.3)
    ax.legend()
    fname = f"fig_{name}_moving_mean.png"
    fig.tight_layout()
    fig.savefig(out / fname)
    plt.close(fig)
    files.append(fname)
    fig, ax = plt.subplots(figsize=(6, 5), dpi=110)
    ax.plot(oc.traj.truth[:, 0], oc.traj.truth[:, 1], color="#28c850", lw=2.5, label="truth")
    for n in ("measured", "ekf", "asekf"):
        if n in oc.tracks:
            ax.plot(oc.tracks[n][:, 0], oc.tracks[n][:, 1], color=colors[n], lw=1, label=LABELS[n])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{label}: trajectories (seed 0)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fname = f"fig_{name}_trajectory.png"
    fig.tight_layout()
    fig.savefig(out / fname)
    plt.close(fig)
    files.append(fname)
    return files


def write_sweep_figure(out: Path, exp: Experiment, results: dict[str, Any]) -> list[str]:
    """The PNG figure of RMSE against the swept value (none without a sweep).
    Returns the file names."""
    if exp.sweep_key is None:
        return []
    plt = _pyplot()
    colors = _figure_colors()
    fig, ax = plt.subplots(figsize=(8, 5), dpi=110)
    base_names = sorted({n.split("@")[0] for n in results})
    for bname in base_names:
        scs = [sc for n, sc in results.items() if n.split("@")[0] == bname]
        xs = [sc["sweep_value"] for sc in scs]
        for n in exp.estimators:
            ys = [sc["estimators"][n]["rmse_mm"]["mean"] for sc in scs]
            es = [sc["estimators"][n]["rmse_mm"]["std"] for sc in scs]
            label = LABELS.get(n, n) + (f" ({bname})" if len(base_names) > 1 else "")
            ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, label=label, color=colors.get(n))
    ax.set_xlabel(exp.sweep_key)
    ax.set_ylabel("position RMSE (mm), mean ± std over seeds")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(f"{exp.name}: RMSE against {exp.sweep_key}")
    fig.tight_layout()
    fig.savefig(out / "fig_sweep.png")
    plt.close(fig)
    return ["fig_sweep.png"]


def write_scenario_outputs(out: Path, exp: Experiment, sc: Scenario, oc: RunOutcome) -> list[str]:
    """A scenario's own outputs from its seed-0 run ``oc``: the .rrd recording, the
    trajectory CSV and the two figures. Returns the file names."""
    write_rrd(out / f"{sc.name}.rrd", sc.name, oc)
    write_trajectory(out / f"trajectory_{sc.name}.csv", oc.traj)
    figures = write_scenario_figures(out, exp, sc.name, sc.label, oc)
    return [f"{sc.name}.rrd", f"trajectory_{sc.name}.csv", *figures]


def write_rrd(path: Path, name: str, oc: RunOutcome) -> None:
    """A recording of one scenario's run (seed 0): paths and errors per tick."""
    import rerun as rr
    import rerun.blueprint as rrb

    from operator_site.display import COLORS

    rec = rr.RecordingStream(f"tp_experiment_{name}")
    bp = rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="Top view", origin="world"),
            rrb.TimeSeriesView(name="Position error (mm)", origin="errors"),
        ),
        collapse_panels=True,
    )
    rec.save(str(path), default_blueprint=bp)
    steps = np.arange(len(oc.traj.truth))
    series = {"truth": oc.traj.truth, **oc.tracks}
    for n, tr in series.items():
        color = COLORS.get(n, (200, 200, 200))
        pts = np.column_stack([tr[:, 0], tr[:, 1], np.zeros(len(tr))])
        rec.log(f"world/paths/{n}", rr.LineStrips3D([pts[::10]], colors=[color]), static=True)
        rec.send_columns(
            f"world/robots/{n}",
            indexes=[rr.TimeColumn("step", sequence=steps[::10])],
            columns=rr.Points3D.columns(positions=pts[::10]).partition([1] * len(pts[::10])),
        )
        if n in oc.errors_mm:
            rec.send_columns(
                f"errors/{n}",
                indexes=[rr.TimeColumn("step", sequence=steps)],
                columns=rr.Scalars.columns(scalars=oc.errors_mm[n]),
            )
    rec.flush()
    rec.disconnect()


class Progress:
    """A one-line progress bar on stderr."""

    def __init__(self, total: int) -> None:
        self.total = total
        self.done = 0
        self.t0 = time.monotonic()

    def step(self, what: str) -> None:
        self.done += 1
        width = 30
        filled = round(width * self.done / self.total)
        el = time.monotonic() - self.t0
        sys.stderr.write(
            f"\r[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} "
            f"{what[:40]:<40} {el:5.1f} s"
        )
        if self.done == self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _one_blas_thread() -> None:
    """Worker set-up: one BLAS thread each, as many workers as cores (BLAS's own
    threads would spin against the other workers and slow every run down)."""
    threadpool_limits(1)


#: Per scenario, per seed: each estimator's metrics.
PerSeed = dict[str, list[dict[str, dict[str, float]]]]
#: Called with a scenario and its seed-0 run as soon as that run is done.
OnFirst = Callable[[Scenario, RunOutcome], None]


def _run_live(
    exp: Experiment,
    jobs: list[tuple[Scenario, int]],
    tmp: Path,
    per_seed: PerSeed,
    on_first: OnFirst,
    progress: Progress,
) -> dict[str, list[float]]:
    """Run the live jobs one at a time (the three processes need the machine);
    fill ``per_seed``, hand each seed-0 run (offline on its live trajectory) to
    ``on_first``; the AS-EKF RMSE offline on each live trajectory."""
    live_offline: dict[str, list[float]] = {}
    for sc, seed in jobs:
        metrics, traj_csv = run_live(exp, sc, seed, tmp)
        replayed = run_offline(exp, sc, seed, read_trajectory(traj_csv))
        live_offline.setdefault(sc.name, []).append(
            replayed.metrics["asekf"]["rmse_mm"] if "asekf" in replayed.metrics else math.nan
        )
        per_seed[sc.name][seed] = metrics
        if seed == 0:
            on_first(sc, replayed)
        progress.step(f"{sc.name} seed {seed}")
    return live_offline


def _job_cost(sc: Scenario, recorded: Trajectory | None) -> int:
    """A relative cost of one offline run of ``sc``, for scheduling: its ticks
    times the augmented filters' horizon (their work a tick grows with it)."""
    cfg = sc.cfg
    if recorded is None:
        dt = 1.0 / cfg.remote.rate_hz
        ticks = len(raster_path(cfg.operator.raster, cfg.robot, dt).commands)
    else:
        dt, ticks = recorded.dt_s, len(recorded.commands)
    delay = cfg.channel.downlink.delay.build()
    return ticks * (resolve_horizon(cfg.estimator, delay.cdf, 1.0 / dt) + 1)


def _schedule(
    jobs: list[tuple[Scenario, int]], recorded: Trajectory | None
) -> list[tuple[Scenario, int]]:
    """The offline jobs in the order the pool starts them: every scenario's seed
    0 first (its recording and figures are then written while the other runs
    go on), each group longest first (so the pool does not end on a long run
    with the other workers idle)."""
    cost = {sc.name: _job_cost(sc, recorded) for sc, _ in jobs}
    return sorted(jobs, key=lambda job: (job[1] != 0, -cost[job[0].name]))


def _run_offline(
    exp: Experiment,
    jobs: list[tuple[Scenario, int]],
    recorded: Trajectory | None,
    per_seed: PerSeed,
    on_first: OnFirst,
    progress: Progress,
) -> None:
    """Run the offline jobs, one process per core, in the order of :func:`_schedule`;
    fill ``per_seed`` and hand each seed-0 run to ``on_first`` as it arrives (in
    this process, while the workers go on).

    Offline runs are independent and deterministic: each draws from its own
    (seed, scenario) generator, so the results do not depend on how the runs
    are spread over the workers or in which order."""
    workers = max(1, min(len(jobs), os.cpu_count() or 1))
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_one_blas_thread) as pool:
        futures = {
            pool.submit(run_offline, exp, sc, seed, recorded): (sc, seed)
            for sc, seed in _schedule(jobs, recorded)
        }
        try:
            for fut in as_completed(futures):
                sc, seed = futures[fut]
                oc = fut.result()
                per_seed[sc.name][seed] = oc.metrics
                if seed == 0:
                    on_first(sc, oc)
                progress.step(f"{sc.name} seed {seed}")
        except BaseException:
            # Leaving the pool waits for its jobs: only for the running ones.
            pool.shutdown(cancel_futures=True)
            raise


def run_experiment(
    exp: Experiment,
    out: Path,
    mode: str = "offline",
    recorded: Trajectory | None = None,
    force: bool = False,
) -> dict[str, Any]:
    """Run every scenario and seed; write the outputs atomically into ``out``."""
    if mode == "live":
        live = tuple(n for n in exp.estimators if n in LIVE_ESTIMATORS)
        baseline = exp.baseline if exp.baseline in live else live[0]
        exp = Experiment(**{**exp.__dict__, "estimators": live, "baseline": baseline})
    if out.exists() and not force:
        raise FileExistsError(f"{out} exists (an earlier run's results); use --force to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        progress = Progress(len(exp.scenarios) * exp.seeds)
        per_seed: PerSeed = {sc.name: [{} for _ in range(exp.seeds)] for sc in exp.scenarios}
        live_offline: dict[str, list[float]] = {}
        jobs = [(sc, seed) for sc in exp.scenarios for seed in range(exp.seeds)]

        def on_first(sc: Scenario, oc: RunOutcome) -> None:
            write_scenario_outputs(tmp, exp, sc, oc)

        if mode == "live":
            live_offline = _run_live(exp, jobs, tmp, per_seed, on_first, progress)
        else:
            _run_offline(exp, jobs, recorded, per_seed, on_first, progress)
        results = aggregate(exp, per_seed)
        report: dict[str, Any] = {
            "schema": 1,
            "experiment": exp.name,
            "mode": mode,
            "seeds": exp.seeds,
            "baseline": exp.baseline,
            "estimators": list(exp.estimators),
            "trajectory": "recorded" if recorded is not None else exp.trajectory,
            "scenarios": results,
        }
        if live_offline:
            report["offline_on_live_trajectory_asekf_rmse_mm"] = {
                k: _stat(v) for k, v in live_offline.items()
            }
        (tmp / "results.json").write_text(jsonio.dumps(report, indent=2, sort_keys=True) + "\n")
        write_csv(tmp / "results.csv", exp, results)
        write_sweep_figure(tmp, exp, results)
        _commit(tmp, out)
        return report
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _commit(tmp: Path, out: Path) -> None:
    """Make the finished results in ``tmp`` the output directory ``out``: the live
    runs' scratch directories are removed first, and an existing ``out`` (``--force``)
    is replaced only now that the new results are complete, so an interrupted run
    never leaves earlier results half overwritten."""
    for p in tmp.glob("live-*"):
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()
    if out.exists():
        old = out.with_name(out.name + ".old")
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)


# -- the task study ----------------------------------------------------------------------

#: Per scenario, per display mode, per seed: the task metrics of a run.
TaskPerSeed = dict[str, dict[str, list[dict[str, float]]]]
#: What results.json and results.csv give of each task run: the task metrics,
#: whether the course was completed, and the move-and-wait driver's own count
#: of its waits (the robot's ``stops`` are measured on the trajectory).
TASK_COLUMNS = (*TASK_METRICS, "completed", "driver_waits")


def _task_cfg(exp: Experiment, sc: Scenario, display: str) -> RunConfig:
    """The scenario's configuration with the operator model on ``display``,
    running only the estimator that display draws (the others cost time and
    change nothing the model sees)."""
    from tp_lab.task import task_config  # it imports pybullet (the room): not for a bad file

    cfg = task_config(sc.cfg, display, exp.driver)
    est = dataclasses.replace(cfg.estimator, run=(DISPLAYS[display].estimator,))
    return dataclasses.replace(cfg, estimator=est)


def with_driver(exp: Experiment, driver: str) -> Experiment:
    """A task study ``exp`` with the operator model ``driver`` in every scenario."""
    from tp_lab.task import task_config

    scenarios = tuple(
        dataclasses.replace(sc, cfg=task_config(sc.cfg, sc.cfg.operator.task.display, driver))
        for sc in exp.scenarios
    )
    return dataclasses.replace(exp, driver=driver, scenarios=scenarios)


def run_task_job(exp: Experiment, sc: Scenario, display: str, seed: int) -> dict[str, float]:
    """One offline task run: its task metrics."""
    # The operator's link events ("feedback lost" before the first delayed
    # pose arrives) are the run's, not the lab's: only errors are printed.
    logging.getLogger("tp-operator").setLevel(logging.ERROR)
    from tp_lab.task import run_task_offline

    rng = _seed(seed, f"{sc.name}/{display}")
    return run_task_offline(_task_cfg(exp, sc, display), rng).metrics


def run_task_live(
    exp: Experiment, sc: Scenario, display: str, seed: int, workdir: Path
) -> dict[str, float]:
    """One live task run of the real processes: the operator's task metrics."""
    cfg = _task_cfg(exp, sc, display)
    name = f"live-{sc.name}-{display}-{seed}"
    summary, _ = _launch(as_table(cfg), seed, workdir, name, cfg.operator.task.timeout_s + 120)
    return {k: (math.nan if v is None else float(v)) for k, v in summary["task"].items()}


def aggregate_task(exp: Experiment, per_seed: TaskPerSeed) -> dict[str, Any]:
    """Mean, std and per-seed values of every task metric, per scenario and display mode."""
    out: dict[str, Any] = {}
    for sc in exp.scenarios:
        displays = {}
        for d in exp.displays:
            runs = [r for r in per_seed[sc.name][d] if r]
            displays[d] = {m: _stat([r[m] for r in runs]) for m in TASK_COLUMNS}
        out[sc.name] = {
            "label": sc.label,
            "sweep_value": sc.sweep_value,
            "delay_each_way_s": _delay_each_way_s(sc),
            "downlink": as_table(sc.cfg.channel.downlink),
            "uplink": as_table(sc.cfg.channel.uplink),
            "displays": displays,
        }
    return out


def _delay_each_way_s(sc: Scenario) -> float:
    """The scenario's mean downlink delay (s): the x axis of the task figures."""
    return float(sc.cfg.channel.downlink.delay.build().mean_s)


def _cell(stat: dict[str, Any], width: int, digits: int, scale: float = 1.0) -> str:
    """A table cell of a statistic's mean; ``-`` for none (null in results.json,
    NaN in memory): a completion time of runs not completed, a final error of
    a course without a stop mark."""
    v = stat["mean"]
    if v is None or not math.isfinite(v):
        return f"{'-':>{width}}"
    return f"{v * scale:>{width}.{digits}f}"


def format_task_table(exp: Experiment, results: dict[str, Any]) -> str:
    """The task study's table: per scenario and display mode, the task metrics'
    means over seeds."""
    head = (
        f"{'delay each way':<15} {'display':<10} {'time s':>8} {'collisions':>10}"
        f" {'path mm':>8} {'stops':>6} {'final mm':>9} {'done':>5}"
    )
    lines = [
        f"Task {exp.task} ({exp.driver} driver): means over {exp.seeds} seed(s)",
        head,
        "-" * len(head),
    ]
    for sc in sorted(results.values(), key=lambda sc: sc["delay_each_way_s"]):
        for d in exp.displays:
            m = sc["displays"][d]
            lines.append(
                f"{sc['delay_each_way_s']:<15.2f} {d:<10}"
                f" {_cell(m['completion_time_s'], 8, 1)} {_cell(m['collisions'], 10, 2)}"
                f" {_cell(m['path_error_rmse_mm'], 8, 0)} {_cell(m['stops'], 6, 1)}"
                f" {_cell(m['final_error_mm'], 9, 0)} {_cell(m['completed'], 4, 0, 100.0)}%"
            )
    return "\n".join(lines)


def write_task_figure(out: Path, exp: Experiment, results: dict[str, Any]) -> list[str]:
    """``fig_task.png``: completion time, collisions, path error and stops against
    the delay each way, one line per display mode (means, error bars: std over
    seeds). Returns the file names."""
    plt = _pyplot()
    colors = _figure_colors()
    display_color = {d: colors.get(DISPLAYS[d].estimator) for d in exp.displays}
    display_color["landing"] = "#00b4b4"  # the display's cyan of the landing pose
    display_color["asekf_dyn"] = "#8040c0"  # apart from the AS-EKF's blue
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), dpi=110)
    panels = (
        ("completion_time_s", "completion time (s); x: not every run completed"),
        ("collisions", "collisions (contact episodes)"),
        ("path_error_rmse_mm", "path error RMSE (mm)"),
        ("stops", "stops (move-and-wait pauses)"),
    )
    scs = sorted(results.values(), key=lambda sc: sc["delay_each_way_s"])
    xs = [sc["delay_each_way_s"] for sc in scs]
    for ax, (metric, title) in zip(axes.flat, panels, strict=True):
        for d in exp.displays:
            ys = [sc["displays"][d][metric]["mean"] for sc in scs]
            es = [sc["displays"][d][metric]["std"] for sc in scs]
            ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, label=d, color=display_color[d])
        if metric == "completion_time_s":
            # A mean over runs some of which gave up is no time: such points are
            # marked along the top instead of vanishing, a row per display.
            lo, hi = ax.get_ylim()
            for i, d in enumerate(exp.displays):
                gave_up = [x for x, sc in zip(xs, scs, strict=True)
                           if sc["displays"][d]["completed"]["mean"] < 1.0]  # fmt: skip
                y = hi + (0.06 + 0.05 * i) * (hi - lo)
                ax.plot(gave_up, [y] * len(gave_up), "x", color=display_color[d], ms=7, mew=2)
            ax.set_ylim(lo, hi + (0.1 + 0.05 * len(exp.displays)) * (hi - lo))
        ax.set_xlabel("delay each way (s)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes.flat[0].legend(title="steering on", fontsize=8)
    fig.suptitle(f"{exp.name}: {exp.driver} operator model, {exp.seeds} seed(s)")
    fig.tight_layout()
    fig.savefig(out / "fig_task.png")
    plt.close(fig)
    return ["fig_task.png"]


def run_task_experiment(
    exp: Experiment, out: Path, mode: str = "offline", force: bool = False
) -> dict[str, Any]:
    """Run every scenario, display mode and seed of a task study; write
    results.json, results.csv and fig_task.png atomically into ``out``."""
    if out.exists() and not force:
        raise FileExistsError(f"{out} exists (an earlier run's results); use --force to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        jobs = [(sc, d, seed) for sc in exp.scenarios for d in exp.displays
                for seed in range(exp.seeds)]  # fmt: skip
        progress = Progress(len(jobs))
        per_seed: TaskPerSeed = {
            sc.name: {d: [{} for _ in range(exp.seeds)] for d in exp.displays}
            for sc in exp.scenarios
        }
        if mode == "live":
            for sc, d, seed in jobs:
                per_seed[sc.name][d][seed] = run_task_live(exp, sc, d, seed, tmp)
                progress.step(f"{sc.name} {d} seed {seed}")
        else:
            workers = max(1, min(len(jobs), os.cpu_count() or 1))
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_one_blas_thread) as pool:
                # The long runs (the longest delays) first, so the pool does not
                # end on one with the other worker idle.
                order = sorted(jobs, key=lambda j: -_delay_each_way_s(j[0]))
                futures = {pool.submit(run_task_job, exp, sc, d, seed): (sc, d, seed)
                           for sc, d, seed in order}  # fmt: skip
                try:
                    for fut in as_completed(futures):
                        sc, d, seed = futures[fut]
                        per_seed[sc.name][d][seed] = fut.result()
                        progress.step(f"{sc.name} {d} seed {seed}")
                except BaseException:
                    pool.shutdown(cancel_futures=True)
                    raise
        results = aggregate_task(exp, per_seed)
        report: dict[str, Any] = {
            "schema": 1,
            "experiment": exp.name,
            "mode": mode,
            "seeds": exp.seeds,
            "task": exp.task,
            "driver": exp.driver,
            "displays": list(exp.displays),
            "scenarios": results,
        }
        (tmp / "results.json").write_text(jsonio.dumps(report, indent=2, sort_keys=True) + "\n")
        with (tmp / "results.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["scenario", "display", "seed", *TASK_COLUMNS])
            for sc in exp.scenarios:
                for d in exp.displays:
                    for seed, r in enumerate(per_seed[sc.name][d]):
                        w.writerow([sc.name, d, seed, *(r.get(m) for m in TASK_COLUMNS)])
        write_task_figure(tmp, exp, results)
        _commit(tmp, out)
        return report
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``tp-experiment``."""
    parser = argparse.ArgumentParser(prog="tp-experiment", description=__doc__.splitlines()[0])
    parser.add_argument("file", help="experiment file (TOML), e.g. config/experiments/table1.toml")
    parser.add_argument("--out", type=Path, help="output directory (default: runs/<name>-<time>)")
    parser.add_argument("--mode", choices=("offline", "live"), default="offline")
    parser.add_argument("--seeds", type=int, help="number of seeds (overrides the file)")
    parser.add_argument("--trajectory", type=Path, help="a recorded trajectory CSV to use offline")
    parser.add_argument("--force", action="store_true", help="replace an existing --out directory")
    parser.add_argument(
        "--driver", choices=TASK_DRIVERS, help="a task study's operator model (overrides the file)"
    )
    args = parser.parse_args(argv)
    threadpool_limits(1)
    try:
        exp = load_experiment(args.file)
        if args.seeds is not None:
            check_seeds(args.seeds, "--seeds")
            exp = Experiment(**{**exp.__dict__, "seeds": args.seeds})
        if args.driver is not None:
            if exp.task is None:
                raise ConfigError("--driver", args.driver, "needs a task study ([experiment] task)")
            exp = with_driver(exp, args.driver)
        recorded = read_trajectory(args.trajectory) if args.trajectory else None
        if recorded is None and exp.trajectory != "raster":
            recorded = read_trajectory(exp.trajectory)
        out = args.out or Path("runs") / f"{exp.name}-{time.strftime('%Y%m%d-%H%M%S')}"
        try:
            check_writable_dir(out.parent)  # before the runs, not after them
        except FileError as exc:
            raise ConfigError("--out", str(out), exc.reason) from None
    except (ConfigError, TrajectoryError) as exc:
        print(f"tp-experiment: {exc}", file=sys.stderr)
        return EXIT_USAGE
    t0 = time.monotonic()
    if exp.task is not None:
        try:
            task_report = run_task_experiment(exp, out, args.mode, args.force)
        except FileExistsError as exc:
            print(f"tp-experiment: {exc}", file=sys.stderr)
            return EXIT_USAGE
        print(format_task_table(exp, task_report["scenarios"]))
        print(f"results: {out}/results.json  ({time.monotonic() - t0:.1f} s)")
        return 0
    try:
        report = run_experiment(exp, out, args.mode, recorded, args.force)
    except FileExistsError as exc:
        print(f"tp-experiment: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(format_table1(exp, report["scenarios"]))
    if "offline_on_live_trajectory_asekf_rmse_mm" in report:
        print(
            "AS-EKF RMSE offline on each live trajectory (mm): "
            + ", ".join(
                f"{k} {v['mean']:.2f}"
                for k, v in report["offline_on_live_trajectory_asekf_rmse_mm"].items()
            )
        )
    print(f"results: {out}/results.json  ({time.monotonic() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
