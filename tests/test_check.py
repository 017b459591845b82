"""The replay check: planted illegal steps, collisions, X-crossings, missing or late arrivals, the optional
no-handover and clearance rules, and the exit codes of ``cr-plan --check``."""

import copy
import json

import pytest
from grid_helpers import small_scenario

from cr_opt.scenario import Pose2
from cr_opt.strategies import Strategies, write_strategies
from cr_torchrl.planner import check_strategies, plan
from cr_torchrl.planner.cli import main

PLAIN = {"rules": "plain"}


def P(f, b):
    return Pose2(front=tuple(f), back=tuple(b))


def strategies(rows, cars, paths, arrived=None):
    """cars = [(start_front, start_back, goal_front, goal_back[, on_arrival])], paths = per car [(f, b), ...]."""
    sc = small_scenario(rows, cars)
    states = {k: [P(*s) for s in path] for k, path in enumerate(paths)}
    arrived = arrived or {k: states[k][-1] == sc.vehicles[k].goal for k in states}
    return Strategies(scenario=sc, states=states, arrived=arrived, source={"kind": "manual"})


@pytest.fixture(scope="module")
def plan_2v():
    return plan("parking_2v", **PLAIN).strategies


@pytest.fixture(scope="module")
def plan_4v():
    return plan("parking_4v", **PLAIN).strategies


def test_valid_plans_pass(plan_2v, plan_4v):
    for s in (plan_2v, plan_4v):
        rep = check_strategies(s)
        assert rep.ok and rep.collisions == 0 and rep.makespan == s.makespan
        assert "ok" in str(rep)
        # the actions found reproduce every step
        assert all(len(rep.actions[v]) == s.horizon(v) for v in s.states)


def test_planted_illegal_step(plan_4v):
    s = copy.deepcopy(plan_4v)
    seq = s.states[2]
    seq[3] = P((seq[3].front[0], seq[3].front[1] + 1), (seq[3].back[0], seq[3].back[1] + 1))  # a jump
    rep = check_strategies(s)
    assert not rep.ok and rep.car == 2 and rep.step == 3
    assert "is not one grid action" in rep.reason


def test_planted_illegal_step_in_a_file(tmp_path, plan_4v, capsys):
    d = plan_4v.to_dict()
    st = d["vehicles"][1]["states"]
    st[2] = {"front": st[2]["front"], "back": [st[2]["front"][0] + 1, st[2]["front"][1] + 1]}
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    rep = check_strategies(path)
    assert not rep.ok and (rep.car, rep.step) == (1, 2)
    assert main(["--check", str(path)]) == 1
    assert "car 1, step 2" in capsys.readouterr().out


def test_planted_collision():
    # head-on: both cars drive into cell (3, 0) at step 1
    rows = ["......"]
    cars = [((2, 0), (1, 0), (5, 0), (4, 0)), ((4, 0), (5, 0), (0, 0), (1, 0))]
    s = strategies(rows, cars, [[((2, 0), (1, 0)), ((3, 0), (2, 0))], [((4, 0), (5, 0)), ((3, 0), (4, 0))]])
    rep = check_strategies(s)
    assert not rep.ok and (rep.car, rep.step) == (0, 1)
    assert "collides with car 1" in rep.reason and rep.collisions == 2


def test_planted_collision_in_a_plan(plan_4v):
    # car 3 waits at its start instead of moving: another car then runs into it
    s = copy.deepcopy(plan_4v)
    T = s.makespan
    start = s.states[3][0]
    s.states[3] = [start] * (T + 1)
    s.arrived[3] = False
    rep = check_strategies(s)
    assert not rep.ok and rep.step >= 1 and rep.car != 3 and rep.collisions >= 1
    assert "car 3" in rep.reason and ("collides" in rep.reason or "crosses" in rep.reason)


def test_x_crossing():
    rows = ["...", "..."]
    # car 0 stands diagonally on (0,0)-(1,1); car 1 turns (FR) onto the other diagonal (1,0)-(0,1)
    cars = [((1, 1), (0, 0), (2, 1), (1, 1)), ((1, 0), (2, 0), (2, 1), (2, 0))]
    s = strategies(rows, cars, [[((1, 1), (0, 0))], [((1, 0), (2, 0)), ((0, 1), (1, 0))]],
                   arrived={0: False, 1: False})
    rep = check_strategies(s)
    assert not rep.ok and (rep.car, rep.step) == (1, 1)
    assert "crosses car 0 diagonally" in rep.reason and rep.actions[1] == [1]


def test_wall_block():
    rows = ["....", "#..."]
    cars = [((1, 0), (2, 0), (1, 1), (2, 1))]
    s = strategies(rows, cars, [[((1, 0), (2, 0)), ((0, 0), (1, 0))]], arrived={0: False})
    rep = check_strategies(s)
    assert not rep.ok and (rep.car, rep.step) == (0, 1) and "wall" in rep.reason


def test_missing_and_late_arrival(plan_2v):
    s = copy.deepcopy(plan_2v)
    s.states[0] = s.states[0][:-1]  # stops one step short
    s.arrived[0] = False
    rep = check_strategies(s)
    assert not rep.ok and rep.car == 0 and "never arrives" in rep.reason
    # going on after the goal: the env has the car done (and gone) at the goal step
    rows = ["......"]
    cars = [((1, 0), (0, 0), (3, 0), (2, 0))]
    s = strategies(rows, cars, [[((1, 0), (0, 0)), ((2, 0), (1, 0)), ((3, 0), (2, 0)), ((4, 0), (3, 0))]],
                   arrived={0: False})
    rep = check_strategies(s)
    assert not rep.ok and (rep.car, rep.step) == (0, 2) and "is done at step 2" in rep.reason


