"""The single-car stages and the dual warm starts, each built and solved on its own."""

import math

import numpy as np
import pytest
from opt_helpers import DATA, exact_distance
from scipy.integrate import solve_ivp

from cr_opt.collocation import column_u, evaluate
from cr_opt.config import OptConfig
from cr_opt.guide import car_guide
from cr_opt.model import bicycle_np
from cr_opt.polytopes import body_vertices, hrep_from_vertices
from cr_opt.stages import bezier_states, build_guided, build_obca, build_static_dual_ws, static_selection
from cr_opt.stages.joint import build_pair_dual, pair_point_distances, pair_selection
from cr_opt.stages.obca import intervals, pair_duals_from, static_duals_from, ukey
from cr_opt.strategies import load_strategies

CFG = OptConfig(degree=3, elements_per_step=2)


@pytest.fixture(scope="module")
def backout():
    s = load_strategies(DATA / "opt_1v_backout.json")
    g = car_guide(s.scenario, s.states[0], 0, CFG)
    sol = build_guided(s.scenario, g, CFG, bezier_states(s.scenario, g, CFG)).solve()
    return s, g, sol


def _integrate(z0, U, h, wb):
    """Integrate the element-wise inputs exactly (RK45, tight tolerances) from z0; states at element ends."""
    out, z = [z0], np.asarray(z0, float)
    for j in range(U.shape[1]):
        r = solve_ivp(lambda _t, q, u=U[:, j]: bicycle_np(q, u, wb), (0, h), z, rtol=1e-10, atol=1e-10)
        z = r.y[:, -1]
        out.append(z)
    return np.array(out).T


def test_guided_stage_meets_the_squares_the_final_box_and_the_dynamics(backout):
    s, g, sol = backout
    assert sol.success, sol.status
    Z, U = sol.values["c0Z"], sol.values["c0U"]
    E, d, wb = CFG.elements_per_step, CFG.degree, s.scenario.vehicle.wheelbase
    tol = 1e-6
    for k in range(g.K + 1):  # at t = k Ts: rear axle in the back square, front axle in the front square
        x, y, psi = Z[:3, k * E * d]
        b, f = g.back[k], g.front[k]
        fx, fy = x + wb * math.cos(psi), y + wb * math.sin(psi)
        assert b[0] - tol <= x <= b[1] + tol and b[2] - tol <= y <= b[3] + tol, k
        assert f[0] - tol <= fx <= f[1] + tol and f[2] - tol <= fy <= f[3] + tol, k
    zf = Z[:, -1]
    assert abs(zf[2] - g.goal_psi) <= math.pi / 10 + tol and abs(zf[3]) < tol and abs(zf[4]) < tol
    assert np.allclose(U[:, -1], 0)
    vp = s.scenario.vehicle
    assert np.all(Z[3] >= vp.v[0] - tol) and np.all(Z[3] <= vp.v[1] + tol)
    assert np.all(np.abs(U[0]) <= vp.a[1] + tol) and np.all(np.abs(U[1]) <= vp.omega[1] + tol)
    # the collocation trajectory agrees with an accurate integration of its own inputs
    h = CFG.Ts_bar / E
    ends = _integrate(Z[:, 0], U, h, wb)
    assert np.max(np.hypot(*(ends[:2] - Z[:2, ::d]))) < 0.1


def test_hobca_duals_bound_the_exact_distance(backout):
    s, g, sol = backout
    Z = sol.values["c0Z"]
    pts = static_selection(s.scenario, Z, CFG.degree, None)
    ws = build_static_dual_ws(s.scenario, Z, pts, CFG).solve()
    assert ws.success
    duals = static_duals_from(ws, "", pts)
    A_b = [np.asarray(o, float) for o in s.scenario.obstacles]
    P = body_vertices(s.scenario.vehicle, *Z[:3])
    x0, x1, y0, y1 = s.scenario.vehicle.body_box()
    gv = np.array([x1, y1, -x0, -y0])
    for m, O in enumerate(A_b):
        A, b = hrep_from_vertices(O)
        exact = np.array([exact_distance(P[c], O) for c in range(Z.shape[1])])
        best = np.full(Z.shape[1], -np.inf)
        for c, lam, mu in _static_pieces(duals.vals[(m, 0)], pts[(m, 0)]):
            bound = (A @ Z[:2, c] - b) @ lam - gv @ mu
            assert bound <= exact[c] + 1e-3  # weak duality, at every end of every interval
            best[c] = max(best[c], bound)
        far = exact > 0.2
        assert np.all(best[far] >= exact[far] - 0.1)  # and nearly tight where separated


