"""Exact planar geometry, written once: car bodies at a pose and signed convex polygon distances.

The verifier, the plots, the OBCA stages (through the names :mod:`cr_opt.polytopes` re-exports) and the
grid planner's body tables all use these functions. Everything here is plain numpy and independent of the
NLP. Polygons are ``(n, 2)`` arrays of vertices in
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


def _batch(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    P, Q = np.asarray(P, float), np.asarray(Q, float)
    P = P[None] if P.ndim == 2 else P
    Q = Q[None] if Q.ndim == 2 else Q
    N = max(len(P), len(Q))
    return np.broadcast_to(P, (N, *P.shape[1:])), np.broadcast_to(Q, (N, *Q.shape[1:]))


def _vertex_edge_dist(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Min distance from the vertices of P to the edges of Q: P (N, n, 2), Q (N, m, 2) -> (N,)."""
    a = Q[:, None, :, :]  # edge starts (N, 1, m, 2)
    ab = np.roll(Q, -1, axis=1)[:, None, :, :] - a
    ap = P[:, :, None, :] - a  # (N, n, m, 2)
    t = np.clip(np.sum(ap * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-300), 0.0, 1.0)
    d = ap - t[..., None] * ab
    return np.sqrt(np.min(np.sum(d * d, -1), axis=(1, 2)))  # one square root per pair


def _sat_gap(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Largest separating-axis gap over the edge normals of P and Q: (N,). Positive: separated along that
    axis; otherwise minus the penetration depth (the smallest overlap of the projections)."""
    best = np.full(P.shape[0], -np.inf)
    for R in (P, Q):
        e = np.roll(R, -1, axis=1) - R  # (N, k, 2)
        n = np.stack([e[..., 1], -e[..., 0]], -1)  # outward normals of a CCW polygon
        n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)
        pp = np.einsum("nkd,njd->nkj", n, P)  # projections of P's vertices on each normal
        qq = np.einsum("nkd,njd->nkj", n, Q)
        gap = np.maximum(qq.min(-1) - pp.max(-1), pp.min(-1) - qq.max(-1))  # (N, k)
        best = np.maximum(best, gap.max(axis=1))
    return best


def polygon_distances(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Signed distances between convex CCW polygons, batched: THE implementation (cr_opt.polytopes and the
    grid planner's body tables use it too).

    ``P`` is ``(N, n, 2)`` or ``(n, 2)``, ``Q`` is ``(N, m, 2)`` or ``(m, 2)`` (broadcast over N). Returns
    ``(N,)``: the Euclidean distance where they are disjoint, minus the penetration depth where they overlap.
    """
    P, Q = _batch(P, Q)
    gap = _sat_gap(P, Q)
    dist = np.minimum(_vertex_edge_dist(P, Q), _vertex_edge_dist(Q, P))
    return np.where(gap > 0, dist, gap)


def polygon_distances_within(P: np.ndarray, Q: np.ndarray, within: float) -> np.ndarray:
    """:func:`polygon_distances` where the pair may be closer than ``within``; elsewhere the distance of
    their enclosing circles (centred on the vertex means), a lower bound that is itself at least ``within``.
    For scans of many bodies against an obstacle that only the close ones matter to."""
    P, Q = _batch(P, Q)
    cp, cq = P.mean(axis=1), Q.mean(axis=1)
    rp = np.sqrt(np.max(np.sum((P - cp[:, None]) ** 2, -1), axis=1))
    rq = np.sqrt(np.max(np.sum((Q - cq[:, None]) ** 2, -1), axis=1))
    out = np.linalg.norm(cp - cq, axis=-1) - rp - rq
    near = out < within
    if near.any():
        out[near] = polygon_distances(P[near], Q[near])
    return out


def polygon_distance(P: np.ndarray, Q: np.ndarray):
    """Signed distance of convex polygons: a scalar for one pair (both ``(n, 2)``), else ``(N,)`` as
    :func:`polygon_distances`."""
    out = polygon_distances(P, Q)
    return out[0] if np.ndim(P) == 2 and np.ndim(Q) == 2 else out


def _closest_vectors(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Per pair, the vector from the closest point of an edge of Q to the closest vertex of P: (N, 2)."""
    a = Q[:, None, :, :]
    ab = np.roll(Q, -1, axis=1)[:, None, :, :] - a
    ap = P[:, :, None, :] - a  # (N, n, m, 2)
    t = np.clip(np.sum(ap * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-300), 0.0, 1.0)
    d = (ap - t[..., None] * ab).reshape(len(P), -1, 2)
    return d[np.arange(len(P)), np.argmin(np.sum(d * d, -1), axis=1)]


def separating_normals(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Unit directions n, from Q towards P, that maximise the gap min n.p - max n.q over the vertices,
    batched like :func:`polygon_distances`: ``(N, 2)``. For disjoint polygons that gap is their distance
    (n joins the closest points); for overlapping ones it is minus the penetration depth (n is the best
    edge normal of either polygon, by the separating axis theorem)."""
    P, Q = _batch(P, Q)
    cand = []
    for R in (P, Q):
        e = np.roll(R, -1, axis=1) - R
        n = np.stack([e[..., 1], -e[..., 0]], -1)
        n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)
        cand += [n, -n]
    v1, v2 = _closest_vectors(P, Q), -_closest_vectors(Q, P)
    close = np.where((np.sum(v1 * v1, -1) <= np.sum(v2 * v2, -1))[:, None], v1, v2)
    nrm = np.linalg.norm(close, axis=-1, keepdims=True)
    cand.append((close / np.maximum(nrm, 1e-300))[:, None, :])
    C = np.concatenate(cand, axis=1)  # (N, k, 2) candidate directions
    gap = np.einsum("nkd,njd->nkj", C, P).min(-1) - np.einsum("nkd,njd->nkj", C, Q).max(-1)
    gap = np.where((nrm[:, 0] > 1e-12)[:, None] | (np.arange(C.shape[1]) < C.shape[1] - 1)[None], gap, -np.inf)
    return C[np.arange(len(C)), np.argmax(gap, axis=1)]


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
