"""cr-pipeline end to end: planner strategies on a 2-car scenario, through cr_opt, into a checked report."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from cr_opt.strategies import load_strategies


def run_pipeline(tmp_path, *overrides):
    out = tmp_path / "report"
    # the installed command, from a directory other than the checkout: the configs are found by the
    # package's location
    exe = Path(sys.executable).with_name("cr-pipeline")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "cr_torchrl.pipeline"]
    proc = subprocess.run([*cmd, f"hydra.run.dir={out}", *overrides], capture_output=True, text=True,
                          timeout=600, cwd=tmp_path)
    return proc, out


@pytest.fixture(scope="module")
def planner_report(tmp_path_factory):
    return run_pipeline(tmp_path_factory.mktemp("pipe"), "strategy=planner", "scenario=parking_2v")


def test_planner_pipeline_writes_a_verified_report(planner_report):
    proc, out = planner_report
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    s = load_strategies(out / "strategies.json")
    assert s.complete and s.source["kind"] == "planner" and s.source["optimal"] is True
    t = json.loads((out / "trajectories.json").read_text())
    assert t["format"] == "cr-trajectories/1" and t["status"] == "solved"
    assert t["verification"]["passed"] is True
    assert t["verification"]["min_clearance_static"] >= 0.05 - 1e-3
    assert {v["id"] for v in t["vehicles"]} == {0, 1} and t["Ts"] > 0
    for name in ("fig1_scenario.png", "fig2_grid.png", "fig3_observations.png", "fig7_steps.png",
                 "snapshots.png", "profiles.png", "animation.gif"):
        assert (out / name).stat().st_size > 2000, name
    summary = (out / "summary.md").read_text()
    assert "all stages passed" in summary and "verification passed: **True**" in summary
    assert "![snapshots](snapshots.png)" in summary
    assert "[plan]" in proc.stdout and "[opt]" in proc.stdout  # live, per-stage progress


def test_failed_stage_is_named_and_earlier_outputs_kept(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "cr-strategies/1"}))
    proc, out = run_pipeline(tmp_path, "strategy=file", f"path={bad}", "figures=false")
    assert proc.returncode == 1
    assert "cr-pipeline: error:" in proc.stderr and "bad.json" in proc.stderr
    summary = (out / "summary.md").read_text()
    assert "FAILED at stage" in summary
