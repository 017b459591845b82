"""H-representations {p : A p <= b} with unit-norm rows, and exact distances between convex polygons.

Unit-norm rows make (A p - b) a true signed distance to each face, which the OBCA duals rely on.
"""

from __future__ import annotations

import numpy as np

from cr_opt.scenario import VehicleParams


def hrep_from_vertices(vertices) -> tuple[np.ndarray, np.ndarray]:
    """A convex counter-clockwise polygon -> (A, b), one unit-norm outward row per edge."""
    V = np.asarray(vertices, float)
    E = np.roll(V, -1, axis=0) - V
    normals = np.stack([E[:, 1], -E[:, 0]], axis=1)  # outward for a CCW polygon
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return normals, np.einsum("ij,ij->i", normals, V)


def box_hrep(xmin: float, xmax: float, ymin: float, ymax: float) -> tuple[np.ndarray, np.ndarray]:
    A = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    return A, np.array([xmax, ymax, -xmin, -ymin])


def body_hrep(params: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """The body in its own frame about the rear axle: -rear_overhang <= xb <= length - rear_overhang,
    |yb| <= width / 2, as (G, g)."""
    return box_hrep(*params.body_box())


def body_vertices(params: VehicleParams, x, y, psi) -> np.ndarray:
    """Body corners at N poses, (N, 4, 2), counter-clockwise."""
    x, y, psi = (np.atleast_1d(np.asarray(q, float)) for q in (x, y, psi))
    x0, x1, y0, y1 = params.body_box()
    loc = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    c, s = np.cos(psi)[:, None], np.sin(psi)[:, None]
    return np.stack([x[:, None] + c * loc[:, 0] - s * loc[:, 1], y[:, None] + s * loc[:, 0] + c * loc[:, 1]],
                    axis=-1)


def _seg_dist(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Min distance from the vertices of P to the edges of Q: P (N, n, 2), Q (N, m, 2) -> (N,)."""
    a = Q[:, None, :, :]
    ab = np.roll(Q, -1, axis=1)[:, None, :, :] - a
    ap = P[:, :, None, :] - a
    t = np.clip(np.sum(ap * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-300), 0.0, 1.0)
    d = ap - t[..., None] * ab
    return np.sqrt(np.min(np.sum(d * d, -1), axis=(1, 2)))


def _sat_gap(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Largest separating-axis gap over the edge normals of P and Q (negative: penetration depth)."""
    gaps = []
    for R in (P, Q):
        E = np.roll(R, -1, axis=1) - R
        n = np.stack([E[..., 1], -E[..., 0]], -1)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        pp = np.einsum("nkd,njd->nkj", n, P)
        qq = np.einsum("nkd,njd->nkj", n, Q)
        gaps.append(np.maximum(qq.min(-1) - pp.max(-1), pp.min(-1) - qq.max(-1)))
    return np.max(np.concatenate(gaps, axis=1), axis=1)


def polygon_distance(P, Q) -> np.ndarray:
    """Signed distance of convex polygons, batched over a leading axis: the Euclidean distance when they
    are disjoint, minus the penetration depth when they overlap. P (N, n, 2) or (n, 2); Q likewise."""
    P, Q = np.asarray(P, float), np.asarray(Q, float)
    single = P.ndim == 2 and Q.ndim == 2
    P = P[None] if P.ndim == 2 else P
    Q = Q[None] if Q.ndim == 2 else Q
    N = max(len(P), len(Q))
    P, Q = np.broadcast_to(P, (N, *P.shape[1:])), np.broadcast_to(Q, (N, *Q.shape[1:]))
    gap = _sat_gap(P, Q)
    d = np.minimum(_seg_dist(P, Q), _seg_dist(Q, P))
    out = np.where(gap > 0, d, gap)
    return out[0] if single else out
