"""scripts/ipopt_replay.py: a stage's problems dumped from a real solve re-solve alone to the same answer."""

from __future__ import annotations

import importlib.util
import pickle
from pathlib import Path

import numpy as np
import pytest
from opt_helpers import DATA

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "ipopt_replay.py"


@pytest.fixture(scope="module")
def replay_mod():
    spec = importlib.util.spec_from_file_location("ipopt_replay_under_test", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def dumped(replay_mod, tmp_path_factory):
    out = tmp_path_factory.mktemp("dump")
    files = replay_mod.dump(str(DATA / "opt_2v_conflict.json"), out, "joint", [])
    return files


def test_dump_writes_every_joint_problem_with_its_options(dumped):
    assert dumped and all(p.exists() for p in dumped)
    with open(dumped[0], "rb") as fh:
        d = pickle.load(fh)
    assert d["format"] == "cr-opt-ipopt-dump/1" and d["stage"] == "joint"
    assert d["options"]["ipopt.mumps_mem_percent"] == 20 and "ipopt.max_wall_time" not in d["options"]
    assert len(d["x0"]) == len(d["lbx"]) == len(d["ubx"]) and len(d["lbg"]) == len(d["ubg"]) > 0


def test_a_replay_solves_and_counts_the_factorisations(replay_mod, dumped):
    a = replay_mod.replay(str(dumped[0]), {})
    assert a["status"] == "Solve_Succeeded" and a["violation"] < 1e-3
    assert a["factorizations"] >= a["iterations"] > 0 and a["reallocations"] == 0
    b = replay_mod.replay(str(dumped[0]), {"mumps_mem_percent": 1000})  # the workspace changes no step here
    assert b["status"] == a["status"] and b["iterations"] == a["iterations"]
    assert np.isclose(b["objective"], a["objective"], rtol=1e-6)


def test_a_file_that_is_not_a_dump_is_refused(replay_mod, tmp_path):
    bad = tmp_path / "x.pkl"
    bad.write_bytes(pickle.dumps({"format": "other"}))
    with pytest.raises(SystemExit, match="not a dump"):
        replay_mod.replay(str(bad), {})
