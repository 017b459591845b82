"""interval_split: intervals whose clear ends no shared direction clears become single points."""

from dataclasses import replace

import numpy as np
import pytest
from opt_helpers import DATA, exact_distance

from cr_opt.collocation import column_u
from cr_opt.config import OptConfig
from cr_opt.polytopes import body_vertices, hrep_from_vertices
from cr_opt.stages import build_static_dual_ws
from cr_opt.stages.obca import SOLO, block_gap, intervals, static_duals_from, ukey
from cr_opt.stages.splits import changed_blocks, split_points, unclear_intervals
from cr_opt.strategies import load_strategies

CFG = OptConfig(degree=3, elements_per_step=2)
BOUND = CFG.d_min + CFG.clearance_margin
SQUARE = ((-4.0, -4.0), (0.0, -4.0), (0.0, 0.0), (-4.0, 0.0))  # CCW, its corner at the origin


def _placed(vehicle, psi: float, min_x=None, max_x=None, min_y=None, max_y=None) -> np.ndarray:
    """A pose (x, y, psi) whose body's bounding box has the given sides."""
    P = body_vertices(vehicle, np.array([0.0]), np.array([0.0]), np.array([psi]))[0]
    x = min_x - P[:, 0].min() if min_x is not None else max_x - P[:, 0].max()
    y = min_y - P[:, 1].min() if min_y is not None else max_y - P[:, 1].max()
    return np.array([x, y, psi])


@pytest.fixture(scope="module")
def corner():
    """A car body beside the square's right face, and past its corner above the top face: 0.1 m clear at
    both poses, but a line between the bodies cuts the square, so no one direction clears them both. Two
    more poses slide down the right face, which one direction clears."""
    s = load_strategies(DATA / "opt_1v_backout.json").scenario
    sc = replace(s, obstacles=(SQUARE,))
    poses = [_placed(sc.vehicle, np.pi / 2, min_x=0.1, max_y=-0.3),  # beside the right face, heading north
             _placed(sc.vehicle, 0.0, min_y=0.1, max_x=-0.3),  # above the top face, heading east
             _placed(sc.vehicle, np.pi / 2, min_x=0.1, max_y=-0.6),
             _placed(sc.vehicle, np.pi / 2, min_x=0.1, max_y=-1.0)]
    us = column_u(3, CFG.degree)  # 0, then 3 per element: columns 1-2 and 7-8 are 0.49 apart, 1.51 between
    Z = np.zeros((5, len(us)))
    cols = [1, 2, 7, 8]
    for c, p in zip(cols, poses, strict=True):
        Z[:3, c] = p
    for c in range(len(us)):  # the other columns: a copy of the nearest placed pose
        if c not in cols:
            Z[:3, c] = Z[:3, min(cols, key=lambda q: abs(q - c))]
    pts = {(0, 0): [ukey(us[c]) for c in cols]}
    P = body_vertices(sc.vehicle, Z[0], Z[1], Z[2])
    clear = [exact_distance(P[c], np.asarray(SQUARE)) for c in cols]
    return sc, Z, pts, clear


def test_the_corner_interval_is_split_and_the_face_interval_kept(corner):
    sc, Z, pts, clear = corner
    assert min(clear) == pytest.approx(0.1, abs=1e-6)  # every pose is clear
    us = pts[(0, 0)]
    a, b, single = intervals(us)
    assert (a, b) == ([0, 2], [1, 3]) and not single  # (corner ends) and (face ends) are intervals
    moved = unclear_intervals(sc, Z, pts, CFG.degree, BOUND, CFG.interval_gap)
    assert moved == {(0, 0): [us[0], us[1]]}
    split = split_points(pts, moved)
    assert split == {(0, 0): [us[2], us[3]], (0, 0, SOLO): [us[0], us[1]]}
    assert changed_blocks(pts, split) == split
    assert intervals(split[(0, 0, SOLO)], block_gap((0, 0, SOLO), CFG.interval_gap)) == ([], [], [0, 1])
    # nothing more to split; a second split grows the solo block instead of making another
    assert unclear_intervals(sc, Z, split, CFG.degree, BOUND, CFG.interval_gap) == {}
    again = split_points(split, {(0, 0): [us[2], us[3]]})
    assert again == {(0, 0, SOLO): list(us)}


