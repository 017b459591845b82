"""The grid planner: replay-valid, optimal plans (checked against a brute-force search), no-solution
answers, budgets, the options, the file it writes and the strip it draws."""

import copy
import itertools
import json
import time

import numpy as np
import pytest
from grid_helpers import small_scenario

from cr_opt.scenario import ScenarioError, load_scenario
from cr_opt.strategies import load_strategies
from cr_torchrl.grid.rules import BODY, N_ACTIONS, GridCore, make_rules
from cr_torchrl.planner import check_strategies, plan
from cr_torchrl.planner.cli import main
from cr_torchrl.planner.search import STEP_COST, JointSearch

PLAIN = {"rules": "plain"}
DEFAULTS = {"rules": "body"}
STRICT = {"rules": "body", "obstacle_clearance": 0.3}  # a harder search


def scenario(rows, cars):
    """cars = [(start_front, start_back, goal_front, goal_back[, on_arrival])]."""
    return small_scenario(rows, cars)


@pytest.fixture(scope="session")
def parking_plans():
    """Plans of the 1- to 4-car parking scenarios, default options and plain rules (computed once)."""
    out = {}
    for n in (1, 2, 3, 4):
        for label, opts in (("default", DEFAULTS), ("plain", PLAIN)):
            out[n, label] = plan(f"parking_{n}v", time_budget_s=60, **opts)
    return out


@pytest.mark.parametrize("n", [1, 2, 3, 4])
@pytest.mark.parametrize("label", ["default", "plain"])
def test_parking_plans_are_optimal_and_replay_valid(parking_plans, n, label):
    r = parking_plans[n, label]
    assert r.status == "optimal", r.summary()
    s = r.strategies
    assert s.complete and s.makespan == r.makespan
    rep = check_strategies(s)
    assert rep.ok, str(rep)
    assert rep.collisions == 0
    if label == "default":  # the plan also keeps the options it was made under
        assert check_strategies(s, **DEFAULTS).ok
    assert s.source["kind"] == "planner" and s.source["optimal"] is True
    assert s.source["makespan"] == r.makespan and s.source["expanded"] == r.expanded > 0
    assert s.source["options"]["no_handover"] == (label == "default")


def test_parking_4v_makespans(parking_plans):
    # the plain grid rules: the paper's 7 steps (car 0 needs 7 moves alone, so 7 is also a lower bound)
    assert parking_plans[4, "plain"].makespan == 7
    # the body rules (no handover, 0.3 m between car bodies, 0.05 m to the obstacles) cost nothing ...
    assert parking_plans[4, "default"].makespan == 7
    assert parking_plans[4, "default"].strategies.source["options"]["rules"] == "body"
    # ... but 0.3 m to the obstacles too does: every diagonal slot entry is only 0.23 m from the parked cars
    r = plan("parking_4v", **STRICT)
    assert r.optimal and r.makespan == 10
    assert check_strategies(r.strategies, **STRICT).ok


def test_plain_plan_breaks_the_options_it_was_not_asked_for(parking_plans):
    rep = check_strategies(parking_plans[4, "plain"].strategies, **DEFAULTS)
    assert not rep.ok and rep.step >= 1


# -- brute force ---------------------------------------------------------------------------------------
def brute_force(sc, step_filter=None):
    """Exhaustive layered BFS over joint states, every 7^n joint action of every state through core.step.

    Returns the lexicographically least (makespan, total moves). Per state only the first layer it is
    reached in counts (the dynamics do not depend on t, so reaching it later can only be worse), with the
    fewest moves within that layer."""
    core = GridCore(sc, max_steps=10**6)
    n, W, H = core.n, core.W, core.H
    joint = np.array(list(itertools.product(range(N_ACTIONS), repeat=n)))
    radix = np.array([H * W * H * 2, W * H * 2, H * 2, 2, 1])  # (fx, fy, bx, by, done) in mixed radix

    def keys(st):
        parts = np.stack([st.front[..., 0], st.front[..., 1], st.back[..., 0], st.back[..., 1], st.done], -1)
        per_car = (parts * radix).sum(-1)
        return (per_car * (W * H * W * H * 2) ** np.arange(n)).sum(-1)

    level, moves = core.reset(1), np.zeros(1, np.int64)
    seen = set(keys(level).tolist())
    for t in range(1, 60):
        if not len(moves):
            return None
        rep = np.repeat(np.arange(len(moves)), len(joint))
        batch = level.index(rep)
        acts = np.tile(joint, (len(moves), 1))
        res = core.step(batch, acts)
        ok = ~(res.collided | res.bounced).any(-1)
        if step_filter is not None:
            ok &= step_filter(batch, res, acts)
        m = moves[rep] + ((acts != 0) & res.active).sum(-1)
        idx = np.nonzero(ok)[0]
        k = keys(res.state)[idx]
        goal = res.state.done[idx].all(-1)
        if goal.any():
            return t, int(m[idx][goal].min())
        order = np.lexsort((m[idx], k))
        idx, k = idx[order], k[order]
        first = np.ones(len(k), bool)
        first[1:] = k[1:] != k[:-1]
        new = np.array([kk not in seen for kk in k.tolist()], bool) & first
        seen.update(k[new].tolist())
        level, moves = res.state.index(idx[new]), m[idx[new]]
    return None


