"""Building blocks: bicycle model, polytopes and exact distances, guide data, Bezier guess, Radau collocation."""

import math

import casadi as ca
import numpy as np
import pytest
from opt_helpers import DATA, brute_distance

from cr_opt.bezier import bezier_guess
from cr_opt.collocation import column_u, dynamics_residuals, evaluate, point_times, quadrature, radau, states_at
from cr_opt.config import OptConfig
from cr_opt.guide import car_guide, cell_square
from cr_opt.model import bicycle, bicycle_np
from cr_opt.polytopes import body_hrep, body_vertices, box_hrep, hrep_from_vertices, polygon_distance
from cr_opt.scenario import VehicleParams, load_scenario
from cr_opt.strategies import load_strategies


# -- model --------------------------------------------------------------------------------------------------
def test_bicycle_sx_matches_numpy():
    f = bicycle(2.5)
    z, u = np.array([1.0, 2.0, 0.3, -1.2, 0.4]), np.array([0.5, -0.7])
    assert np.allclose(np.asarray(f(z, u)).ravel(), bicycle_np(z, u, 2.5))
    assert np.asarray(f(z, u)).ravel()[2] == pytest.approx(-1.2 / 2.5 * math.tan(0.4))
    assert isinstance(f.sx_in(0), ca.SX)


# -- polytopes ----------------------------------------------------------------------------------------------
def test_hrep_rows_are_unit_and_tight():
    V = np.array([[0, 0], [3, 0], [4, 2], [1, 3]], float)
    A, b = hrep_from_vertices(V)
    assert np.allclose(np.linalg.norm(A, axis=1), 1)
    assert np.all(A @ V.mean(0) < b)  # interior
    for k in range(4):  # each edge's two vertices lie on its face
        assert A[k] @ V[k] == pytest.approx(b[k]) and A[k] @ V[(k + 1) % 4] == pytest.approx(b[k])


def test_body_hrep_is_the_box_about_the_rear_axle():
    G, g = body_hrep(VehicleParams())
    assert np.allclose(np.linalg.norm(G, axis=1), 1)
    for p, inside in (((-0.59, 0.89), True), ((3.29, -0.89), True), ((-0.61, 0), False), ((3.31, 0), False),
                      ((0, 0.91), False)):
        assert bool(np.all(G @ np.array(p) <= g)) is inside
    A, b = box_hrep(-0.6, 3.3, -0.9, 0.9)
    assert np.allclose(A, G) and np.allclose(b, g)
    P = body_vertices(VehicleParams(), 1.0, 2.0, math.pi / 2)[0]  # heading up: the body spans y 1.4..5.3
    assert P[:, 1].min() == pytest.approx(1.4) and P[:, 1].max() == pytest.approx(5.3)
    assert P[:, 0].min() == pytest.approx(0.1) and P[:, 0].max() == pytest.approx(1.9)


def test_polygon_distance_exact_cases():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    assert polygon_distance(sq, sq + [2, 0]) == pytest.approx(1.0)
    assert polygon_distance(sq, sq + [2, 2]) == pytest.approx(math.sqrt(2))
    assert polygon_distance(sq, sq + [0.75, 0.1]) == pytest.approx(-0.25)
    batch = polygon_distance(np.stack([sq, sq]), np.stack([sq + [3, 0], sq + [0, 1.5]]))
    assert np.allclose(batch, [2.0, 0.5])


def test_polygon_distance_matches_brute_force():
    rng = np.random.default_rng(0)
    vp = VehicleParams()
    for _ in range(30):
        p, q = rng.uniform(-3, 3, 3), rng.uniform(-3, 3, 3)
        P, Q = body_vertices(vp, *p)[0], body_vertices(vp, *q)[0]
        d = polygon_distance(P, Q)
        if d > 0:
            assert d == pytest.approx(brute_distance(P, Q), abs=2e-3)


# -- guide --------------------------------------------------------------------------------------------------
def test_cell_squares_shrink_inward():
    sc = load_scenario("parking_1v")
    assert cell_square(sc, (6, 7)) == (15.0, 17.5, 17.5, 20.0)
    assert cell_square(sc, (6, 7), 0.5) == (15.5, 17.0, 18.0, 19.5)


def test_car_guide_of_the_backout_strategy():
    s = load_strategies(DATA / "opt_1v_backout.json")
    g = car_guide(s.scenario, s.states[0], 0, OptConfig())
    assert g.K == 8 and g.directions == [-1, -1, 1, 1, 1, 1, 1, 1]
    assert np.allclose(g.z0, [16.25, 18.75, math.pi / 2, 0, 0])
    wb = s.scenario.vehicle.wheelbase
    for k, (x, y, psi) in enumerate(g.nominal):  # nominal poses satisfy their own squares
        b, f = g.back[k], g.front[k]
        assert b[0] <= x <= b[1] and b[2] <= y <= b[3]
        fx, fy = x + wb * math.cos(psi), y + wb * math.sin(psi)
        assert f[0] - 1e-9 <= fx <= f[1] + 1e-9 and f[2] - 1e-9 <= fy <= f[3] + 1e-9
    assert g.goal_back_cell == (27.5, 30.0, 15.0, 17.5)  # the paper's Table 1 box for car 0
    assert g.goal_psi == pytest.approx(0.0)


