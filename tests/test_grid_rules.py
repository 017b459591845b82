"""The grid rules of shared/reference/parking_4v.md section 3, on small hand-made maps."""

import numpy as np
import pytest
from grid_helpers import small_scenario

from cr_opt.scenario import load_scenario
from cr_torchrl.grid.rules import (
    ACTION_NAMES,
    BL,
    BR,
    FL,
    FR,
    STOP,
    B,
    F,
    GridCore,
    Rewards,
    Rules,
    make_rules,
    reverse_action,
)

R = Rewards()


def make(rows, cars, **kw):
    """The rules on a small map: cars = [(start_front, start_back, goal_front, goal_back[, on_arrival])]."""
    return GridCore(small_scenario(rows, cars), **kw)


def step(core, state, actions):
    res = core.step(state, np.array([actions]))
    return res


def cells(state, i):
    return tuple(state.front[0, i]), tuple(state.back[0, i])


def test_worked_example_and_reverse():
    core = make(["....", "....", "....", "...."], [((1, 2), (1, 1), (3, 3), (3, 2))])
    expected = {FL: ((0, 3), (1, 2)), F: ((1, 3), (1, 2)), FR: ((2, 3), (1, 2)),
                BL: ((1, 1), (0, 0)), B: ((1, 1), (1, 0)), BR: ((1, 1), (2, 0))}
    f0, b0 = np.array([[[1, 2]]]), np.array([[[1, 1]]])
    for a, (ef, eb) in expected.items():
        nf, nb = core.apply(f0, b0, np.array([[a]]))
        assert (tuple(nf[0, 0]), tuple(nb[0, 0])) == (ef, eb), ACTION_NAMES[a]
    assert [int(reverse_action(a)) for a in range(7)] == [0, 6, 5, 4, 3, 2, 1]


def test_reverse_undoes_every_action_from_every_heading():
    core = make(["....."] * 5, [((2, 3), (2, 2), (4, 4), (4, 3))])
    center = np.array([2, 2])
    from cr_torchrl.grid.rules import DIRS

    for h in range(8):
        f, b = (center + DIRS[h])[None, None], center[None, None]
        for a in range(7):
            nf, nb = core.apply(f, b, np.array([[a]]))
            rf, rb = core.apply(nf, nb, reverse_action(np.array([[a]])))
            assert (rf == f).all() and (rb == b).all(), (h, ACTION_NAMES[a])


def test_wall_blocks_move_with_collision_penalty():
    core = make(["...", "#.#"], [((1, 1), (1, 0), (2, 1), (1, 1))])  # facing up, at the top row
    s = core.reset()
    res = step(core, s, [F])  # off the map
    assert cells(res.state, 0) == ((1, 1), (1, 0))
    d = np.sqrt(1 + 1)  # front (1,1)->(2,1), back (1,0)->(1,1)
    assert res.reward[0, 0] == pytest.approx(R.time + R.collision + R.distance * d)
    assert res.collided[0, 0] and not res.bounced[0, 0]


def test_stop_reward_and_distance_metrics():
    rows = ["......"]
    core = make(rows, [((1, 0), (0, 0), (5, 0), (4, 0))])
    res = step(core, core.reset(), [STOP])
    frob = np.sqrt(16 + 16)
    assert res.reward[0, 0] == pytest.approx(R.time + R.stop + R.distance * frob)
    core_c = make(rows, [((1, 0), (0, 0), (5, 0), (4, 0))], rewards=Rewards(metric="center"))
    res = step(core_c, core_c.reset(), [STOP])
    assert res.reward[0, 0] == pytest.approx(R.time + R.stop + R.distance * 4.0)


def test_path_distance_counts_the_moves_around_the_walls():
    # a U: the goal is above the start, behind a wall; the way round is east, up the right end, west
    rows = ["......", "#####.", "......"]
    cars = [((1, 0), (0, 0), (0, 2), (1, 2))]
    frob, path = make(rows, cars), make(rows, cars, rewards=Rewards(metric="path"))
    s0 = path.reset()
    assert path.distance(s0.front, s0.back)[0, 0] == 11  # the BFS: 11 moves round the wall
    res_f, res_p = step(frob, frob.reset(), [F]), step(path, s0, [F])
    # the first move east: further from the goal in a straight line, one move nearer along the way
    assert frob.distance(res_f.state.front, res_f.state.back)[0, 0] > frob.distance(s0.front, s0.back)[0, 0]
    assert res_p.reward[0, 0] == pytest.approx(R.time + R.distance * 10)
    # arriving: the distance term is 0, as under the other metrics
    line = make(["......"], [((4, 0), (3, 0), (5, 0), (4, 0))], rewards=Rewards(metric="path"))
    res = step(line, line.reset(), [F])
    assert res.terminated[0, 0] and res.reward[0, 0] == pytest.approx(R.time + R.goal)


