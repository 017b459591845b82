"""OBCA collision-avoidance terms (Zhang, Liniger, Borrelli 2020) and their dual warm starts.

Static: car body {G p <= g} at (t, psi) vs obstacle {A y <= b} is at least d_min away iff there are
lambda, mu >= 0 with (A t - b)' lambda - g' mu >= d_min, G' mu + R(psi)' A' lambda = 0 and
||A' lambda|| <= 1 (the convex relaxation of "= 1"; it implies the same distance bound).

Car-car, the separating-hyperplane form: with car i's body in world coordinates {A_i p <= b_i},
A_i = G R_i', b_i = g + G R_i' t_i: lambda_ij, lambda_ji >= 0, ||s|| <= 1, A_i' lambda_ij + s = 0,
A_j' lambda_ji - s = 0, -b_i' lambda_ij - b_j' lambda_ji >= d_min.

The same term functions serve the dual warm starts (trajectory fixed, maximise the distance bound over the
duals: small convex problems) and the OCPs (trajectory free, distance bound >= d_min).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from cr_opt.config import OptConfig
from cr_opt.polytopes import body_hrep, body_vertices, hrep_from_vertices, polygon_distance
from cr_opt.scenario import Scenario
from cr_opt.stages.nlp import INF, NLP, Solution


def _rot(psi):
    c, s = ca.cos(psi), ca.sin(psi)
    return ca.vertcat(ca.horzcat(c, -s), ca.horzcat(s, c))


def static_terms(x, y, psi, lam, mu, A, b, G, g):
    """(distance bound, 2 equality residuals, ||A' lambda||^2) for one point and one obstacle."""
    t = ca.vertcat(x, y)
    At = ca.DM(A).T @ lam
    dist = ca.dot(ca.DM(A) @ t - ca.DM(b), lam) - ca.dot(ca.DM(g), mu)
    eq = ca.DM(G).T @ mu + _rot(psi).T @ At
    return dist, eq, ca.sumsqr(At)


def pair_terms(zi, zj, lij, lji, s, G, g):
    """(distance bound, 4 equality residuals, ||s||^2) for two car poses zi, zj (x, y, psi, ...)."""
    Gd, gd = ca.DM(G), ca.DM(g)
    Ri, Rj = _rot(zi[2]), _rot(zj[2])
    ti, tj = ca.vertcat(zi[0], zi[1]), ca.vertcat(zj[0], zj[1])
    Gl_i, Gl_j = Gd.T @ lij, Gd.T @ lji
    # b_i' lambda = g' lambda + t_i' R_i G' lambda; A_i' lambda = R_i G' lambda
    dist = -(ca.dot(gd, lij) + ca.dot(ti, Ri @ Gl_i)) - (ca.dot(gd, lji) + ca.dot(tj, Rj @ Gl_j))
    eq = ca.vertcat(Ri @ Gl_i + s, Rj @ Gl_j - s)
    return dist, eq, ca.sumsqr(s)


def obstacle_hreps(scenario: Scenario) -> list[tuple[np.ndarray, np.ndarray]]:
    return [hrep_from_vertices(o) for o in scenario.obstacles]


# ---------------------------------------------------------------------------------------------------------
# selections: which (obstacle or pair, point) get an OBCA block
# ---------------------------------------------------------------------------------------------------------
def static_distances(scenario: Scenario, Z: np.ndarray) -> np.ndarray:
    """Exact distance of the body at each column of Z to each obstacle: (M, npts)."""
    P = body_vertices(scenario.vehicle, Z[0], Z[1], Z[2])
    return np.array([polygon_distance(P, np.asarray(o, float)[None]) for o in scenario.obstacles]).reshape(
        len(scenario.obstacles), Z.shape[1])


def static_selection(scenario: Scenario, Z: np.ndarray, margin: float | None) -> dict[int, list[int]]:
    """obstacle index -> points whose warm-start distance is within ``margin`` (None: every point)."""
    M, npts = len(scenario.obstacles), Z.shape[1]
    if margin is None:
        return {m: list(range(npts)) for m in range(M)}
    D = static_distances(scenario, Z)
    return {m: [int(c) for c in np.nonzero(D[m] < margin)[0]] for m in range(M) if (D[m] < margin).any()}


@dataclass
class StaticDuals:
    """Dual blocks of one car: per obstacle m, lambda (rows of A_m, n_m) and mu (4, n_m) at points[m]."""

    points: dict[int, list[int]]
    lam: dict[int, np.ndarray] = field(default_factory=dict)
    mu: dict[int, np.ndarray] = field(default_factory=dict)


def add_static_obca(nlp: NLP, prefix: str, Z, scenario: Scenario, points: dict[int, list[int]],
                    d_min: float | None, init: StaticDuals | None = None) -> list:
    """Add static OBCA blocks on the symbolic (or numeric) states Z. With ``d_min`` None the distance bounds
    are returned (for the warm start's objective) instead of constrained."""
    G, g = body_hrep(scenario.vehicle)
    dists = []
    for m, cols in points.items():
        if not cols:
            continue
        A, b = obstacle_hreps(scenario)[m]
        lam = nlp.var(f"{prefix}lam{m}", A.shape[0], len(cols), 0.0, INF,
                      init.lam[m] if init and m in init.lam else 0.05)
        mu = nlp.var(f"{prefix}mu{m}", G.shape[0], len(cols), 0.0, INF,
                     init.mu[m] if init and m in init.mu else 0.05)
        for q, c in enumerate(cols):
            dist, eq, nrm = static_terms(Z[0, c], Z[1, c], Z[2, c], lam[:, q], mu[:, q], A, b, G, g)
            nlp.subject_to(eq)
            nlp.subject_to(nrm, -INF, 1.0)
            if d_min is None:
                dists.append(dist)
            else:
                nlp.subject_to(dist, d_min, INF)
    return dists


def static_duals_from(sol: Solution, prefix: str, points: dict[int, list[int]]) -> StaticDuals:
    out = StaticDuals({m: list(c) for m, c in points.items() if c})
    for m in out.points:
        out.lam[m] = sol.values[f"{prefix}lam{m}"]
        out.mu[m] = sol.values[f"{prefix}mu{m}"]
    return out


def build_static_dual_ws(scenario: Scenario, Z: np.ndarray, points: dict[int, list[int]], config: OptConfig):
    """Stage 3, H-OBCA: the trajectory Z fixed, maximise the sum of the distance bounds over the duals."""
    nlp = NLP("hobca_dual")
    dists = add_static_obca(nlp, "", ca.DM(Z), scenario, points, None)
    nlp.minimize(-ca.sum1(ca.vertcat(*dists)) if dists else 0)
    return nlp.build(config)


# ---------------------------------------------------------------------------------------------------------
# car-car
# ---------------------------------------------------------------------------------------------------------
PairKey = tuple[int, int]  # (i, j), i < j


@dataclass
class PairDuals:
    points: dict[PairKey, list[int]]
    lij: dict[PairKey, np.ndarray] = field(default_factory=dict)
    lji: dict[PairKey, np.ndarray] = field(default_factory=dict)
    s: dict[PairKey, np.ndarray] = field(default_factory=dict)


def add_pair_obca(nlp: NLP, pose_at, points: dict[PairKey, list[int]],
                  scenario: Scenario, d_min: float | None, init: PairDuals | None = None) -> list:
    """Car-car blocks. ``pose_at(i, c)`` returns car i's state at joint point c (symbolic or numeric)."""
    G, g = body_hrep(scenario.vehicle)
    dists = []
    for (i, j), cols in points.items():
        if not cols:
            continue
        key = f"p{i}_{j}"
        ok = init is not None and (i, j) in init.points and list(init.points[(i, j)]) == list(cols)
        lij = nlp.var(f"{key}lij", 4, len(cols), 0.0, INF, init.lij[(i, j)] if ok else 0.05)
        lji = nlp.var(f"{key}lji", 4, len(cols), 0.0, INF, init.lji[(i, j)] if ok else 0.05)
        s = nlp.var(f"{key}s", 2, len(cols), -1.0, 1.0, init.s[(i, j)] if ok else 0.0)
        for q, c in enumerate(cols):
            dist, eq, nrm = pair_terms(pose_at(i, c), pose_at(j, c), lij[:, q], lji[:, q], s[:, q], G, g)
            nlp.subject_to(eq)
            nlp.subject_to(nrm, -INF, 1.0)
            if d_min is None:
                dists.append(dist)
            else:
                nlp.subject_to(dist, d_min, INF)
    return dists


def pair_duals_from(sol: Solution, points: dict[PairKey, list[int]]) -> PairDuals:
    out = PairDuals({k: list(c) for k, c in points.items() if c})
    for (i, j) in out.points:
        key = f"p{i}_{j}"
        out.lij[(i, j)] = sol.values[f"{key}lij"]
        out.lji[(i, j)] = sol.values[f"{key}lji"]
        out.s[(i, j)] = sol.values[f"{key}s"]
    return out


def build_pair_dual_ws(scenario: Scenario, pose_at, points: dict[PairKey, list[int]], config: OptConfig):
    """Stage 5: every car's trajectory fixed, maximise the car-car distance bounds over the duals."""
    nlp = NLP("joint_dual")
    dists = add_pair_obca(nlp, lambda i, c: ca.DM(pose_at(i, c)), points, scenario, None)
    nlp.minimize(-ca.sum1(ca.vertcat(*dists)) if dists else 0)
    return nlp.build(config)
