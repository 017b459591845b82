"""The joint stage in windows of grid steps (``cr_opt.stages.windows``, ``OptConfig.joint_window``)."""

from dataclasses import replace

import numpy as np
import pytest
from opt_helpers import DATA, assert_on_the_strategy

from cr_opt.config import OptConfig, OptConfigError
from cr_opt.guide import car_guide, guide_piece
from cr_opt.solve import solve
from cr_opt.stages.windows import put_columns, window_columns, window_guides, window_plan, window_points
from cr_opt.strategies import load_strategies

FAST = dict(degree=3, elements_per_step=2, step_time="per_step")


def test_window_plan_keeps_every_step_once_and_ends_at_the_horizon():
    assert window_plan(7, 8, 3) == [(0, 7, 7)]  # short: the whole horizon
    assert window_plan(11, 8, 3) == [(0, 11, 11)]
    assert window_plan(12, None, 3) == [(0, 12, 12)]
    plan = window_plan(16, 5, 2)
    assert plan == [(0, 7, 5), (5, 12, 10), (10, 16, 16)]
    for K, w, o in [(12, 8, 3), (46, 8, 3), (23, 5, 2), (9, 1, 0), (30, 4, 6)]:
        plan = window_plan(K, w, o)
        kept = [k for k0, _, kc in plan for k in range(k0, kc)]
        assert kept == list(range(K)), (K, w, o)  # consecutive, no gap, no step twice
        assert all(k1 - k0 <= w + o and kc <= k1 for k0, k1, kc in plan)
        assert all(a[2] == b[0] for a, b in zip(plan, plan[1:]))  # each starts where the last kept ended
        assert plan[-1][1] == plan[-1][2] == K


def test_window_points_shift_and_leave_out_a_later_windows_fixed_start():
    pts = {(0, 0): [0.0, 0.5, 4.0, 4.5, 8.0, 8.5], (1, 3): [9.0]}
    assert window_points(pts, 0, 4) == {(0, 0): [0.0, 0.5, 4.0]}
    assert window_points(pts, 4, 8) == {(0, 0): [0.5, 4.0]}  # u = 4 is the start of this window: fixed
    assert window_points(pts, 8, 12) == {(0, 0): [0.5], (1, 3): [1.0]}


def test_window_columns_round_trip_and_stop_at_the_horizon():
    d = 3
    Z = np.arange(5 * (6 * d + 1), dtype=float).reshape(5, -1)
    U = np.arange(2 * 6, dtype=float).reshape(2, -1)
    Zw, Uw = window_columns(Z, U, 2, 5, d)
    assert np.array_equal(Zw, Z[:, 6:16]) and np.array_equal(Uw, U[:, 2:5])
    Zp, Up = window_columns(Z, U, 4, 9, d)  # past the horizon: clipped to it
    assert Zp.shape == (5, 2 * d + 1) and Up.shape == (2, 2)
    Zl, Ul = window_columns(Z, U, 7, 9, d)  # wholly past it: the final state, no inputs
    assert np.array_equal(Zl, Z[:, -1:]) and Ul.shape == (2, 0)
    Z2, U2 = Z.copy(), U.copy()
    put_columns(Z2, U2, 2, Zw + 1000, Uw + 1000, d)
    assert np.array_equal(Z2[:, 6:16], Z[:, 6:16] + 1000) and np.array_equal(U2[:, 2:5], U[:, 2:5] + 1000)
    assert np.array_equal(Z2[:, :6], Z[:, :6]) and np.array_equal(Z2[:, 16:], Z[:, 16:])


@pytest.fixture(scope="module")
def strategies():
    return load_strategies(DATA / "opt_2v_conflict.json")  # car 0 leaves after 12 steps, car 1 stays after 5


def test_window_guides_cut_each_strategy_and_follow_the_stay_leave_rule(strategies):
    s = strategies
    cfg = OptConfig(**FAST)
    guides = {i: car_guide(s.scenario, s.states[i], i, cfg) for i in s.states}
    assert (guides[0].K, guides[1].K, guides[0].on_arrival, guides[1].on_arrival) == (12, 5, "leave", "stay")
    z = {i: np.array([1.0, 2.0, 0.3, 0.5, 0.1]) for i in guides}
    w = window_guides(guides, 3, 7, z)
    assert (w[0].K, w[1].K) == (4, 2) and not w[0].ends and w[1].ends  # car 1's strategy ends at step 5
    assert w[0].back == guides[0].back[3:8] and w[0].directions == guides[0].directions[3:7]
    assert np.array_equal(w[0].z0, z[0]) and not w[0].arrived and w[1].arrived
    late = window_guides(guides, 6, 10, z)
    assert late[1].K == 0 and late[1].ends  # a stay car that has arrived stands at its final state
    gone = {0: guides[0], 1: replace(guides[1], on_arrival="leave")}
    assert set(window_guides(gone, 6, 10, z)) == {0}  # a leave car that has arrived is gone
    whole = guide_piece(guides[0], 0, 12)
    assert whole.K == 12 and whole.ends and whole.arrived == guides[0].arrived


def test_joint_window_must_be_positive():
    with pytest.raises(OptConfigError, match="joint_window"):
        OptConfig(joint_window=0)
    with pytest.raises(OptConfigError, match="joint_overlap"):
        OptConfig(joint_overlap=-1)
    assert OptConfig(joint_window=None).joint_window is None


def test_a_windowed_joint_stage_keeps_the_strategy_and_verifies(strategies):
    # windows of 3 kept steps and 1 overlap step over car 0's 12 steps: car 1 arrives in the second window
    # and then stands (stay); each window starts where the previous one kept its end
    s = strategies
    lines: list[str] = []
    r = solve(s, OptConfig(**FAST, joint_window=3, joint_overlap=1), progress=lines.append)
    assert r.status == "solved" and r.verified, (r.status, r.verification["problems"])
    wins = [rec.extra["window"] for rec in r.stages if rec.name == "joint"]
    assert [w for w in dict.fromkeys(map(tuple, wins))] == [(0, 4), (3, 7), (6, 10), (9, 12)]
    assert any("4 windows joined; exact check clean" in x for x in lines)
    T = np.asarray(r.step_times)
    assert len(T) == 12 and np.all((T >= 0.5 - 1e-6) & (T <= 10 + 1e-6))
    ends = assert_on_the_strategy(s, r)  # the rear axle in the back cell of step k at its end
    for i, tr in r.trajectories.items():
        # no jump at a window seam: the states are continuous across the kept boundaries
        for k in (3, 6, 9):
            if k < s.horizon(i):
                j = int(np.searchsorted(tr.t, ends[k]))
                assert abs(tr.v[j] - tr.v[j - 1]) < 0.2 and np.hypot(tr.x[j] - tr.x[j - 1], tr.y[j] - tr.y[j - 1]) < 0.2