def test_vehicle_collision_bounces_both():
    # two cars drive head-on into the same free cell
    core = make(["....."], [((1, 0), (0, 0), (4, 0), (3, 0)), ((3, 0), (4, 0), (1, 0), (0, 0))])
    res = step(core, core.reset(), [F, F])
    assert cells(res.state, 0) == ((1, 0), (0, 0)) and cells(res.state, 1) == ((3, 0), (4, 0))
    assert res.collided[0].all() and res.bounced[0].all()
    d = np.sqrt(9 + 9)
    assert res.reward[0, 0] == pytest.approx(R.time + R.collision + R.distance * d)


def test_x_crossing_is_a_collision():
    # P turns up-right through (1,0)-(2,1) while Q turns up-left through (2,0)-(1,1): no shared cell
    core = make(["....", "...."], [((1, 0), (0, 0), (3, 1), (2, 1)), ((2, 0), (3, 0), (0, 1), (1, 1))])
    s = core.reset()
    res = step(core, s, [FL, FR])
    assert res.collided[0].all() and res.bounced[0].all()
    assert cells(res.state, 0) == ((1, 0), (0, 0)) and cells(res.state, 1) == ((2, 0), (3, 0))
    # each move alone is fine
    res = step(core, s, [FL, STOP])
    assert not res.collided[0].any() and cells(res.state, 0) == ((2, 1), (1, 0))


def test_diagonal_between_two_walls_is_a_collision():
    # a diagonal car squeezed between two wall cells of its 2x2 block
    core = make(["..#", "#..", "..."], [((0, 0), (1, 0), (1, 2), (1, 1))])
    s = core.reset()
    res = step(core, s, [BR])  # heading -x, rear swings: new front (1,0), new back (1,0)-D[5]=(2,1)
    # block of (1,0)-(2,1): other cells (2,0) free and (1,1) free -> fine
    assert not res.collided[0, 0]
    core = make([".#.", "...", "#.."], [((1, 0), (2, 0), (2, 2), (2, 1))])
    res = step(core, core.reset(), [FR])  # heading -x, FR -> front (1,0)+D[3]=(0,1), back (1,0)
    # block of (0,1)-(1,0): other cells (0,0) wall and (1,1) free -> fine
    assert not res.collided[0, 0]
    core = make(["...", ".#.", "#.."], [((1, 0), (2, 0), (2, 2), (2, 1))])
    res = step(core, core.reset(), [FR])  # now (0,0) and (1,1) are both walls
    assert res.collided[0, 0] and cells(res.state, 0) == ((1, 0), (2, 0))


def test_bounce_back_extra_pass_without_penalty():
    # A follows B; B hits C and bounces back into the cell A just entered -> A bounces too, unpenalised
    rows = ["####.#", "####.#", "......"]
    core = make(rows, [((1, 0), (0, 0), (5, 0), (4, 0)),  # A
                       ((3, 0), (2, 0), (5, 0), (4, 0)),  # B
                       ((4, 1), (4, 2), (4, 0), (4, 1))])  # C, heading down
    res = step(core, core.reset(), [F, F, F])
    assert cells(res.state, 1) == ((3, 0), (2, 0)) and cells(res.state, 2) == ((4, 1), (4, 2))
    assert cells(res.state, 0) == ((1, 0), (0, 0))
    assert res.bounced[0].tolist() == [True, True, True]
    assert res.collided[0].tolist() == [False, True, True]
    dA = np.sqrt(16 + 16)
    assert res.reward[0, 0] == pytest.approx(R.time + R.distance * dA)


def test_extra_pass_runs_once():
    # D follows A follows B; B hits C. A bounces in the extra pass back into the cell D just entered,
    # but no third pass follows, so D stays where it moved
    rows = ["######.#", "######.#", "........"]
    core = make(rows, [((3, 0), (2, 0), (7, 0), (6, 0)),  # A
                       ((5, 0), (4, 0), (7, 0), (6, 0)),  # B
                       ((6, 1), (6, 2), (6, 0), (6, 1)),  # C, heading down
                       ((1, 0), (0, 0), (7, 0), (6, 0))])  # D
    res = step(core, core.reset(), [F, F, F, F])
    assert res.bounced[0].tolist() == [True, True, True, False]
    assert cells(res.state, 0) == ((3, 0), (2, 0))
    assert cells(res.state, 3) == ((2, 0), (1, 0))  # overlaps A's back: left as is