TINY_MAP = [".#..",
            "....",
            ".#.."]
TINY_CARS = [((2, 0), (1, 1), (2, 2), (2, 1), "stay"),
             ((2, 1), (3, 2), (3, 0), (2, 1), "leave"),
             ((3, 1), (3, 0), (3, 1), (2, 0), "leave")]


def handover(front0, back0, front1, back1, moving) -> np.ndarray:
    """[B]: some car enters a cell that another car leaves in the same step (an oracle written apart from
    the core's, cell sets by brute force)."""
    out = np.zeros(len(front0), bool)
    for b in range(len(front0)):
        for i in np.nonzero(moving[b])[0]:
            entered = {tuple(front1[b, i]), tuple(back1[b, i])} - {tuple(front0[b, i]), tuple(back0[b, i])}
            for j in range(front0.shape[1]):
                left = {tuple(front0[b, j]), tuple(back0[b, j])} - {tuple(front1[b, j]), tuple(back1[b, j])}
                out[b] |= j != i and bool(entered & left)
    return out


def no_handover_filter(batch, res, joint):
    ok = ~(res.collided | res.bounced).any(-1)  # only the collision-free rows need the oracle
    out = np.zeros(len(ok), bool)
    rows = np.nonzero(ok)[0]
    out[rows] = ~handover(batch.front[rows], batch.back[rows], res.state.front[rows], res.state.back[rows],
                          (res.active & (joint != 0))[rows])
    return out


def test_optimal_cost_matches_brute_force_on_a_small_scenario():
    sc = scenario(TINY_MAP, TINY_CARS)
    assert brute_force(sc) == (7, 10)
    r = plan(sc, **PLAIN)
    assert r.optimal and (r.makespan, r.total_moves) == (7, 10)
    assert check_strategies(r.strategies).ok
    # no handover costs this one a step
    assert brute_force(sc, no_handover_filter) == (8, 10)
    r = plan(sc, rules="plain", no_handover=True)
    assert r.optimal and (r.makespan, r.total_moves) == (8, 10)
    assert check_strategies(r.strategies, no_handover=True).ok


def random_cars(rng, free, n):
    steps = [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, -1), (1, -1), (-1, 1)]

    def pose():
        while True:
            b = free[rng.integers(len(free))]
            d = steps[rng.integers(8)]
            f = (b[0] + d[0], b[1] + d[1])
            if f in free:
                return f, b

    cars, used = [], set()
    for _ in range(n):
        f, b = pose()
        while f in used or b in used:
            f, b = pose()
        used |= {f, b}
        cars.append((f, b, *pose(), ("leave", "stay")[rng.integers(2)]))
    return cars


def test_random_small_scenarios_match_brute_force():
    """A differential test: plan == exhaustive search on (makespan, moves), or both find nothing."""
    rng = np.random.default_rng(7)
    free = scenario(TINY_MAP, TINY_CARS).free_cells()
    statuses = set()
    for _ in range(6):
        while True:  # the loader refuses two cars that stay on a shared goal cell: draw again
            try:
                sc = scenario(TINY_MAP, random_cars(rng, free, 3))
                break
            except ScenarioError:
                continue
        for opts, filt in ((PLAIN, None), ({"rules": "plain", "no_handover": True}, no_handover_filter)):
            want = brute_force(sc, filt)
            for expansion in ("joint", "od"):
                r = plan(sc, time_budget_s=10, expansion=expansion, **opts)
                statuses.add(r.status)
                assert r.status in ("optimal", "no_solution")
                assert ((r.makespan, r.total_moves) if r.found else None) == want, expansion
                if r.found:
                    assert check_strategies(r.strategies, **opts).ok