def test_headings_unwrap_along_the_strategy():
    s = load_strategies(DATA / "opt_2v_conflict.json")
    g = car_guide(s.scenario, s.states[1], 1, OptConfig())  # left (pi) -> down-left -> down
    assert np.allclose(g.nominal[:, 2], [math.pi, math.pi, 1.25 * math.pi, 1.5 * math.pi, 1.5 * math.pi,
                                         1.5 * math.pi])
    assert g.goal_psi == pytest.approx(1.5 * math.pi)
    g0 = car_guide(s.scenario, s.states[0], 0, OptConfig())
    assert g0.directions[:4] == [0, 0, 0, 0]


# -- Bezier -------------------------------------------------------------------------------------------------
def test_bezier_hits_the_nominal_poses_and_signs_the_speed():
    s = load_strategies(DATA / "opt_2v_conflict.json")
    g = car_guide(s.scenario, s.states[0], 0, OptConfig())
    Ts = 3.0
    t = np.arange(g.K + 1) * Ts
    z = bezier_guess(g.nominal, g.directions, Ts, t, 2.5, 0.85)
    assert np.allclose(z[:3].T, g.nominal, atol=1e-9)
    tm = (np.arange(g.K) + 0.5) * Ts
    zm = bezier_guess(g.nominal, g.directions, Ts, tm, 2.5, 0.85)
    assert np.all(zm[3, :4] == 0) and np.allclose(zm[:3, :4].T, g.nominal[:4])  # stops hold the pose
    assert np.all(zm[3, 4:6] < 0) and np.all(zm[3, 6:] > 0)  # two reversing steps, then forward
    assert np.all(np.abs(zm[4]) <= 0.85)


def test_bezier_steering_matches_the_heading_rate():
    s = load_strategies(DATA / "opt_1v_backout.json")
    g = car_guide(s.scenario, s.states[0], 0, OptConfig())
    t = np.linspace(3.05, 5.95, 200)  # step 1 -> 2: reversing, turning
    z = bezier_guess(g.nominal, g.directions, 3.0, t, 2.5, 10.0)
    dpsi = np.gradient(z[2], t)
    assert np.allclose(dpsi, z[3] * np.tan(z[4]) / 2.5, atol=2e-2)


# -- collocation --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("d", [1, 2, 3, 5, 7])
def test_radau_data(d):
    rd = radau(d)
    assert rd.tau[0] == 0 and rd.tau[-1] == pytest.approx(1.0)
    assert rd.B.sum() == pytest.approx(1.0)
    k = 2 * d - 2  # Radau quadrature is exact up to degree 2d - 2
    assert rd.B @ rd.tau[1:] ** k == pytest.approx(1 / (k + 1))
    poly = np.polyval(np.arange(1, d + 2), rd.tau)  # C differentiates polynomials of degree d exactly
    dpoly = np.polyval(np.polyder(np.arange(1, d + 2)), rd.tau[1:])
    assert np.allclose(poly @ rd.C, dpoly)


def _arc(t, v=1.0, delta=0.3, wb=2.5):
    om = v / wb * np.tan(delta)
    return np.vstack([np.sin(om * t) / om, (1 - np.cos(om * t)) / om, om * t, v + 0 * t, delta + 0 * t])


def test_residuals_vanish_on_an_exact_arc_and_shrink_with_degree():
    errs = []
    for d in (2, 3, 5):
        N, h = 4, 0.5
        Z = _arc(point_times(N, d, h))
        r = dynamics_residuals(ca.DM(Z), ca.DM(np.zeros((2, N))), h, bicycle(2.5), d)
        assert r.shape == (5, N * d)
        errs.append(float(ca.norm_inf(r)))
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-7


def test_quadrature_and_evaluation():
    d, N, h = 3, 3, 0.7
    t = point_times(N, d, h)
    Z = np.vstack([t ** 2, np.sin(t), t, 0 * t, 0 * t])
    L = ca.Function("L", [ca.SX.sym("z", 5), ca.SX.sym("u", 2)], [ca.SX.sym("z", 5)[0] * 0 + 1])
    assert float(quadrature(ca.DM(Z), ca.DM(np.zeros((2, N))), h, L, d)) == pytest.approx(N * h)
    U = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    zs, us = evaluate(Z, U, h, d, t)
    assert np.allclose(zs, Z)  # the polynomials pass through their points
    tq = np.array([0.1, 0.75, 1.9, 2.1])
    zq, uq = evaluate(Z, U, h, d, tq)
    assert np.allclose(zq[0], tq ** 2)  # t^2 is in the polynomial space
    assert np.allclose(uq[0], [1, 2, 3, 3])
    assert np.allclose(np.asarray(states_at(ca.DM(Z), tq / h, d)), zq)
    assert np.allclose(np.asarray(states_at(ca.DM(Z), column_u(N, d), d)), Z)


def test_new_points_never_reuse_a_key_that_holds_blocks_already():
    # a car's retry adds points with the same tag as its first try: merged with a dict update, a reused key
    # would replace the first try's block (its points lost); the new block gets a key of its own
    from cr_opt.stages.obca import TAG_STRIDE, new_points

    points = {(3, 30): [0.5, 1.0], (4, 1): [2.0]}
    add = new_points(points, {3: [1.0, 1.5], 4: [2.0], 5: [0.25]}, tag=30)
    assert add == {(3, 30 + TAG_STRIDE): [1.5], (5, 30): [0.25]}  # obstacle 4 has its point already
    merged = {**points, **add}
    assert merged[(3, 30)] == [0.5, 1.0] and merged[(3, 30 + TAG_STRIDE)] == [1.5]
    pairs = new_points({(0, 1, 3): [0.5]}, {(0, 1): [0.5, 0.75]}, tag=3)
    assert pairs == {(0, 1, 3 + TAG_STRIDE): [0.75]}