@pytest.mark.parametrize("mark", ["leave", "stay"])
def test_arrival_leave_and_stay(mark):
    # car 0 parks one step ahead; car 1 behind then drives through car 0's goal cells
    core = make(["........"], [((3, 0), (2, 0), (4, 0), (3, 0), mark), ((1, 0), (0, 0), (7, 0), (6, 0))])
    res = step(core, core.reset(), [F, STOP])
    assert res.terminated[0].tolist() == [True, False]
    assert res.reward[0, 0] == pytest.approx(R.time + R.goal)
    assert res.state.done[0, 0] and res.state.present[0, 0] == (mark == "stay")
    res = step(core, res.state, [B, F])  # car 0's action is ignored now
    assert res.reward[0, 0] == 0 and cells(res.state, 0) == ((4, 0), (3, 0))
    assert cells(res.state, 1) == ((2, 0), (1, 0))
    res = step(core, res.state, [STOP, F])
    if mark == "leave":
        assert not res.collided[0, 1] and cells(res.state, 1) == ((3, 0), (2, 0))
    else:
        assert res.collided[0, 1] and cells(res.state, 1) == ((2, 0), (1, 0))


def test_truncation_at_step_limit():
    core = make(["......"], [((1, 0), (0, 0), (5, 0), (4, 0))], max_steps=3)
    s = core.reset()
    for k in range(3):
        res = step(core, s, [STOP])
        s = res.state
        assert res.truncated[0, 0] == (k == 2)
    res = step(core, s, [F])  # past the limit nothing moves
    assert res.reward[0, 0] == 0 and cells(res.state, 0) == ((1, 0), (0, 0))


def test_batch_copies_are_independent():
    core = GridCore(load_scenario("parking_4v"))
    rng = np.random.default_rng(3)
    s = core.reset(8)
    singles = [core.reset(1) for _ in range(8)]
    for _ in range(200):
        a = rng.integers(0, 7, (8, 4))
        res = core.step(s, a)
        s = res.state
        for k in range(8):
            r1 = core.step(singles[k], a[k:k + 1])
            singles[k] = r1.state
            assert np.array_equal(r1.reward[0], res.reward[k])
            assert np.array_equal(r1.state.front[0], s.front[k])


def test_parking_4v_start_is_collision_free_and_actions_validated():
    core = GridCore(load_scenario("parking_4v"))
    s = core.reset()
    assert not core.colliding(s.front, s.back, s.present).any()
    with pytest.raises(ValueError, match="actions must be in"):
        core.step(s, np.array([[0, 0, 0, 9]]))


# -- the body rules -----------------------------------------------------------------------------------
def test_rules_validation():
    from cr_torchrl.grid.rules import BODY, PLAIN, Rules, make_rules

    assert make_rules("plain") == PLAIN == Rules() and make_rules("body") == BODY
    assert BODY.no_handover and BODY.body_clearance == 0.3 and BODY.obstacle_clearance == 0.05
    assert make_rules("body", obstacle_clearance=0.3).obstacle_clearance == 0.3
    assert make_rules("body", body_clearance=None).body_clearance is None  # None: that check off
    assert make_rules("plain", no_handover=True).name == "custom"
    with pytest.raises(ValueError, match="rules: unknown value 'physical'"):
        make_rules("physical")
    with pytest.raises(ValueError, match="body_clearance must be a distance >= 0"):
        Rules(body_clearance=-0.1)
    with pytest.raises(ValueError, match="rules: unknown value"):
        GridCore(load_scenario("parking_1v"), rules="bodies")


def test_handover_refused_under_body_allowed_under_plain():
    # car 0 follows car 1 in one lane; both drive forward: car 0 enters the cell car 1 leaves
    cars = [((2, 0), (1, 0), (7, 0), (6, 0)), ((4, 0), (3, 0), (8, 0), (7, 0))]
    plain = make(["........."], cars)
    res = step(plain, plain.reset(), [F, F])
    assert not res.collided.any() and cells(res.state, 0) == ((3, 0), (2, 0))
    for rules in ("body", Rules(no_handover=True)):
        core = make(["........."], cars, rules=rules)
        res = step(core, core.reset(), [F, F])
        # the car that enters is penalised and bounces; the car that left is not
        assert res.collided[0].tolist() == [True, False] and res.bounced[0].tolist() == [True, False]
        assert cells(res.state, 0) == ((2, 0), (1, 0)) and cells(res.state, 1) == ((5, 0), (4, 0))
        d = np.sqrt(25 + 25)  # car 0 back at (2,0)/(1,0), goal (7,0)/(6,0): 5 cells each in x
        assert res.reward[0, 0] == pytest.approx(R.time + R.collision + R.distance * d)
        # one step later the cell is free: following is fine
        res = step(core, res.state, [F, STOP])
        assert not res.collided.any() and cells(res.state, 0) == ((3, 0), (2, 0))


