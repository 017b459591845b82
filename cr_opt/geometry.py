"""Exact planar geometry for verification and plots: car bodies at a pose, convex polygon distances.

Everything here is plain numpy and independent of the NLP. Polygons are ``(n, 2)`` arrays of vertices in
counter-clockwise order. The distance functions are *signed*: the Euclidean distance between two disjoint
convex polygons, and minus the penetration depth (the shortest translation that separates them) when they
overlap. Both are exact: the distance of two disjoint convex polygons is attained between a vertex of one
and an edge of the other, and the penetration depth of two convex polygons in the plane is attained along
an edge normal of one of them (separating axis theorem).

The batched forms take a leading time axis, so one call measures a car against an obstacle (or another
car) at every sample.
"""

from __future__ import annotations

import numpy as np

from cr_opt.scenario import VehicleParams


def body_corners(params: VehicleParams) -> np.ndarray:
    """The body rectangle in the rear-axle frame, ``(4, 2)``, counter-clockwise from rear right."""
    x0, x1, y0, y1 = params.body_box()
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


def body_polygon(params: VehicleParams, x: float, y: float, psi: float) -> np.ndarray:
    """The car body ``(4, 2)`` with its rear axle at ``(x, y)`` and heading ``psi``."""
    return body_polygons(params, np.atleast_1d(x), np.atleast_1d(y), np.atleast_1d(psi))[0]


def body_polygons(params: VehicleParams, x: np.ndarray, y: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """Car bodies at N poses: ``(N, 4, 2)``, each counter-clockwise."""
    x, y, psi = (np.asarray(q, float).reshape(-1) for q in (x, y, psi))
    c, s = np.cos(psi), np.sin(psi)
    local = body_corners(params)  # (4, 2)
    px = x[:, None] + c[:, None] * local[None, :, 0] - s[:, None] * local[None, :, 1]
    py = y[:, None] + s[:, None] * local[None, :, 0] + c[:, None] * local[None, :, 1]
    return np.stack([px, py], axis=-1)


def front_axle(params: VehicleParams, x, y, psi):
    """The front-axle point(s): the rear axle moved by the wheelbase along the heading."""
    return (np.asarray(x) + params.wheelbase * np.cos(psi), np.asarray(y) + params.wheelbase * np.sin(psi))


def body_radius(params: VehicleParams) -> float:
    """The largest distance from the rear axle to a body point (bounds how far the body sweeps per turn)."""
    return float(np.max(np.hypot(*body_corners(params).T)))


def _as_batch(P: np.ndarray) -> np.ndarray:
    P = np.asarray(P, float)
    return P[None] if P.ndim == 2 else P


def _point_segment_dist(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Min distance from each point to the boundary of each polygon: pts (N, n, 2), poly (N, m, 2) -> (N,)."""
    a = poly  # segment starts (N, m, 2)
    b = np.roll(poly, -1, axis=1)  # segment ends
    ab = b - a  # (N, m, 2)
    ap = pts[:, :, None, :] - a[:, None, :, :]  # (N, n, m, 2)
    denom = np.maximum(np.sum(ab * ab, axis=-1), 1e-300)[:, None, :]  # (N, 1, m)
    t = np.clip(np.sum(ap * ab[:, None], axis=-1) / denom, 0.0, 1.0)  # (N, n, m)
    closest = a[:, None] + t[..., None] * ab[:, None]
    d = np.linalg.norm(pts[:, :, None, :] - closest, axis=-1)
    return d.min(axis=(1, 2))


def _sat_overlap(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Smallest projection overlap over the edge normals of P and Q: (N,). Negative means separated."""
    best = np.full(P.shape[0], np.inf)
    for A in (P, Q):
        e = np.roll(A, -1, axis=1) - A  # (N, k, 2)
        nrm = np.stack([e[..., 1], -e[..., 0]], axis=-1)  # outward normal for CCW polygons
        nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-300)
        pp = np.einsum("nkd,njd->nkj", nrm, P)  # projections of P's vertices on each normal
        qq = np.einsum("nkd,njd->nkj", nrm, Q)
        overlap = np.minimum(pp.max(-1) - qq.min(-1), qq.max(-1) - pp.min(-1))  # (N, k)
        best = np.minimum(best, overlap.min(axis=1))
    return best


def polygon_distances(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Signed distances between convex polygons, batched.

    ``P`` is ``(N, n, 2)`` or ``(n, 2)``, ``Q`` is ``(N, m, 2)`` or ``(m, 2)`` (broadcast over N). Returns
    ``(N,)``: the Euclidean distance where they are disjoint, minus the penetration depth where they overlap.
    """
    P, Q = _as_batch(P), _as_batch(Q)
    N = max(P.shape[0], Q.shape[0])
    P = np.broadcast_to(P, (N,) + P.shape[1:])
    Q = np.broadcast_to(Q, (N,) + Q.shape[1:])
    overlap = _sat_overlap(P, Q)
    dist = np.minimum(_point_segment_dist(P, Q), _point_segment_dist(Q, P))
    return np.where(overlap > 0, -overlap, dist)


def polygon_distance(P: np.ndarray, Q: np.ndarray) -> float:
    """Signed distance between two convex polygons (see :func:`polygon_distances`)."""
    return float(polygon_distances(P, Q)[0])


def closest_points(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A pair of closest boundary points (p on P, q on Q) of two disjoint convex polygons (for plots)."""
    P, Q = np.asarray(P, float), np.asarray(Q, float)
    best = (np.inf, P[0], Q[0])
    for A, B, swap in ((P, Q, False), (Q, P, True)):
        for p in A:
            for j in range(len(B)):
                a, b = B[j], B[(j + 1) % len(B)]
                ab = b - a
                t = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-300), 0.0, 1.0)
                c = a + t * ab
                d = float(np.linalg.norm(p - c))
                if d < best[0]:
                    best = (d, c, p) if swap else (d, p, c)
    return best[1], best[2]
