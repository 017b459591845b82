"""The single-car OBCA stage's trust region (obca_reach): the body may not reach an obstacle it has no blocks for."""

import numpy as np
import pytest

from cr_opt.config import OptConfig
from cr_opt.geometry import body_polygons, polygon_distance
from cr_opt.scenario import scenario_from_dict
from cr_opt.stages.nlp import NLP
from cr_opt.stages.obca import column_u, static_distances
from cr_opt.stages.reach import REACH_MIN, add_reach, reach_active, reach_radii

MAP = ["##########", "#........#", "#........#", "##########"]  # one aisle, two cells high, walled all round


def _scenario():
    return scenario_from_dict({"name": "aisle", "cell_size": 2.5, "map": MAP, "vehicles": [
        {"id": 0, "start": {"front": [3, 1], "back": [2, 1]}, "goal": {"front": [6, 1], "back": [5, 1]},
         "on_arrival": "stay"}]})


def _path(n_elements: int, degree: int, x0: float, x1: float, y: float) -> np.ndarray:
    u = column_u(n_elements, degree)
    Z = np.zeros((5, len(u)))
    Z[0] = x0 + (x1 - x0) * u / n_elements
    Z[1] = y
    return Z


def test_the_radius_is_the_distance_to_the_nearest_obstacle_without_a_block_there():
    sc = _scenario()
    Z = _path(2, 3, 6.0, 9.0, 5.0)  # along the aisle's centre line
    D = static_distances(sc, Z, column_u(2, 3), 3)  # (obstacles, columns)
    r = reach_radii(sc, Z, {}, 3, 0.06)
    np.testing.assert_allclose(r, np.maximum(D.min(axis=0) - 0.06, REACH_MIN))
    # the nearest obstacle modelled at every column: the next nearest one sets the radius
    near = int(np.argmin(D.min(axis=1)))
    r2 = reach_radii(sc, Z, {(near, 0): list(column_u(2, 3))}, 3, 0.06)
    others = np.delete(D, near, axis=0).min(axis=0)
    np.testing.assert_allclose(r2, np.where(others - 0.06 > 5.0, np.inf, np.maximum(others - 0.06, REACH_MIN)))
    assert np.all(r2 >= r)
    # every obstacle modelled everywhere: no bound at all
    every = {(m, 0): list(column_u(2, 3)) for m in range(len(sc.obstacles))}
    assert np.all(np.isinf(reach_radii(sc, Z, every, 3, 0.06)))


@pytest.mark.parametrize("pull", [0.3, 3.0])
def test_the_bound_holds_every_body_point_within_the_radius_and_says_when_it_binds(pull):
    # a pose pulled sideways and turned as far as the bound lets it: every body corner moves at most the
    # radius, and the solution says it ended on the bound only when the pull goes past it
    sc = _scenario()
    vp = sc.vehicle
    Z0 = np.array([[5.0], [5.0], [0.0], [0.0], [0.0]])
    radii = np.array([0.8])
    nlp = NLP("reach_test")
    Z = nlp.var("Z", 5, 1, init=Z0)
    nlp.minimize((Z[1] - 5.0 - pull) ** 2 + (Z[2] - pull / 10) ** 2)
    info = add_reach(nlp, Z, Z0, radii, vp, "reach")
    prob = nlp.build(OptConfig())
    prob.meta = {"reach": info}
    sol = prob.solve()
    assert sol.success, sol.status
    z = sol.values["Z"]
    moved = np.linalg.norm(body_polygons(vp, z[0], z[1], z[2])[0] - body_polygons(vp, *Z0[:3, 0])[0], axis=1)
    assert moved.max() <= radii[0] + 1e-3
    assert reach_active(sol, "Z", vp) is (pull > 1)


def test_a_solve_with_the_trust_region_keeps_clear_of_every_obstacle():
    # end to end, on a small lot: solved and verified, every OBCA solution clear of the walls
    from test_opt_steps import REVERSE_STRAIGHT, _strategies

    from cr_opt.solve import solve

    s = _strategies(REVERSE_STRAIGHT)
    r = solve(s, OptConfig(degree=3, elements_per_step=3, obca_reach=True))
    assert r.status == "solved" and r.verification["passed"], (r.status, r.verification)
    assert any(rec.name == "obca" and rec.success for rec in r.stages)
    tr = r.progressive["obca"][0]
    P = body_polygons(s.scenario.vehicle, tr.x, tr.y, tr.psi)
    clear = min(float(polygon_distance(P, np.asarray(o, float)[None]).min()) for o in s.scenario.obstacles)
    assert clear >= OptConfig().d_min - 0.01