def test_body_in_obstacle_refused_under_body_allowed_under_plain():
    # turning FR from (0,1)/(0,0) ends diagonally beside the wall cell (0,2): the nominal body is 0.9 m inside
    # the obstacle the loader derives from that wall; the walled-X rule does not see it ((1,1) is free)
    rows = ["#....", ".....", "....."]
    cars = [((0, 1), (0, 0), (4, 0), (3, 0))]
    plain = make(rows, cars)
    res = step(plain, plain.reset(), [FR])
    assert not res.collided[0, 0] and cells(res.state, 0) == ((1, 2), (0, 1))
    core = make(rows, cars, rules="body")
    nf, nb = core.apply(np.array([0, 1]), np.array([0, 0]), FR)
    assert core.tables.obstacle[core._pose_id(nf, nb)] == pytest.approx(-0.9)
    res = step(core, core.reset(), [FR])
    # refused like a wall block: not made, r_c, no bounce
    assert res.collided[0, 0] and not res.bounced[0, 0] and cells(res.state, 0) == ((0, 1), (0, 0))
    d = np.sqrt(16 + 1 + 9 + 0)  # front (0,1)->(4,0), back (0,0)->(3,0)
    assert res.reward[0, 0] == pytest.approx(R.time + R.collision + R.distance * d)
    assert "its body at the new pose would be 0.900 m inside an obstacle" in core.explain(core.reset(),
                                                                                      np.array([[FR]]), 0)
    # a car that stops is not checked
    res = step(core, core.reset(), [STOP])
    assert not res.collided[0, 0] and cells(res.state, 0) == ((0, 1), (0, 0))


def test_swept_move_through_an_obstacle_refused_with_the_move_check():
    # parking_4v: a car in the lower slot's mouth, heading down, backs out swinging its rear (BL) into the
    # aisle. Both nominal poses clear the parked cars, but the body swept along cr_opt's Bezier between them
    # cuts 0.09 m into one: refused at a move clearance of 0.05 m, allowed by the default body rules (their
    # move check tolerates 0.5 m of the Bezier proxy, from the start pose)
    from dataclasses import replace

    from cr_opt.scenario import Pose2, Vehicle

    sc = load_scenario("parking_4v")
    car = Vehicle(id=0, start=Pose2((6, 5), (6, 6)), goal=Pose2((12, 6), (11, 6)))
    sc = replace(sc, vehicles=(car,))
    every = make_rules("body", move_clearance=0.05, move_check="all")
    for rules, refused in (("plain", False), ("body", False), (every, True),
                           (make_rules("body", move_clearance=0.05), True),  # from the start pose: refused too
                           (make_rules("body", move_clearance=None), False)):
        core = GridCore(sc, rules=rules)
        res = core.step(core.reset(), np.array([[BL]]))
        assert res.collided[0, 0] == refused, rules
        assert cells(res.state, 0) == (((6, 5), (6, 6)) if refused else ((6, 6), (7, 7)))
        if rules is every:
            t = core.tables
            assert t.obstacle[core._pose_id(np.array([6, 6]), np.array([7, 7]))] >= 0.05  # the end pose is clear
            assert t.swept[core._pose_id(np.array([6, 5]), np.array([6, 6])), BL] == pytest.approx(-0.09, abs=0.01)
        if refused:
            assert "comes 0.09" in core.explain(core.reset(), np.array([[BL]]), 0)
            assert "(the move check)" in core.explain(core.reset(), np.array([[BL]]), 0)


