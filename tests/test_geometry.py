"""cr_opt.geometry, the one implementation of car bodies and signed polygon distances, against brute force."""

import math

import numpy as np
import pytest
from opt_helpers import brute_distance, exact_distance
from scipy.spatial import ConvexHull

from cr_opt import geometry, polytopes
from cr_opt.geometry import (
    body_polygon,
    body_polygons,
    closest_points,
    front_axle,
    polygon_distance,
    polygon_distances,
)
from cr_opt.scenario import VehicleParams


def box(x0, y0, x1, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


def random_convex(rng, n_max=7, scale=3.0):
    """A random convex CCW polygon: the hull of random points (3 to n_max vertices)."""
    while True:
        pts = rng.normal(size=(int(rng.integers(3, n_max + 1)) + 3, 2)) * scale * rng.uniform(0.2, 1.0)
        hull = ConvexHull(pts)
        V = pts[hull.vertices]  # scipy lists 2-D hull vertices counter-clockwise
        if len(V) >= 3 and hull.volume > 0.05:
            return V + rng.uniform(-4, 4, 2)


def minkowski_signed_distance(P, Q):
    """Brute force, independent of cr_opt: the signed distance of P and Q is the distance from the origin
    to the boundary of the Minkowski difference P - Q (the hull of every vertex difference), negative when
    the origin lies inside it (then it is the penetration depth, the shortest separating translation)."""
    D = (P[:, None, :] - Q[None, :, :]).reshape(-1, 2)
    hull = ConvexHull(D)
    V = D[hull.vertices]
    best = math.inf
    for k in range(len(V)):
        a, b = V[k], V[(k + 1) % len(V)]
        t = np.clip(np.dot(-a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
        best = min(best, float(np.linalg.norm(a + t * (b - a))))
    inside = np.all(hull.equations[:, :2] @ np.zeros(2) + hull.equations[:, 2] < 0)
    return -best if inside else best


def test_body_polygon_axis_aligned_and_rotated():
    p = VehicleParams()
    b = body_polygon(p, 10.0, 5.0, 0.0)
    np.testing.assert_allclose(b, box(9.4, 4.1, 13.3, 5.9))
    b90 = body_polygon(p, 0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(b90.min(0), [-0.9, -0.6], atol=1e-12)
    np.testing.assert_allclose(b90.max(0), [0.9, 3.3], atol=1e-12)
    # counter-clockwise: positive signed area
    x, y = b90.T
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) == pytest.approx(3.9 * 1.8)
    fx, fy = front_axle(p, 1.0, 2.0, math.pi / 2)
    assert (fx, fy) == pytest.approx((1.0, 4.5))


def test_bodies_against_a_rotation_written_out():
    p = VehicleParams(length=4.4, width=2.0, wheelbase=2.8, rear_overhang=0.7)
    rng = np.random.default_rng(1)
    x, y, psi = rng.uniform(-5, 5, 9), rng.uniform(-5, 5, 9), rng.uniform(-4, 4, 9)
    B = body_polygons(p, x, y, psi)
    assert B.shape == (9, 4, 2)
    local = [(-0.7, -1.0), (3.7, -1.0), (3.7, 1.0), (-0.7, 1.0)]
    for k in range(9):
        for j, (bx, by) in enumerate(local):
            want = (x[k] + bx * math.cos(psi[k]) - by * math.sin(psi[k]),
                    y[k] + bx * math.sin(psi[k]) + by * math.cos(psi[k]))
            assert tuple(B[k, j]) == pytest.approx(want, abs=1e-12)
    assert body_polygons(p, 1.0, 2.0, 0.3).shape == (1, 4, 2)  # scalars give a batch of one


def test_distance_separated_edge_edge_and_corner():
    a = box(0, 0, 1, 1)
    assert polygon_distance(a, box(3, 0, 4, 1)) == pytest.approx(2.0)
    assert polygon_distance(a, box(2, 2, 3, 3)) == pytest.approx(math.sqrt(2))
    d = box(-0.5, -0.5, 0.5, 0.5)
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    rot = d @ np.array([[c, s], [-s, c]]) + [2.0, 0.5]
    assert polygon_distance(a, rot) == pytest.approx(1.0 - math.sqrt(0.5))


def test_distance_touching_and_penetrating_is_signed():
    a = box(0, 0, 2, 2)
    assert polygon_distance(a, box(2, 0, 3, 1)) == pytest.approx(0.0, abs=1e-12)
    assert polygon_distance(a, box(1.7, 0.5, 3, 1)) == pytest.approx(-0.3)
    assert polygon_distance(a, box(0.5, 0.5, 1.0, 1.0)) == pytest.approx(-1.0)  # contained: min exit depth


def test_random_polygons_against_brute_force():
    """Disjoint, touching and overlapping pairs of random convex polygons and car bodies, batched."""
    rng = np.random.default_rng(0)
    P = [random_convex(rng) for _ in range(60)]
    Q = [random_convex(rng) for _ in range(60)]
    p = VehicleParams()
    for _ in range(30):  # car bodies, often overlapping
        P.append(body_polygon(p, *rng.uniform(0, 4, 2), rng.uniform(-3, 3)))
        Q.append(body_polygon(p, *rng.uniform(0, 4, 2), rng.uniform(-3, 3)))
    want = np.array([minkowski_signed_distance(a, b) for a, b in zip(P, Q)])
    assert (want < 0).sum() > 20 and (want > 0).sum() > 20  # both kinds are exercised
    for k, (a, b) in enumerate(zip(P, Q)):
        got = polygon_distance(a, b)
        assert np.ndim(got) == 0 and got == pytest.approx(want[k], abs=1e-9), k
        if want[k] > 0:  # the helpers of the cr_opt tests agree where the polygons are disjoint
            assert exact_distance(a, b) == pytest.approx(want[k], abs=1e-9)
            assert brute_distance(a, b, n=60) >= got - 1e-9
    # batched over same-sized polygons: (N, n, 2) -> (N,), and one polygon broadcast against many
    bodies_P, bodies_Q = np.array(P[60:]), np.array(Q[60:])
    batch = polygon_distances(bodies_P, bodies_Q)
    assert batch.shape == (30,)
    np.testing.assert_allclose(batch, want[60:], atol=1e-9)
    np.testing.assert_allclose(polygon_distance(bodies_P, bodies_Q), want[60:], atol=1e-9)
    O = box(1, 1, 3, 2)
    np.testing.assert_allclose(polygon_distances(bodies_P, O),
                               [minkowski_signed_distance(b, O) for b in bodies_P], atol=1e-9)
    assert polygon_distances(O, bodies_Q).shape == (30,)


def test_batched_matches_single_and_closest_points():
    p = VehicleParams()
    xs = np.linspace(0, 10, 7)
    bodies = body_polygons(p, xs, np.zeros(7), np.linspace(0, 1, 7))
    obst = box(4, 3, 6, 5)
    batch = polygon_distances(bodies, obst)
    single = [polygon_distance(b, obst) for b in bodies]
    np.testing.assert_allclose(batch, single)
    P, Q = box(0, 0, 1, 1), box(3, 0.5, 4, 2)
    p1, q1 = closest_points(P, Q)
    assert np.linalg.norm(p1 - q1) == pytest.approx(polygon_distance(P, Q))


def test_polytopes_reexports_the_same_functions():
    """One implementation: the OBCA stages' names are the geometry functions themselves."""
    assert polytopes.body_vertices is geometry.body_polygons
    assert polytopes.polygon_distance is geometry.polygon_distance
    p = VehicleParams()
    V = polytopes.body_vertices(p, [0.0, 1.0], [0.0, 2.0], [0.0, 0.5])
    assert V.shape == (2, 4, 2)
    assert polytopes.polygon_distance(V, V[::-1]).shape == (2,)
    assert np.ndim(polytopes.polygon_distance(V[0], box(10, 10, 11, 11))) == 0
    G, g = polytopes.body_hrep(p)  # the H-representation is of the same body box
    assert np.all(G @ np.array([3.3, 0.9]) <= g + 1e-12) and np.all(G @ np.array([-0.6, -0.9]) <= g + 1e-12)


def test_distances_within_are_exact_where_close_and_a_lower_bound_at_least_within_elsewhere():
    from cr_opt.geometry import polygon_distances_within

    rng = np.random.default_rng(1)

    def rect(cx, cy, w, h, a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]]) @ np.array(
            [[c, s], [-s, c]]) + [cx, cy]

    P = np.stack([rect(*rng.uniform(0, 20, 2), 3.9, 1.8, rng.uniform(0, 6.3)) for _ in range(3000)])
    Q = rect(10, 10, 5, 2.5, 0.3)[None]
    exact = polygon_distances(P, Q)
    got = polygon_distances_within(P, Q, 1.0)
    close = exact < 1.0
    assert close.sum() > 100 and (~close).sum() > 100 and (exact < 0).sum() > 10  # overlaps, near and far
    np.testing.assert_array_equal(got[close], exact[close])
    far = got != exact
    assert np.all(got[far] >= 1.0) and np.all(got <= exact + 1e-12)
