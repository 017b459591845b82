"""Static collision avoidance as separating half-planes (``static_form: halfplane | halfplane_fixed``, joint
stage).

At a block point the warm start gives a unit direction n = (cos theta, sin theta), from the obstacle towards
the car body, that maximises the gap between them (:func:`cr_opt.geometry.separating_normals`). The block
keeps the body corners beyond the obstacle's supporting line along n:

    n . (t + R(psi) c_k) >= n . w_v + d_min     for the body corners c_k and the supporting vertices w_v,

smooth inequalities in (x, y, psi, theta). With ``halfplane`` theta is a variable, bounded to the normal cone
of the obstacle's supporting feature (a vertex, or a face and its two ends), inside which those vertices
stay the support, so the block is exact there: one variable per point where an OBCA block has 6-8 duals
(they were 73 % of the joint problem's variables). With ``halfplane_fixed`` theta stays at its warm-start
value: no variable at all, but a restriction (the body cannot turn the separating direction), which cost
parking_4v's trajectories 9 % of their time. Every exact-check round takes new directions from the last
solution.

As in the OBCA blocks (``cr_opt.stages.obca.intervals``), the two ends of an interval share one direction,
which keeps the clearance between the points (along a fixed direction the clearance has no sharp minimum
between them); its start is the direction that clears both end bodies best at the warm start.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from cr_opt.collocation import states_at
from cr_opt.geometry import body_corners, separating_normals
from cr_opt.geometry import body_polygons as body_vertices
from cr_opt.scenario import Scenario
from cr_opt.stages.nlp import INF, NLP
from cr_opt.stages.obca import MAX_GAP, Points, block_gap, block_name, intervals

SWEEP = 9  # directions tried between the two ends' own ones, for an interval's shared direction
SUPPORT_TOL = 1e-6  # m: obstacle vertices this close to the farthest along a direction support it too


@dataclass
class Rows:
    """The half-plane rows of one block: one direction each, at one or two points (an interval's ends)."""

    theta: np.ndarray  # (r,) start angle of each row's direction
    lo: np.ndarray  # (r,) its bounds (lo == hi: fixed)
    hi: np.ndarray
    term_row: np.ndarray  # (t,) per term: its row, the point, the supporting obstacle vertex
    term_point: np.ndarray
    term_vertex: np.ndarray  # (t, 2)
    term_corners: np.ndarray  # (t, 4) bool: the body corners the term keeps


Halfplanes = dict  # block key -> Rows


def gaps_along(P: np.ndarray, n: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Gap of bodies P (r, 4, 2) to the obstacle W (v, 2) along directions n (r, k, 2): (r, k)."""
    return np.einsum("rkd,rjd->rkj", n, P).min(-1) - np.einsum("rkd,jd->rkj", n, W).max(-1)


def shared_direction(Pa: np.ndarray, Pb: np.ndarray, na: np.ndarray, nb: np.ndarray, W: np.ndarray) -> np.ndarray:
    """For each interval, the direction between the two ends' own that clears both end bodies best: (r, 2)."""
    aa, ab = np.arctan2(na[:, 1], na[:, 0]), np.arctan2(nb[:, 1], nb[:, 0])
    diff = (ab - aa + np.pi) % (2 * np.pi) - np.pi
    ang = aa[:, None] + diff[:, None] * np.linspace(0.0, 1.0, SWEEP)[None]
    C = np.stack([np.cos(ang), np.sin(ang)], -1)  # (r, SWEEP, 2)
    g = np.minimum(gaps_along(Pa, C, W), gaps_along(Pb, C, W))
    return C[np.arange(len(C)), np.argmax(g, axis=1)]


def support_cone(W: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, float, float]:
    """For direction n against the CCW polygon W: (supporting vertex indices, lo, hi), the angles between
    which exactly those vertices bound the polygon along the direction (the normal cone of the feature),
    unwrapped around n's angle. A degenerate support (collinear vertices) gets the direction alone."""
    m = len(W)
    proj = W @ n
    sup = np.nonzero(proj >= proj.max() - SUPPORT_TOL)[0]
    e = np.roll(W, -1, axis=0) - W
    nu = np.arctan2(-e[:, 0], e[:, 1])  # outward normal angle of edge k (from W[k] to W[k + 1])
    a = float(np.arctan2(n[1], n[0]))
    if len(sup) == 1:
        v = int(sup[0])
        lo, hi = nu[(v - 1) % m], nu[v]
    elif len(sup) == 2 and (sup[1] - sup[0]) % m in (1, m - 1):  # a face: the edge from W[f] to W[f + 1]
        f = int(sup[0]) if (sup[0] + 1) % m == sup[1] else int(sup[1])
        lo, hi = nu[(f - 1) % m], nu[(f + 1) % m]
    else:
        return sup, a, a
    return sup, a - float((a - lo) % (2 * np.pi)), a + float((hi - a) % (2 * np.pi))


def halfplane_rows(scenario: Scenario, Z: np.ndarray, points: Points, degree: int, turn: bool = True,
                   corner_window: float | None = None, clear: np.ndarray | None = None,
                   max_gap: float | None = MAX_GAP) -> Halfplanes:
    """The half-plane rows of every static block, from the (numeric) trajectory Z. Where Z's body is inside
    the obstacle the direction comes from ``clear`` (a trajectory clear of it there), if given: from inside,
    the shortest way out may lead through the obstacle to its far side. With ``corner_window`` a term keeps
    only the body corners within that many metres of the nearest along its direction at the warm start
    (the exact check adds points wherever a turn brings another one close)."""
    out: Halfplanes = {}
    for key, us in points.items():
        if not us:
            continue
        W = np.asarray(scenario.obstacles[key[0]], float)
        z = np.asarray(states_at(ca.DM(Z), us, degree))
        P = body_vertices(scenario.vehicle, z[0], z[1], z[2])  # (n, 4, 2)
        own = separating_normals(P, W[None])
        if clear is not None:
            inside = np.einsum("nd,njd->nj", own, P).min(-1) - (own @ W.T).max(-1) < 0
            if inside.any():
                zc = np.asarray(states_at(ca.DM(clear), [u for u, b in zip(us, inside, strict=True) if b], degree))
                own[inside] = separating_normals(body_vertices(scenario.vehicle, zc[0], zc[1], zc[2]), W[None])
        ia, ib, single = intervals(list(us), block_gap(key, max_gap))
        ends = [(k,) for k in single] + list(zip(ia, ib, strict=True))
        dirs = [own[k] for k in single]
        if ia:
            dirs += list(shared_direction(P[ia], P[ib], own[ia], own[ib], W))
        theta, lo, hi, t_row, t_pt, t_v, t_c = [], [], [], [], [], [], []
        for r, (pts, n) in enumerate(zip(ends, dirs, strict=True)):
            sup, a, b = support_cone(W, n)
            theta.append(float(np.arctan2(n[1], n[0])))
            lo.append(a if turn else theta[-1])
            hi.append(b if turn else theta[-1])
            for p in pts:
                proj = P[p] @ n
                keep = proj <= proj.min() + corner_window if corner_window is not None else np.ones(len(proj), bool)
                for v in sup if turn else sup[:1]:  # a fixed direction: one supporting vertex is enough
                    t_row.append(r)
                    t_pt.append(p)
                    t_v.append(W[v])
                    t_c.append(keep)
        out[key] = Rows(np.array(theta), np.array(lo), np.array(hi), np.array(t_row, int), np.array(t_pt, int),
                        np.array(t_v, float).reshape(-1, 2), np.array(t_c, bool).reshape(-1, 4))
    return out


@lru_cache(maxsize=8)
def _corner_fn(corners_key: bytes) -> ca.Function:
    """(pose (3,), theta, w (2,)) -> n . (each body corner in world coordinates - w), (4,)."""
    C = np.frombuffer(corners_key).reshape(-1, 2)
    z, th, w = ca.SX.sym("z", 3), ca.SX.sym("th"), ca.SX.sym("w", 2)
    nx, ny = ca.cos(th), ca.sin(th)
    c, s = ca.cos(z[2]), ca.sin(z[2])
    along = nx * c + ny * s  # n in the body frame
    across = -nx * s + ny * c
    base = nx * (z[0] - w[0]) + ny * (z[1] - w[1])
    return ca.Function("halfplane", [z, th, w], [ca.vertcat(*[base + cx * along + cy * across for cx, cy in C])])


def add_static_halfplanes(nlp: NLP, prefix: str, at, scenario: Scenario, points: Points, d_min: float,
                          rows: Halfplanes) -> None:
    """The half-plane blocks; ``at(us)`` gives the car's (symbolic) states at element coordinates us."""
    C = np.ascontiguousarray(body_corners(scenario.vehicle), float)
    F = _corner_fn(C.tobytes())
    for key, us in points.items():
        if not us or key not in rows:
            continue
        R = rows[key]
        nm = f"{prefix}hp{block_name(key)}"
        fixed = bool(np.all(R.lo == R.hi))
        th = ca.DM(R.theta[None, :]) if fixed else nlp.var(f"{nm}th", 1, len(R.theta), R.lo[None, :], R.hi[None, :],
                                                           R.theta[None, :])
        poses = at(list(us))[:3, :]
        lhs = F.map(len(R.term_row))(poses[:, R.term_point.tolist()], th[:, R.term_row.tolist()],
                                     ca.DM(R.term_vertex.T))  # (4, terms)
        flat = np.nonzero(R.term_corners.ravel())[0]  # row-major (terms, 4) = column-major (4, terms)
        nlp.subject_to(ca.vec(lhs)[flat.tolist()], d_min, INF, name=nm)
