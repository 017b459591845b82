"""cr-strategies/1 files: the numbers (collisions, makespan, the source's counts) are validated, one line each."""

import copy
import json
import subprocess
import sys

import pytest
from opt_helpers import DATA

from cr_opt.strategies import StrategiesError, load_strategies, validate_strategies_dict, write_strategies

BASE = json.loads((DATA / "opt_2v_conflict.json").read_text())  # makespan 12, car 1 arrives after 5 steps


def mutated(change):
    d = copy.deepcopy(BASE)
    change(d)
    return d


def planner_source(d):
    d["source"] = {"kind": "planner", "optimal": True, "status": "optimal", "makespan": 12, "total_moves": 17,
                   "expanded": 40, "generated": 900, "seconds": 0.25, "options": {}, "commit": None}


def dqn_source(d):
    d["source"] = {"kind": "dqn", "checkpoint": "/x/policy.pt", "seed": None, "train_seed": 0, "makespan": 12,
                   "steps": 12, "frames": 98304, "agent_steps": None}
    d["steps"], d["looped"] = 12, False


def test_valid_files_load_with_their_numbers(tmp_path):
    s = validate_strategies_dict(BASE, source="x.json")
    assert s.makespan == 12 and s.collisions == 0 and s.complete
    for src in (planner_source, dqn_source):
        validate_strategies_dict(mutated(src), source="x.json")
    d = mutated(lambda d: d.update(collisions=3))
    assert validate_strategies_dict(d).collisions == 3
    # what the writer writes, the reader takes back
    out = write_strategies(tmp_path / "s.json", validate_strategies_dict(mutated(dqn_source)))
    back = load_strategies(out)
    assert back.makespan == 12 and back.extra["steps"] == 12 and back.source["kind"] == "dqn"
    # optional fields may be left out
    validate_strategies_dict(mutated(lambda d: [d.pop("collisions"), d.pop("makespan"), d.pop("complete")]))


@pytest.mark.parametrize("change,field,words", [
    (lambda d: d.update(collisions=-1), "collisions", "expected a non-negative integer, got -1"),
    (lambda d: d.update(collisions="2"), "collisions", "got '2'"),
    (lambda d: d.update(collisions=1.5), "collisions", "got 1.5"),
    (lambda d: d.update(collisions=True), "collisions", "got True"),
    (lambda d: d.update(collisions=None), "collisions", "got None"),
    (lambda d: d.update(makespan=11), "makespan", "says 11 but the longest states list has 12 steps"),
    (lambda d: d.update(makespan=12.0), "makespan", "expected a non-negative integer, got 12.0"),
    (lambda d: d.update(makespan=-12), "makespan", "non-negative"),
    (lambda d: d.update(complete="yes"), "complete", "expected true or false"),
    (lambda d: d.update(complete=False), "complete", "says False"),
    (lambda d: [planner_source(d), d["source"].update(makespan=7)], "source.makespan", "says 7 but"),
    (lambda d: [planner_source(d), d["source"].update(expanded=-3)], "source.expanded", "got -3"),
    (lambda d: [planner_source(d), d["source"].update(total_moves="17")], "source.total_moves", "got '17'"),
    (lambda d: [planner_source(d), d["source"].update(seconds=float("nan"))], "source.seconds", "got nan"),
    (lambda d: [planner_source(d), d["source"].update(seconds=-1)], "source.seconds", "non-negative number"),
    (lambda d: [planner_source(d), d["source"].update(optimal="yes")], "source.optimal", "true or false"),
    (lambda d: [dqn_source(d), d["source"].update(frames=-5)], "source.frames", "got -5"),
    (lambda d: [dqn_source(d), d["source"].update(train_seed=0.5)], "source.train_seed", "got 0.5"),
    (lambda d: [dqn_source(d), d.update(steps=-1)], "steps", "got -1"),
    (lambda d: [dqn_source(d), d.update(looped="no")], "looped", "true or false"),
])
def test_bad_numbers_are_named(tmp_path, change, field, words):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(mutated(change)))
    with pytest.raises(StrategiesError) as e:
        load_strategies(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: {field}: ") and words in msg and "\n" not in msg, msg


def test_replay_check_reports_a_bad_number_in_one_line(tmp_path):
    """The command line says it in one line, exit code non-zero, no traceback."""
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(mutated(lambda d: d.update(makespan=3))))
    r = subprocess.run([sys.executable, "-m", "cr_torchrl.planner.cli", "--check", str(path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    err = r.stderr.strip()
    assert "Traceback" not in r.stderr and err.count("\n") == 0, r.stderr
    assert f"{path}: makespan: says 3 but the longest states list has 12 steps" in err