def test_body_clearance_marks_the_moving_cars_only():
    # two lanes; car 1 (heading -x) drives up to car 0: 0.9 m apart along x, 0.7 m across -> 1.14 m
    rows = ["......", "......"]
    c1 = ((4, 1), (5, 1), (0, 1), (1, 1))
    core = make(rows, [((1, 0), (0, 0), (5, 0), (4, 0)), c1], rules=Rules(body_clearance=1.2))
    res = step(core, core.reset(), [F, F])  # both move and end 1.14 m apart: both marked
    assert res.collided[0].tolist() == [True, True] and res.bounced[0].tolist() == [True, True]
    core = make(rows, [((2, 0), (1, 0), (5, 0), (4, 0)), c1], rules=Rules(body_clearance=1.2))
    res = step(core, core.reset(), [STOP, F])  # car 0 waits: only the car that moved is penalised
    assert res.collided[0].tolist() == [False, True] and cells(res.state, 1) == ((4, 1), (5, 1))
    assert core.explain(core.reset(), np.array([[STOP, F]]), 1).startswith("its body comes 1.140 m from the "
                                                                          "body of car 0")
    res = step(make(rows, [((2, 0), (1, 0), (5, 0), (4, 0)), c1], rules=Rules(body_clearance=1.1)),
               core.reset(), [STOP, F])
    assert not res.collided.any()


def test_pair_table_is_exact_within_its_reach_and_safe_beyond():
    """The translation-invariant car-car table against the exact polygon distance of the two bodies at their
    nominal poses, for every pair of poses of parking_4v."""
    from cr_opt.geometry import body_polygons, polygon_distances
    from cr_torchrl.grid.body import reach
    from cr_torchrl.planner.heuristics import pose_table

    sc = load_scenario("parking_4v")
    core = GridCore(sc, rules="body")
    table = pose_table(core)
    P = table.size
    poses = np.array([sc.nominal_pose(table.pose(i)) for i in range(P)])
    bodies = body_polygons(sc.vehicle, poses[:, 0], poses[:, 1], poses[:, 2])
    i, j = (a.reshape(-1) for a in np.meshgrid(np.arange(P), np.arange(P), indexing="ij"))
    exact = polygon_distances(bodies[i], bodies[j])
    looked_up = core.tables.pair_distance(table.back[i], core.heading(table.front[i], table.back[i]),
                                          table.back[j], core.heading(table.front[j], table.back[j]))
    R = core.tables.R
    assert R == reach(sc, 0.3) == 3  # from the car's size, the cell size and the clearance
    inside = (np.abs(table.back[j] - table.back[i]) <= R).all(-1)
    assert inside.sum() > 0.3 * len(i) and (~inside).sum() > 0.1 * len(i)  # both sides are exercised
    np.testing.assert_allclose(looked_up[inside], exact[inside], rtol=0, atol=1e-9)
    assert (exact[~inside] > 0.3).all() and np.isinf(looked_up[~inside]).all()
    # the step's boolean lookup says the same as the distances
    close = core.too_close(np.stack([table.front[i], table.front[j]], 1), np.stack([table.back[i], table.back[j]], 1),
                           np.ones((len(i), 2), bool))[:, 0, 1]
    assert np.array_equal(close[i != j], (exact < 0.3)[i != j])


def test_move_check_from_the_start_pose_only():
    """move_check="start": the swept-body check covers a car's moves from its start pose (cr_opt holds it
    there exactly, at rest), not the same move later in the episode."""
    from dataclasses import replace

    from cr_opt.scenario import Pose2, Vehicle

    sc = load_scenario("parking_4v")
    rules = make_rules("body", move_clearance=0.05, move_check="start")
    at_pose = replace(sc, vehicles=(Vehicle(id=0, start=Pose2((6, 5), (6, 6)), goal=Pose2((12, 6), (11, 6))),))
    core = GridCore(at_pose, rules=rules)
    res = core.step(core.reset(), np.array([[BL]]))
    assert res.collided[0, 0] and cells(res.state, 0) == ((6, 5), (6, 6))
    # start one cell further up the slot: F brings the car to that pose, and BL from there is allowed
    above = replace(sc, vehicles=(Vehicle(id=0, start=Pose2((6, 6), (6, 7)), goal=Pose2((12, 6), (11, 6))),))
    core = GridCore(above, rules=rules)
    res = core.step(core.reset(), np.array([[F]]))
    assert not res.collided[0, 0] and cells(res.state, 0) == ((6, 5), (6, 6))
    res = core.step(res.state, np.array([[BL]]))
    assert not res.collided[0, 0] and cells(res.state, 0) == ((6, 6), (7, 7))
    core = GridCore(above, rules=make_rules("body", move_clearance=0.05, move_check="all"))
    res = core.step(core.step(core.reset(), np.array([[F]])).state, np.array([[BL]]))
    assert res.collided[0, 0]  # the check on every move refuses it there too
    with pytest.raises(ValueError, match="move_check: unknown value"):
        Rules(move_clearance=0.0, move_check="first")
