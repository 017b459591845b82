"""Retiming a strategy: the same paths in fewer steps, loops and detours cut, always under the grid rules."""

from __future__ import annotations

from dataclasses import replace

import pytest

from cr_opt.scenario import Pose2, load_scenario
from cr_opt.strategies import Strategies, validate_strategies_dict
from cr_torchrl.grid.rules import GridCore
from cr_torchrl.planner.check import check_strategies
from cr_torchrl.planner.heuristics import car_moves, pose_table
from cr_torchrl.planner.retime import _routes_from, car_path, cut_loops, retime
from cr_torchrl.planner.search import plan


@pytest.fixture(scope="module")
def optimal_4v() -> Strategies:
    res = plan("parking_4v", rules="body", time_budget_s=60)
    assert res.optimal and res.strategies.makespan == 7
    return res.strategies


def _delayed(s: Strategies, waits: dict[int, list[int]]) -> Strategies:
    """``s`` with car i standing still for one step before each step index in ``waits[i]``."""
    states = {}
    for i, seq in s.states.items():
        out = list(seq)
        for k in sorted(waits.get(i, []), reverse=True):
            out.insert(k, out[k])
        states[i] = out
    return replace(s, states=states)


def test_waits_are_removed_and_the_result_passes_the_body_rules(optimal_4v):
    # every car waits twice at its start, car 0 once more in the middle: the plan takes 10 steps
    slow = _delayed(optimal_4v, {i: [0, 0] for i in optimal_4v.states} | {0: [0, 0, 4]})
    assert slow.makespan == 10
    assert check_strategies(slow, rules="body"), "the delayed plan itself must be legal"
    r = retime(slow, "body")
    assert r.makespan_before == 10 and r.makespan == 7 and r.improved
    assert r.strategies.makespan == 7
    assert check_strategies(r.strategies, rules="body")
    assert r.strategies.source["retimed"]["makespan_before"] == 10
    # each car drives the same poses it drove (waits aside) or a shorter single-car route to the same goal
    for i, seq in r.strategies.states.items():
        assert seq[0] == slow.states[i][0] and seq[-1] == slow.states[i][-1]
        assert len(car_path(seq)) <= len(car_path(slow.states[i]))


def test_an_optimal_plan_is_kept_and_retiming_is_deterministic(optimal_4v):
    r1, r2 = retime(optimal_4v, "body"), retime(optimal_4v, "body")
    assert r1.makespan == r2.makespan == 7 and not r1.improved
    assert r1.strategies.states == r2.strategies.states
    assert check_strategies(r1.strategies, rules="body")


def test_incomplete_strategies_come_back_unchanged(optimal_4v):
    states = dict(optimal_4v.states)
    states[0] = states[0][:3]
    part = replace(optimal_4v, states=states, arrived={**optimal_4v.arrived, 0: False})
    r = retime(part, "body")
    assert r.strategies is part and r.makespan == r.makespan_before and r.notes


def test_cut_loops_drops_round_trips():
    a, b, c, d = (Pose2((i + 1, 0), (i, 0)) for i in range(4))
    x = Pose2((2, 1), (1, 0))
    path, cuts = cut_loops([a, b, c, b, x, b, c, d])
    assert path == [a, b, c, d] and cuts == 2
    assert cut_loops([a, b, c]) == ([a, b, c], 0)
    assert car_path([a, a, b, b, b, c]) == [a, b, c]


def test_a_detour_is_shortcut_to_the_single_car_route():
    sc = load_scenario("parking_1v")
    core = GridCore(sc, rules="body")
    table = pose_table(core)
    moves = car_moves(core, table, 0)
    v = sc.vehicles[0]
    start, goal = table.index_of(v.start), table.index_of(v.goal)
    best = int(moves.dist[start])
    # a detour: drive to a pose off every shortest route, then on to the goal
    dist_s, pred_s = _routes_from(moves, table, start, goal, 60)
    far = max((p for p in range(table.size) if 0 < dist_s[p] < 60 and moves.dist[p] < 10 ** 6),
              key=lambda p: dist_s[p] + moves.dist[p])

    def route(src: int, dst: int) -> list[Pose2]:
        d, pred = _routes_from(moves, table, src, goal, 80)
        assert d[dst] >= 0
        out, q = [], dst
        while q != src:
            out.append(table.pose(int(q)))
            q = pred[q]
        return out[::-1]

    poses = [table.pose(start)] + route(start, far) + route(far, goal)
    assert len(poses) - 1 > best + 2
    s = validate_strategies_dict({"format": "cr-strategies/1", "scenario": sc.to_dict(),
                                  "vehicles": [{"id": v.id, "states": [{"front": list(p.front), "back": list(p.back)}
                                                                       for p in poses], "arrived": True}],
                                  "complete": True, "source": {"kind": "manual"}})
    assert check_strategies(s, rules="body")
    r = retime(s, "body")
    assert r.makespan == best < s.makespan
    assert check_strategies(r.strategies, rules="body")
