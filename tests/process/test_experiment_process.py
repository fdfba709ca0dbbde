"""``tp-experiment`` as a console script: deterministic offline results, earlier
results never overwritten unless asked, sweeps, bad files exit 2, live mode."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from test_experiment import SMALL


def _run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tp_lab.experiment", *args],
        capture_output=True, text=True, timeout=300, cwd=cwd,
    )  # fmt: skip


def test_offline_results_are_deterministic_and_complete(tmp_path: Path) -> None:
    f = tmp_path / "small.toml"
    f.write_text(SMALL)
    a, b = tmp_path / "a", tmp_path / "b"
    out = _run(str(f), "--out", str(a))
    assert out.returncode == 0, out.stderr
    assert "Table 1" in out.stdout and "114.82" in out.stdout
    assert _run(str(f), "--out", str(b)).returncode == 0
    # The same seed gives a byte-identical results.json.
    assert (a / "results.json").read_bytes() == (b / "results.json").read_bytes()
    r = json.loads((a / "results.json").read_text())
    cert = r["scenarios"]["certain"]["estimators"]
    for est in ("measured", "ekf", "asekf", "replay"):
        for key in ("rmse_mm", "mean_mm", "max_mm", "heading_rmse_deg", "improvement_over_ekf_pct"):
            assert len(cert[est][key]["per_seed"]) == 2
    # On the default, realistic plant the AS-EKF must be at least 60 % better
    # than the EKF (the paper: about 72 %; the ideal plant gives about 95 %).
    assert cert["asekf"]["rmse_mm"]["mean"] < 0.4 * cert["ekf"]["rmse_mm"]["mean"]
    for name in ("results.csv", "certain.rrd", "gamma.rrd", "fig_certain_moving_mean.png",
                 "fig_gamma_trajectory.png", "trajectory_certain.csv"):  # fmt: skip
        assert (a / name).stat().st_size > 0, name
    rows = (a / "results.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 4 * (2 + 2)  # header + scenarios x estimators x (seeds + mean, std)
    from rerun.chunk import RrdReader

    entities = {c.entity_path for c in RrdReader(a / "certain.rrd").stream()}
    assert "/world/robots/asekf" in entities and "/errors/ekf" in entities
    # A recorded trajectory replays through the same pipeline.
    rec = _run(str(f), "--out", str(tmp_path / "c"), "--trajectory",
               str(a / "trajectory_certain.csv"), "--seeds", "1")  # fmt: skip
    assert rec.returncode == 0, rec.stderr


def test_an_earlier_run_is_never_overwritten_unless_asked(tmp_path: Path) -> None:
    f = tmp_path / "small.toml"
    f.write_text(SMALL.replace("seeds = 2", "seeds = 1"))
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.json").write_text("earlier")
    r = _run(str(f), "--out", str(out))
    assert r.returncode == 2 and "--force" in r.stderr
    assert (out / "results.json").read_text() == "earlier"
    assert _run(str(f), "--out", str(out), "--force").returncode == 0
    assert json.loads((out / "results.json").read_text())["experiment"] == "small"


def test_sweep_writes_its_plot(tmp_path: Path) -> None:
    f = tmp_path / "sweep.toml"
    f.write_text(
        SMALL.replace("seeds = 2", "seeds = 2").split("[[scenario]]")[0]
        + '[[scenario]]\nname = "g"\n[scenario.config.channel.downlink.delay]\n'
        'model = "gaussian"\nmean_s = 0.1\nstd_s = 0.01\n'
        '[sweep]\nkey = "channel.downlink.delay.mean_s"\nvalues = [0.0, 0.2]\n'
    )
    out = _run(str(f), "--out", str(tmp_path / "s"))
    assert out.returncode == 0, out.stderr
    r = json.loads((tmp_path / "s" / "results.json").read_text())
    assert set(r["scenarios"]) == {"g@0", "g@0.2"}
    assert (tmp_path / "s" / "fig_sweep.png").stat().st_size > 0
    e0 = r["scenarios"]["g@0"]["estimators"]["ekf"]["rmse_mm"]["mean"]
    e2 = r["scenarios"]["g@0.2"]["estimators"]["ekf"]["rmse_mm"]["mean"]
    assert e2 > 3 * e0  # a longer delay hurts the uncompensated filter


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('[experiment]\nseeds = 0\n', "experiment.seeds"),
        ('[experiment]\nestimators = ["kalman"]\n', "experiment.estimators"),
        ('[[scenario]]\nname = "x"\n[scenario.config.remote]\nrate_hz = -1\n',
         "scenario.x.remote.rate_hz"),
        ('[nonsense]\n', "nonsense"),
    ],
)  # fmt: skip
def test_bad_experiment_files_exit_2_naming_the_key(tmp_path: Path, text: str, key: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    out = _run(str(f), "--out", str(tmp_path / "o"))
    assert out.returncode == 2
    assert len(out.stderr.strip().splitlines()) == 1 and key in out.stderr


def test_live_mode_runs_the_real_processes(tmp_path: Path) -> None:
    f = tmp_path / "live.toml"
    f.write_text(SMALL.replace("seeds = 2", "seeds = 1").split('[[scenario]]\nname = "gamma"')[0])
    out = _run(str(f), "--mode", "live", "--out", str(tmp_path / "live"))
    assert out.returncode == 0, out.stderr
    r = json.loads((tmp_path / "live" / "results.json").read_text())
    assert r["mode"] == "live"
    e = r["scenarios"]["certain"]["estimators"]
    assert e["asekf"]["rmse_mm"]["mean"] < 0.5 * e["ekf"]["rmse_mm"]["mean"]
    # The live AS-EKF is close to the same trajectory replayed offline (a generous
    # bound: a short run on a busy machine; the benchmark figure is 1.5x).
    replayed = r["offline_on_live_trajectory_asekf_rmse_mm"]["certain"]["mean"]
    assert e["asekf"]["rmse_mm"]["mean"] < 2.0 * replayed + 0.5
