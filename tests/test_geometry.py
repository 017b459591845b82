import math

import numpy as np
import pytest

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


def test_distance_separated_edge_edge_and_corner():
    a = box(0, 0, 1, 1)
    assert polygon_distance(a, box(3, 0, 4, 1)) == pytest.approx(2.0)
    assert polygon_distance(a, box(2, 2, 3, 3)) == pytest.approx(math.sqrt(2))
    # rotated square whose corner points at a's edge
    d = box(-0.5, -0.5, 0.5, 0.5)
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    rot = d @ np.array([[c, s], [-s, c]]) + [2.0, 0.5]
    assert polygon_distance(a, rot) == pytest.approx(1.0 - math.sqrt(0.5))


def test_distance_touching_and_penetrating_is_signed():
    a = box(0, 0, 2, 2)
    assert polygon_distance(a, box(2, 0, 3, 1)) == pytest.approx(0.0, abs=1e-12)
    assert polygon_distance(a, box(1.7, 0.5, 3, 1)) == pytest.approx(-0.3)
    assert polygon_distance(a, box(0.5, 0.5, 1.0, 1.0)) == pytest.approx(-1.0)  # contained: min exit depth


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