def test_an_interval_with_an_end_inside_the_obstacle_stays(corner):
    """A start through the wall (the guided path): the shared direction is what keeps the clearance between
    the points once the solver pushes the body out, so the interval stays."""
    sc, Z, pts, _ = corner
    Z = Z.copy()
    Z[:3, 1] = _placed(sc.vehicle, np.pi / 2, min_x=-0.2, max_y=-0.3)  # 0.2 m into the right face
    assert unclear_intervals(sc, Z, pts, CFG.degree, BOUND, CFG.interval_gap) == {}


def test_after_the_split_the_dual_fit_reads_the_clear_start_as_clear(corner):
    """The H-OBCA fit (the duals' best distance bound) at the corner poses: far below d_min with the
    shared direction, so the start is infeasible; the exact 0.1 m once each pose has its own."""
    sc, Z, pts, _ = corner
    split = split_points(pts, unclear_intervals(sc, Z, pts, CFG.degree, BOUND, CFG.interval_gap))

    def bounds(points):
        ws = build_static_dual_ws(sc, Z, points, CFG).solve()
        assert ws.success
        return ws, static_duals_from(ws, "", points)

    _, duals = bounds(pts)
    A, bvec = hrep_from_vertices(np.asarray(SQUARE))
    x0, x1, y0, y1 = sc.vehicle.body_box()
    gv = np.array([x1, y1, -x0, -y0])
    us = column_u(3, CFG.degree)
    cols = {ukey(u): c for c, u in enumerate(us)}

    def bound_at(vals, lam_key, mu_key, q, u):
        c = cols[ukey(u)]
        return float((A @ Z[:2, c] - bvec) @ vals[lam_key][:, q] - gv @ vals[mu_key][:, q])

    v = duals.vals[(0, 0)]
    corner_us = pts[(0, 0)][:2]
    shared = min(bound_at(v, "lamI", "muA", 0, corner_us[0]), bound_at(v, "lamI", "muB", 0, corner_us[1]))
    assert shared < BOUND - 0.5, shared
    _, duals2 = bounds(split)
    s = duals2.vals[(0, 0, SOLO)]
    assert set(s) == {"lamS", "muS"}
    for q, u in enumerate(corner_us):
        assert bound_at(s, "lamS", "muS", q, u) == pytest.approx(0.1, abs=1e-3)


def test_the_solve_splits_a_cars_blocks_and_fits_their_duals_again(corner):
    """The glue in ``cr_opt.solve``: with ``interval_split`` the car's point set is split in place, and the
    duals keep the blocks that did not change and get a new fit for those that did."""
    from types import SimpleNamespace

    from cr_opt.solve import _refit, _split_unclear

    sc, Z, pts, _ = corner
    said = []
    run = SimpleNamespace(scenario=sc, config=replace(CFG, interval_split=True), say=said.append,
                          check=lambda stage: None, record=lambda *a, **k: None)
    other = {(1, 0): [0.0]}  # a block of another obstacle, untouched
    sc2 = replace(sc, obstacles=(SQUARE, ((5.0, 5.0), (6.0, 5.0), (6.0, 6.0), (5.0, 6.0))))
    run.scenario = sc2
    static_pts = {0: {**pts, **other}}
    ws = build_static_dual_ws(sc2, Z, static_pts[0], CFG).solve()
    duals = static_duals_from(ws, "", static_pts[0])
    changed = _split_unclear(run, 0, Z, static_pts)
    assert set(changed) == {(0, 0), (0, 0, SOLO)} and said and "2 interval ends" in said[0]
    assert set(static_pts[0]) == {(0, 0), (0, 0, SOLO), (1, 0)}
    new = _refit(run, duals, changed, Z, 0, static_pts[0])
    assert set(new.points) == set(static_pts[0])
    assert new.vals[(1, 0)] is duals.vals[(1, 0)]  # kept as it was
    assert set(new.vals[(0, 0, SOLO)]) == {"lamS", "muS"} and set(new.vals[(0, 0)]) == {"lamI", "muA", "muB"}
    # off: nothing changes
    run.config = CFG
    assert _split_unclear(run, 0, Z, {0: {**pts}}) == {}
