"""The grid rules of shared/reference/parking_4v.md section 3, on small hand-made maps."""

import numpy as np
import pytest
from grid_helpers import small_scenario

from cr_opt.scenario import load_scenario
from cr_torchrl.grid.rules import ACTION_NAMES, BL, BR, FL, FR, STOP, B, F, GridCore, Rewards, reverse_action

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