def test_stay_car_is_an_obstacle_and_leave_car_is_gone():
    rows = ["......."]
    for mark in ("leave", "stay"):
        cars = [((3, 0), (2, 0), (4, 0), (3, 0), mark), ((1, 0), (0, 0), (6, 0), (5, 0))]
        car1 = [((1, 0), (0, 0)), ((1, 0), (0, 0)), ((2, 0), (1, 0)), ((3, 0), (2, 0)), ((4, 0), (3, 0)),
                ((5, 0), (4, 0)), ((6, 0), (5, 0))]
        s = strategies(rows, cars, [[((3, 0), (2, 0)), ((4, 0), (3, 0))], car1])
        rep = check_strategies(s)
        if mark == "leave":
            assert rep.ok, str(rep)
        else:
            assert not rep.ok and rep.car == 1 and rep.step == 3 and "collides with car 0" in rep.reason


def test_options_no_handover_and_clearance(plan_4v):
    assert check_strategies(plan_4v).ok  # the plain rules
    rep = check_strategies(plan_4v, no_handover=True)
    assert not rep.ok and "held before the step (no handover)" in rep.reason
    assert check_strategies(plan_4v, body_clearance=1.0).ok  # its cars never come within 1 m ...
    rep = check_strategies(plan_4v, body_clearance=0.3, obstacle_clearance=0.3)  # ... but near the obstacles
    assert not rep.ok and "from an obstacle, below the obstacle clearance 0.3 m" in rep.reason and rep.step >= 1
    # two lanes: car 0 parks (stay), then car 1 drives up to it: 0.9 m apart along x and 0.7 m across
    rows = ["......", "......"]
    cars = [((1, 0), (0, 0), (2, 0), (1, 0), "stay"), ((4, 1), (5, 1), (3, 1), (4, 1))]
    s = strategies(rows, cars, [[((1, 0), (0, 0)), ((2, 0), (1, 0))],
                                [((4, 1), (5, 1)), ((4, 1), (5, 1)), ((3, 1), (4, 1))]])
    assert check_strategies(s).ok and check_strategies(s, body_clearance=1.1).ok
    rep = check_strategies(s, body_clearance=1.2)
    assert not rep.ok and (rep.car, rep.step) == (1, 2)  # the moving car, not the parked one
    assert "its body comes 1.140 m from the body of car 0, below the body clearance 1.2 m" in rep.reason
    opts = {"rules": "body", "obstacle_clearance": 0.0}
    strict = plan("parking_4v", **opts).strategies
    assert check_strategies(strict, **opts).ok
    rep = check_strategies(strict, rules="body", obstacle_clearance=0.3)  # 0.3 m to the obstacles too
    assert not rep.ok and "m from an obstacle, below the obstacle clearance 0.3 m" in rep.reason


def test_body_rules_refuse_what_plain_allows(plan_4v, tmp_path, capsys):
    """The plain optimum of parking_4v hands a cell over and brings bodies too close: the body rules say
    which car, which step and which rule; the CLI's flags are the same rules."""
    rep = check_strategies(plan_4v, rules="body")
    assert not rep.ok and rep.step >= 1 and ("no handover" in rep.reason or "body clearance" in rep.reason)
    path = write_strategies(tmp_path / "plain.json", plan_4v)
    assert main(["--check", str(path)]) == 0  # --check defaults to the plain rules
    assert main(["--check", str(path), "--rules", "body"]) == 1
    out = capsys.readouterr().out
    assert f"car {rep.car}, step {rep.step}" in out and '"rules": "body"' in out
    assert main(["--check", str(path), "--no-handover", "--body-clearance", "0.3", "--obstacle-clearance",
                 "0.05"]) == 1
    assert main(["--check", str(path), "--body-clearance", "x"]) == 2
    assert "--body-clearance: expected a distance" in capsys.readouterr().err


def test_check_takes_a_path_or_a_dict(tmp_path, plan_2v):
    path = write_strategies(tmp_path / "s.json", plan_2v)
    assert check_strategies(path).ok
    assert check_strategies(json.loads(path.read_text())).ok


def test_cli_exit_codes(tmp_path, plan_2v, capsys):
    good = write_strategies(tmp_path / "good.json", plan_2v)
    assert main(["--check", str(good)]) == 0
    bad = copy.deepcopy(plan_2v)
    bad.states[1] = bad.states[1][:-1]
    bad.arrived[1] = False
    badp = write_strategies(tmp_path / "bad.json", bad)
    assert main(["--check", str(badp)]) == 1
    out = capsys.readouterr().out
    assert "not ok: car 1" in out
    (tmp_path / "junk.json").write_text("{not json")
    assert main(["--check", str(tmp_path / "junk.json")]) == 2
    (tmp_path / "other.json").write_text(json.dumps({"format": "cr-trajectories/1"}))
    assert main(["--check", str(tmp_path / "other.json")]) == 2
    assert main(["--check", str(tmp_path / "missing.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("cr-plan: error: ") for line in err)
    assert "format" in err[1] and "missing.json" in err[2]