@pytest.mark.parametrize("degree, per_element", [(5, 2), (5, 3), (3, 2), (5, 5), (5, None)])
def test_static_block_columns_are_a_chained_subset_of_the_columns(degree, per_element):
    from cr_opt.stages.obca import MAX_GAP, block_columns

    N = 4
    full = [ukey(u) for u in column_u(N, degree)]
    us = [ukey(u) for u in block_columns(N, degree, per_element)]
    k = degree if per_element is None else min(per_element, degree)
    assert set(us) <= set(full) and us == sorted(us) and us[0] == 0.0
    assert len(us) == 1 + N * k
    for j in range(N):  # the same points in every element
        assert len([u for u in us if j < u <= j + 1]) == k
    assert max(np.diff(us[1:])) <= MAX_GAP  # consecutive points chain into intervals: no single points
    assert intervals(us[1:])[2] == []


def test_static_selection_on_fewer_columns_keeps_the_near_ones(backout):
    s, g, sol = backout
    Z = sol.values["c0Z"]
    every = static_selection(s.scenario, Z, CFG.degree, 0.75)
    some = static_selection(s.scenario, Z, CFG.degree, 0.75, per_element=2)
    from cr_opt.stages.obca import block_columns

    cols = {ukey(u) for u in block_columns((Z.shape[1] - 1) // CFG.degree, CFG.degree, 2)}
    assert some and sum(map(len, some.values())) < sum(map(len, every.values()))
    for key, us in every.items():  # exactly the near points that are block columns
        assert some.get(key, []) == [u for u in us if u in cols]


def _static_pieces(vals, us):
    """(point, lambda, mu) for every end of every interval and every single point of one block."""
    ia, ib, single = intervals(list(us))
    out = []
    for q, (a, b) in enumerate(zip(ia, ib, strict=True)):
        out += [(a, vals["lamI"][:, q], vals["muA"][:, q]), (b, vals["lamI"][:, q], vals["muB"][:, q])]
    out += [(c, vals["lamS"][:, q], vals["muS"][:, q]) for q, c in enumerate(single)]
    return out


def test_obca_stage_is_collision_free_at_its_points(backout):
    s, g, sol = backout
    Z, U = sol.values["c0Z"], sol.values["c0U"]
    pts = static_selection(s.scenario, Z, CFG.degree, None)
    ws = build_static_dual_ws(s.scenario, Z, pts, CFG).solve()
    ob = build_obca(s.scenario, g, CFG, Z, U, pts, static_duals_from(ws, "", pts)).solve()
    assert ob.success, ob.status
    Zo = ob.values["c0Z"]
    P = body_vertices(s.scenario.vehicle, *Zo[:3])
    for O in s.scenario.obstacles:
        d = min(exact_distance(P[c], np.asarray(O, float)) for c in range(Zo.shape[1]))
        assert d >= CFG.d_min - 1e-4


def test_pair_selection_and_joint_duals():
    s = load_strategies(DATA / "opt_2v_pass.json")
    guides = {i: car_guide(s.scenario, s.states[i], i, CFG) for i in (0, 1)}
    Zs = {i: bezier_states(s.scenario, guides[i], CFG) for i in (0, 1)}
    every = pair_selection(s.scenario, guides, Zs, OptConfig(degree=3, elements_per_step=2, pair_margin=None))
    N = guides[0].K * CFG.elements_per_step
    assert every[(0, 1, 0)] == pytest.approx(list(column_u(N, CFG.degree)[1:]))
    near = pair_selection(s.scenario, guides, Zs, OptConfig(degree=3, elements_per_step=2, pair_margin=1.0))
    dist = pair_point_distances(s.scenario, Zs, every, CFG.degree)[(0, 1, 0)]
    assert near[(0, 1, 0)] == [u for u, dd in zip(every[(0, 1, 0)], dist, strict=True) if dd < 1.0]
    ws = build_pair_dual(s.scenario, Zs, every, CFG).solve()
    assert ws.success
    pd = pair_duals_from(ws, every)
    # the separating-hyperplane bound never exceeds the exact distance and is tight where they are apart
    G = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], float)
    x0, x1, y0, y1 = s.scenario.vehicle.body_box()
    g = np.array([x1, y1, -x0, -y0])
    h = CFG.Ts_bar / CFG.elements_per_step
    t = np.array(every[(0, 1, 0)]) * h
    zi = evaluate(Zs[0], np.zeros((2, N)), h, CFG.degree, t)[0]
    zj = evaluate(Zs[1], np.zeros((2, N)), h, CFG.degree, t)[0]
    def b_of(z):
        R = np.array([[math.cos(z[2]), -math.sin(z[2])], [math.sin(z[2]), math.cos(z[2])]])
        return g + G @ R.T @ z[:2]

    vals = pd.vals[(0, 1, 0)]
    ia, ib, single = intervals(every[(0, 1, 0)])
    assert not single  # consecutive columns are joined by intervals
    for q, (a, b) in enumerate(zip(ia, ib, strict=True)):
        for c, end in ((a, "A"), (b, "B")):
            bound = -b_of(zi[:, c]) @ vals[f"lij{end}"][:, q] - b_of(zj[:, c]) @ vals[f"lji{end}"][:, q]
            assert bound <= dist[c] + 1e-3  # weak duality
            assert bound >= min(dist[c] - 0.3, 0.3)  # and certifies the separation (one direction for
            # both ends of an interval is conservative while the cars pass each other)