def test_parking_2v_makespan_matches_brute_force(parking_plans):
    bf = brute_force(load_scenario("parking_2v"))
    r = parking_plans[2, "plain"]
    assert (r.makespan, r.total_moves) == bf


# -- no solution, budgets ------------------------------------------------------------------------------
def test_head_on_in_a_one_lane_corridor_has_no_solution():
    sc = scenario(["......"], [((1, 0), (0, 0), (5, 0), (4, 0)), ((4, 0), (5, 0), (0, 0), (1, 0))])
    r = plan(sc, **PLAIN)
    assert r.status == "no_solution" and not r.found
    assert "no joint plan" in r.reason


def test_goal_unreachable_alone_has_no_solution():
    sc = scenario(["..#..", "..#.."], [((1, 0), (0, 0), (4, 1), (3, 1))])
    r = plan(sc, **PLAIN)
    assert r.status == "no_solution" and "car 0 cannot reach its goal" in r.reason


@pytest.mark.parametrize("mark", ["leave", "stay"])
def test_a_parked_car_blocks_for_good(mark):
    # one lane: car 1 follows car 0; once car 0 arrives it is gone (leave) or blocks the lane (stay)
    sc = scenario(["......."], [((3, 0), (2, 0), (5, 0), (4, 0), mark), ((1, 0), (0, 0), (6, 0), (5, 0))])
    r = plan(sc, **PLAIN)
    if mark == "leave":
        assert r.optimal and r.makespan == 5 and check_strategies(r.strategies).ok
    else:
        assert r.status == "no_solution"


def test_cli_no_solution_exit_code(tmp_path, capsys):
    path = tmp_path / "swap.yaml"
    path.write_text(json.dumps({"map": ["......"], "vehicles": [
        {"id": 0, "start": {"front": [1, 0], "back": [0, 0]}, "goal": {"front": [5, 0], "back": [4, 0]}},
        {"id": 1, "start": {"front": [4, 0], "back": [5, 0]}, "goal": {"front": [0, 0], "back": [1, 0]}}]}))
    assert main(["--scenario", str(path), "-o", str(tmp_path / "s.json"), "--allow-handover"]) == 1
    assert "no_solution" in capsys.readouterr().out
    assert not (tmp_path / "s.json").exists()


def test_out_of_budget_returns_best_plan_not_proven(tmp_path, capsys):
    # the quick weighted-A* pass finds a plan within 20% of the nodes; the proof needs ~1800 nodes
    r = plan("parking_4v", node_budget=200, **STRICT)
    assert r.status == "feasible" and r.found and not r.optimal
    assert r.strategies.source["optimal"] is False and r.strategies.source["status"] == "feasible"
    assert r.makespan >= 10 and check_strategies(r.strategies, **STRICT).ok
    r = plan("parking_4v", node_budget=10, **STRICT)
    assert r.status == "budget" and not r.found and "not proven impossible" in r.reason
    strict = ["--obstacle-clearance", "0.3"]
    assert main(["--scenario", "parking_4v", "-o", str(tmp_path / "s.json"), "--nodes", "10", "-q", *strict]) == 1
    assert main(["--scenario", "parking_4v", "-o", str(tmp_path / "s.json"), "--nodes", "200", "-q", *strict]) == 0
    assert "feasible" in capsys.readouterr().out


@pytest.mark.parametrize("n", [3, 4])
def test_prioritized_fallback_gives_a_valid_plan(n):
    # so few nodes that neither A* pass finds a plan: the prioritised fallback's plan comes back
    r = plan(f"parking_{n}v", node_budget=10, **PLAIN)
    assert r.status == "feasible" and r.makespan >= 7
    assert check_strategies(r.strategies).ok
    js = JointSearch(load_scenario(f"parking_{n}v"), rules=make_rules(**STRICT))
    from cr_torchrl.planner.prioritized import prioritized

    got = prioritized(js, deadline=time.monotonic() + 30)
    if got is not None:  # incomplete: it may fail (it does on parking_4v with the default options)
        assert got[1] // STEP_COST >= {3: 9, 4: 10}[n]


