"""Sweeps: cr-train -m with the basic, joblib and submitit launchers leaves sweep_summary.csv/.md/.png with
one row per job (a failed job a row with its error); cr-sweep-report rebuilds it for an interrupted
sweep (a job without a result, a job that never started); sweeps over scenario files."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import pytest
import yaml
from test_train import TINY, _lot, cli

from cr_torchrl.sweep import main as report_main


def _rows(sweep: Path) -> list[dict[str, str]]:
    with open(sweep / "sweep_summary.csv") as f:
        return list(csv.DictReader(f))


def _check_summary(sweep: Path, n: int) -> list[dict[str, str]]:
    rows = _rows(sweep)
    assert [int(r["job"]) for r in rows] == list(range(n))
    assert (sweep / "sweep_summary.png").stat().st_size > 5000
    md = (sweep / "sweep_summary.md").read_text()
    assert md.count("\n| ") == n + 1  # header + one row per job
    return rows


def test_sweep_default_launcher_with_a_failed_job(tmp_path):
    out = cli("-m", *TINY, "optim.lr=-1,1e-3", f"hydra.sweep.dir={tmp_path}")
    assert out.returncode == 1, out.stderr[-3000:]  # every job ran; one failed: the sweep says so
    assert "Traceback" not in out.stderr
    rows = _check_summary(tmp_path, 2)
    bad, good = rows
    assert bad["status"] == "failed" and "optim.lr" in bad["error"] and "optim.lr=-1" in bad["overrides"]
    assert good["status"] in ("solved", "unsolved") and int(good["frames"]) >= 256 and good["error"] == ""
    assert good["run_dir"].endswith("/1") and float(good["wall_s"]) > 0 and good["lower_bound"] == "7"
    md = (tmp_path / "sweep_summary.md").read_text()
    assert "| optim.lr |" in md.splitlines()[4] and "failed" in md and "- job 0 (`optim.lr=-1`)" in md


def test_sweep_joblib(tmp_path):
    out = cli("-m", "hydra/launcher=joblib", *TINY, "reward.stop=-10,-1", f"hydra.sweep.dir={tmp_path}")
    assert out.returncode == 0, out.stderr[-3000:]
    rows = _check_summary(tmp_path, 2)
    assert {r["overrides"].split()[-1] for r in rows} == {"reward.stop=-10", "reward.stop=-1"}
    assert all(r["status"] in ("solved", "unsolved") for r in rows)


def test_sweep_submitit_local(tmp_path):
    pytest.importorskip("submitit")
    out = cli("-m", "hydra/launcher=submitit_local", *TINY, "reward.stop=-10,-1", f"hydra.sweep.dir={tmp_path}",
              timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    rows = _check_summary(tmp_path, 2)
    assert all(r["status"] in ("solved", "unsolved") and int(r["frames"]) >= 256 for r in rows)


def test_submitit_slurm_config_composes():
    """The shipped Slurm launcher config resolves to submitit's SlurmLauncher (a cluster user selects it)."""
    out = cli("hydra/launcher=submitit_slurm", "--cfg", "hydra", "--package", "hydra.launcher")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "SlurmLauncher" in out.stdout and "cpus_per_task: 2" in out.stdout


def test_sweep_over_scenario_files_and_report_of_an_interrupted_sweep(tmp_path, capsys):
    a, b = _lot(tmp_path, "lot_a"), _lot(tmp_path, "lot_b")
    sweep = tmp_path / "sweep"
    out = cli("-m", *[o for o in TINY if not o.startswith("scenario=")], f"scenario={a},{b}",
              f"hydra.sweep.dir={sweep}", cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    rows = _check_summary(sweep, 2)
    assert [r["overrides"].split()[-1] for r in rows] == [f"scenario={a}", f"scenario={b}"]
    assert yaml.safe_load((sweep / "0" / "train_config.yaml").read_text())["scenario"] == str(a)
    # interrupted: job 1 never started, job 0 has no result yet; the report rebuilds all rows
    shutil.rmtree(sweep / "1")
    (sweep / "0" / "result.json").unlink()
    for f in sweep.glob("sweep_summary.*"):
        f.unlink()
    assert report_main([str(sweep)]) == 0
    rows = _check_summary(sweep, 2)
    assert rows[0]["status"].startswith("no result") and rows[1]["status"] == "not started"
    assert rows[1]["overrides"].endswith(f"scenario={b}")  # from the sweep's multirun.yaml
    assert "not started" in capsys.readouterr().out
    assert report_main([str(tmp_path / "nowhere")]) == 2