def test_intervals_join_close_points_only():
    a, b, single = intervals([0.0, 0.3, 0.5, 2.0, 2.4, 5.0])
    assert (a, b, single) == ([0, 1, 3], [1, 2, 4], [5])
    assert intervals([0.0, 0.3, 0.5, 2.0], max_gap=None) == ([], [], [0, 1, 2, 3])  # interval_gap: null


def test_single_point_duals_reach_the_exact_distance(backout):
    """Without intervals (``interval_gap: null``) each point has its own direction, so the H-OBCA fit is the
    exact distance wherever the body is clear: a clear trajectory is a feasible start. With the shared
    directions of intervals the bound can fall far below it where the closest feature changes (a generated
    lot: 0.15 m short at points 0.06 m clear, and the joint stage ended Infeasible_Problem_Detected)."""
    s, g, sol = backout
    Z = sol.values["c0Z"]
    cfg = OptConfig(degree=CFG.degree, elements_per_step=CFG.elements_per_step, interval_gap=None)
    pts = static_selection(s.scenario, Z, cfg.degree, 1.0)
    ws = build_static_dual_ws(s.scenario, Z, pts, cfg).solve()
    assert ws.success
    duals = static_duals_from(ws, "", pts)
    P = body_vertices(s.scenario.vehicle, *Z[:3])
    x0, x1, y0, y1 = s.scenario.vehicle.body_box()
    gv = np.array([x1, y1, -x0, -y0])
    cols = {ukey(u): c for c, u in enumerate(column_u((Z.shape[1] - 1) // cfg.degree, cfg.degree))}
    checked = 0
    for (m, tag), us in pts.items():
        vals = duals.vals[(m, tag)]
        assert set(vals) == {"lamS", "muS"}  # single points only
        A, b = hrep_from_vertices(np.asarray(s.scenario.obstacles[m], float))
        for q, u in enumerate(us):
            c = cols[ukey(u)]
            exact = exact_distance(P[c], np.asarray(s.scenario.obstacles[m], float))
            bound = (A @ Z[:2, c] - b) @ vals["lamS"][:, q] - gv @ vals["muS"][:, q]
            if exact > 0:
                assert exact - 1e-2 <= bound <= exact + 1e-3, (m, u, exact, bound)
                checked += 1
    assert checked > 10


def test_pair_extent_follows_stay_and_leave():
    from types import SimpleNamespace as NS

    from cr_opt.stages.joint import pair_extent
    stay, leave = NS(on_arrival="stay"), NS(on_arrival="leave")
    assert pair_extent(leave, leave, 10, 20) == 10  # the first to leave ends the pair
    assert pair_extent(stay, leave, 10, 20) == 20  # a parked car stays an obstacle for the other
    assert pair_extent(leave, stay, 10, 20) == 10  # the other has left before this one ends
    assert pair_extent(stay, stay, 10, 20) == 20


def test_exact_check_finds_a_planted_overlap_and_adds_tagged_points():
    from cr_opt.stages.joint import dense_check
    s = load_strategies(DATA / "opt_2v_pass.json")
    guides = {i: car_guide(s.scenario, s.states[i], i, CFG) for i in (0, 1)}
    Z = {i: bezier_states(s.scenario, guides[i], CFG) for i in (0, 1)}
    N = guides[0].K * CFG.elements_per_step
    U = {i: np.zeros((2, N)) for i in (0, 1)}
    static = {i: {} for i in (0, 1)}
    clean = dense_check(s.scenario, guides, Z, U, CFG.Ts_bar, CFG, {}, static, tag=7)
    assert not clean.new_pairs and clean.min_pair > 0.5  # they pass each other in two lanes
    Z[1] = Z[0].copy()
    Z[1][1] += 1.0  # car 1 drives 1 m beside car 0: the 1.8 m wide bodies overlap
    chk = dense_check(s.scenario, guides, Z, U, CFG.Ts_bar, CFG, {}, static, tag=7)
    assert chk.min_pair < 0 and not chk.clean
    (key, us), = chk.new_pairs.items()
    assert key == (0, 1, 7) and len(us) > N  # columns, midpoints and a fine grid of the violated elements
    again = dense_check(s.scenario, guides, Z, U, CFG.Ts_bar, CFG, chk.new_pairs, static, tag=8)
    assert set(again.new_pairs.get((0, 1, 8), [])).isdisjoint(us)  # existing points are not added twice


def test_a_failed_joint_solve_names_where_its_last_iterate_breaks_the_constraints():
    from cr_opt.budget import Budget
    from cr_opt.result import StageRecord
    from cr_opt.solve import _blame_iterate, _Run
    from cr_opt.stages.nlp import Solution

    s = load_strategies(DATA / "opt_2v_pass.json")
    lines: list[str] = []
    run = _Run(s, CFG, lines.append, Budget(None))
    guides = run.guides
    Z = {i: bezier_states(s.scenario, guides[i], CFG) for i in (0, 1)}
    E = CFG.elements_per_step
    U = {i: np.zeros((2, guides[i].K * E)) for i in (0, 1)}
    Z[1] = Z[0].copy()
    Z[1][1] += 1.0  # car 1 drives 1 m beside car 0 from the start: the bodies overlap at every step
    values = {"Ts": np.full((1, guides[0].K), CFG.Ts_bar), **{f"c{i}Z": Z[i] for i in Z}, **{f"c{i}U": U[i] for i in U}}
    sol = Solution("joint", "Infeasible_Problem_Detected", False, 42, 1.0, 0.0, values,
                   violations={"c1dyn": 0.25, "p0_1_0dist0": 1.5, "c0front_y": 0.01, "c1obs2_0dist0": 0.7})
    run.records.append(StageRecord("joint", sol.status, 42, success=False))
    _blame_iterate(run, guides, sol, Z, U, step0=2)
    last = run.records[-1].extra["last_iterate"]
    (c,) = [c for c in last["contacts"] if c["kind"] == "cars"]
    assert (c["car"], c["other_car"]) == (0, 1) and c["distance"] < 0
    assert 3 <= c["step"] <= 2 + guides[0].K  # counted from 1, after the window's first step
    assert last["violated"] == {"c1dyn": 0.25, "c0front_y": 0.01}  # the geometric blocks are the contacts' part
    assert run.last_blame.startswith("Infeasible_Problem_Detected with halfplane_fixed blocks; at its last iterate: "
                                     "cars 0 and 1 ")
    assert "car 1's dynamics violated by 0.25" in run.last_blame and "car 0's front-axle squares (y)" in run.last_blame
    assert any(m.startswith("stage joint: Infeasible_Problem_Detected") for m in lines)
    killed = Solution("joint", "Stopped", False, 0, 1.0, 0.0, values, killed=True)
    run.last_blame = None
    _blame_iterate(run, guides, killed, Z, U)  # a killed solve has only its warm start: nothing to say
    assert run.last_blame is None


def test_corridor_selection_takes_the_obstacles_near_each_steps_nominal_poses():
    # car 1 of the 2-car conflict drives down a one-cell slot in steps 3-5: the slot's two walls are 0.7 m from
    # its nominal bodies there and 2 m or more before; another obstacle is 1.6-1.8 m from its first three poses
    from cr_opt.stages.obca import corridor_selection

    s = load_strategies(DATA / "opt_2v_conflict.json")
    g = car_guide(s.scenario, s.states[1], 1, CFG)
    E, d = CFG.elements_per_step, CFG.degree
    N = g.K * E
    us = column_u(N, d)

    def selected(margin):
        return {k[0]: v for k, v in corridor_selection(s.scenario, g.nominal, N, d, E, margin, tag=7).items()}

    near = selected(0.75)
    assert set(near) == {0, 1}  # the slot walls only
    for m in (0, 1):  # every column of steps 2-4 (each ends or starts at a pose in the slot), no other
        assert near[m] == [ukey(u) for u in us if 2 * E - 1e-9 <= u <= 5 * E + 1e-9]
    wide = selected(2.0)
    assert wide[4] == [ukey(u) for u in us if u <= 3 * E + 1e-9]  # steps 0-2: poses 0-2 are within 2 m
    assert all(k[1] == 7 for k in corridor_selection(s.scenario, g.nominal, N, d, E, 2.0, tag=7))
    assert selected(0.1) == {}