def test_start_breaking_the_clearance_is_reported():
    # two cars side by side in neighbouring lanes: 2.5 - 1.8 = 0.7 m apart
    sc = scenario(["....", "...."], [((1, 0), (0, 0), (3, 0), (2, 0)), ((1, 1), (0, 1), (3, 1), (2, 1))])
    r = plan(sc, rules="plain", body_clearance=1.0)
    assert r.status == "no_solution"
    assert "car 0 at its start: body 0.700 m from the body of car 1, below the body clearance 1 m" in r.reason


# -- the search's pieces -------------------------------------------------------------------------------
def test_expansion_keeps_exactly_the_collision_free_joint_moves():
    sc = load_scenario("parking_2v")
    js = JointSearch(sc, rules="plain")
    rows, child, moves = js.expand(js.start[None])
    core = GridCore(sc)
    joint = np.array(list(itertools.product(range(N_ACTIONS), repeat=2)))
    res = core.step(core.reset(len(joint)), joint)
    ok = ~(res.collided | res.bounced).any(-1)
    want = {tuple(js.table.index(res.state.front[b], res.state.back[b])) for b in np.nonzero(ok)[0]}
    assert {tuple(c) for c in child} == want
    assert len(child) == ok.sum()  # no legal joint move is pruned before the core sees it
    assert (moves == (joint[ok] != 0).sum(-1)).all()


def test_operator_decomposition_agrees_on_parking_3v():
    for opts in (PLAIN, DEFAULTS):
        a, b = plan("parking_3v", **opts), plan("parking_3v", expansion="od", **opts)
        assert a.optimal and b.optimal and (a.makespan, a.total_moves) == (b.makespan, b.total_moves)
        assert check_strategies(b.strategies, **opts).ok


def test_handover_rule():
    core = GridCore(small_scenario(["......"], [((2, 0), (1, 0), (5, 0), (4, 0)), ((4, 0), (3, 0), (5, 0), (4, 0))]))
    f0, b0 = np.array([[[2, 0], [4, 0]]]), np.array([[[1, 0], [3, 0]]])  # car 1 ahead of car 0, both +x
    f1, b1 = np.array([[[3, 0], [5, 0]]]), np.array([[[2, 0], [4, 0]]])  # both move forward one cell
    both, present = np.array([[True, True]]), np.ones((1, 2), bool)
    hit = core.handover(f0, b0, f1, b1, present, both)[0]
    assert hit.tolist() == [[False, True], [False, False]]  # car 0 enters (3, 0), which car 1 held
    assert handover(f0, b0, f1, b1, both)[0]  # the tests' oracle agrees
    f1s, b1s = np.array([[[2, 0], [5, 0]]]), np.array([[[1, 0], [4, 0]]])  # car 0 waits
    assert not core.handover(f0, b0, f1s, b1s, present, np.array([[False, True]])).any()
    # both back up: now car 1 (backing) enters (3, 0), which car 0 held
    assert core.handover(f1, b1, f0, b0, present, both)[0].tolist() == [[False, False], [True, False]]


def test_step_cost_orders_makespan_first():
    assert STEP_COST > 6 * 10_000


# -- files ---------------------------------------------------------------------------------------------
def test_cli_writes_strategies_and_strip(tmp_path, capsys):
    out = tmp_path / "s.json"
    assert main(["--scenario", "parking_2v", "-o", str(out)]) == 0
    s = load_strategies(out)
    assert s.source["kind"] == "planner" and s.source["optimal"] is True
    assert s.source["options"] == {**BODY.to_dict(), "time_budget_s": 60.0, "node_budget": 2_000_000}
    assert s.source["options"]["rules"] == "body" and s.source["options"]["no_handover"] is True
    png = tmp_path / "s.png"
    assert png.exists() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = capsys.readouterr().out
    assert "optimal: makespan 7" in text and "car 1 (stay)" in text
    assert main(["--check", str(out)]) == 0


