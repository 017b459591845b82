"""``OptConfig.workers``: the cars' single-car stages and the joint stage's static forms in forked workers give
the result of the one-process sequence, their progress reaches the caller, and the time limit still holds."""

import time

import numpy as np
import pytest
from opt_helpers import DATA

from cr_opt.budget import Budget
from cr_opt.config import OptConfig, OptConfigError
from cr_opt.solve import solve
from cr_opt.strategies import load_strategies

# small problems; the first joint form capped at 3 iterations, so it fails and the fallback form decides
CFG = dict(degree=3, elements_per_step=2, static_form="halfplane_fixed", joint_handover_iter=3,
           static_fallback=["halfplane", "obca"])


def _table(r):
    return [(st.name, st.vehicle, st.status, st.iterations, st.extra.get("static_form")) for st in r.stages]


@pytest.mark.parametrize("name", ["opt_2v_conflict.json", "opt_1v_backout.json"])
def test_workers_give_the_sequence_result(name):
    s = load_strategies(DATA / name)
    one, lines1 = [], []
    r1 = solve(s, OptConfig(**CFG, workers=1), progress=lines1.append)
    r2 = solve(s, OptConfig(**CFG, workers=2), progress=one.append)
    assert r1.status == r2.status == "solved" and r2.verification["passed"]
    assert _table(r1) == _table(r2)  # the same solves, in the same order
    assert r1.stage == r2.stage and r1.Ts == pytest.approx(r2.Ts)
    for vid, t1 in r1.trajectories.items():
        t2 = r2.trajectories[vid]
        for f in ("t", "x", "y", "psi", "v", "delta", "a", "omega"):
            assert np.array_equal(getattr(t1, f), getattr(t2, f)), (vid, f)
    assert r1.warnings == r2.warnings


def test_the_forms_race_and_their_progress_reaches_the_caller():
    s = load_strategies(DATA / "opt_2v_conflict.json")
    lines = []
    r = solve(s, OptConfig(**CFG, workers=2), progress=lines.append)
    joint = [st for st in r.stages if st.name == "joint"]
    assert joint[0].extra["static_form"] == "halfplane_fixed" and joint[0].iterations == 3 and not joint[0].success
    assert joint[1].extra["static_form"] == "halfplane" and joint[1].success
    assert "obca" not in [st.extra["static_form"] for st in joint]  # not needed: the free directions converged
    assert any("side by side" in m for m in lines)
    # the workers' lines came back through the pipe, tagged with their form
    assert any(m.startswith("[halfplane_fixed] stage joint: Maximum_Iterations_Exceeded") for m in lines)
    assert any(m.startswith("[halfplane] stage joint: Solve_Succeeded") for m in lines)
    assert any("solved beside it again with halfplane blocks" in m for m in lines)
    assert sum(m.startswith("stage obca car ") for m in lines) >= 2  # the cars' lines too


def test_one_worker_runs_no_race():
    s = load_strategies(DATA / "opt_2v_conflict.json")
    lines = []
    r = solve(s, OptConfig(**CFG, workers=1), progress=lines.append)
    assert r.status == "solved"
    assert not any("side by side" in m or m.startswith("[") for m in lines)


def test_workers_stop_at_the_time_limit_with_a_status():
    s = load_strategies(DATA / "opt_2v_conflict.json")
    t0 = time.monotonic()
    r = solve(s, OptConfig(degree=5, elements_per_step=5, workers=2), budget=Budget(1.5))
    wall = time.monotonic() - t0
    assert r.status.startswith("timeout:") and not r.solved
    assert wall < 1.5 + 2.0 + 3.0  # the limit, the kill grace, the verification of the best so far
    assert r.trajectories and r.verification is not None  # the best so far is kept and checked


def test_workers_is_validated():
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(OptConfigError, match="workers"):
            OptConfig(workers=bad)
    assert OptConfig(workers=3).workers == 3 and OptConfig().workers is None