def test_cli_bad_input_is_one_line(tmp_path, capsys):
    assert main(["--scenario", "no_such_scenario", "-o", str(tmp_path / "s.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown scenario 'no_such_scenario'" in err[0]
    assert main(["--scenario", "parking_1v"]) == 2
    assert "-o/--output" in capsys.readouterr().err
    assert main(["--scenario", "parking_1v", "-o", str(tmp_path / "s.json"), "--body-clearance", "-1"]) == 2


def test_save_strip_handles_leave_stay_and_incomplete(tmp_path, parking_plans):
    from cr_torchrl.viz import poses_at, save_strip

    s = copy.deepcopy(parking_plans[4, "plain"].strategies)  # the fixture is shared: draw on a copy
    T = s.makespan
    at_end = poses_at(s, T + 1)
    for k, v in enumerate(s.scenario.vehicles):
        assert (at_end[k] is None) == (v.on_arrival == "leave")
    assert save_strip(s, tmp_path / "a" / "strip.png", cols=3).exists()
    s.arrived[0] = False  # an incomplete strategy (e.g. a truncated rollout) still draws
    s.states[0] = s.states[0] + [s.states[0][-2]] * 60  # ... even a long one, as a sample of its steps
    assert save_strip(s, tmp_path / "b.png", max_panels=12).exists()
    from cr_torchrl.viz import panel_steps

    assert panel_steps(7, 48) == list(range(8))
    steps = panel_steps(66, 12)
    assert steps[0] == 0 and steps[-1] == 66 and len(steps) == 12


# -- memory, many cars -----------------------------------------------------------------------------------
MEMORY_CHILD = """
import json, sys
from cr_opt.scenario import scenario_from_dict
from cr_torchrl.planner import plan
W = H = 60
rows = ["#" * W] + ["#" + "." * (W - 2) + "#" for _ in range(H - 2)] + ["#" * W]
sc = scenario_from_dict({"name": "big", "map": rows, "vehicles": [
    {"id": 0, "start": {"front": [6, 5], "back": [5, 5]}, "goal": {"front": [50, 40], "back": [49, 40]}},
    {"id": 1, "start": {"front": [50, 10], "back": [51, 10]}, "goal": {"front": [8, 45], "back": [9, 45]}}]})
r = plan(sc, time_budget_s=60)
# VmHWM is this process image's peak RSS; ru_maxrss would also count the forking parent (the test runner)
hwm = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM:"))
print(json.dumps({"status": r.status, "makespan": r.makespan, "maxrss_kb": hwm}))
"""


def test_planning_a_60x60_map_stays_under_1_gb():
    """The car-car table is translation-invariant (8 x 8 x 7 x 7 entries), the obstacle table per pose; the
    P x P table it replaced (P = 26,000 poses here) got this map killed at 23.7 GB. Peak RSS of a child."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", MEMORY_CHILD], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["status"] == "optimal" and got["makespan"] == 44
    assert got["maxrss_kb"] < 1024 * 1024, got


def lot_of(n):
    """n cars nose to tail in the lanes of a 9 x 4 lot, each to leave one lane up."""
    rows = [".........", ".........", ".........", "........."]
    return small_scenario(rows, [((2 * (k % 4) + 1, k // 4 * 2), (2 * (k % 4), k // 4 * 2),
                                  (2 * (k % 4) + 1, k // 4 * 2 + 1), (2 * (k % 4), k // 4 * 2 + 1)) for k in range(n)])


def test_more_cars_than_joint_astar_takes_are_planned_by_prioritized_planning():
    sc = lot_of(8)
    r = plan(sc, time_budget_s=30)
    assert r.status == "feasible" and not r.optimal and r.found
    assert "joint A* handles at most 6 cars: prioritised planning" in r.reason
    assert r.strategies.source["reason"] == r.reason
    assert check_strategies(r.strategies, rules="body").ok and check_strategies(r.strategies).ok


def test_cli_six_cars_out_of_joint_budget_falls_back_with_progress(tmp_path, capsys):
    path = tmp_path / "six.yaml"
    path.write_text(json.dumps(lot_of(6).to_dict()))
    out = tmp_path / "six.json"
    t = time.monotonic()
    assert main(["--scenario", str(path), "-o", str(out), "--no-png", "--nodes", "3", "--budget", "20"]) == 0
    assert time.monotonic() - t < 30
    cap = capsys.readouterr()
    assert "6 cars, rules" in cap.err and "prioritised, order" in cap.err and "a valid plan" in cap.err
    assert "feasible: makespan" in cap.out
    s = load_strategies(out)
    assert s.complete and s.source["status"] == "feasible" and check_strategies(s, rules="body").ok
