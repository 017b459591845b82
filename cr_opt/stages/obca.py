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
from functools import lru_cache
from itertools import combinations

import casadi as ca
import numpy as np

from cr_opt.collocation import column_u, states_at
from cr_opt.config import OptConfig
from cr_opt.geometry import body_polygons as body_vertices
from cr_opt.geometry import polygon_distance
from cr_opt.polytopes import body_hrep, hrep_from_vertices
from cr_opt.scenario import Scenario
from cr_opt.stages.nlp import INF, NLP, Problem, Solution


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


@lru_cache(maxsize=64)
def _static_fn(A_key: bytes, b_key: bytes, n: int, G_key: bytes, g_key: bytes) -> ca.Function:
    A = np.frombuffer(A_key).reshape(n, 2)
    b = np.frombuffer(b_key)
    G = np.frombuffer(G_key).reshape(-1, 2)
    g = np.frombuffer(g_key)
    z, lam, mu = ca.SX.sym("z", 3), ca.SX.sym("lam", n), ca.SX.sym("mu", G.shape[0])
    dist, eq, nrm = static_terms(z[0], z[1], z[2], lam, mu, A, b, G, g)
    return ca.Function("obca_static", [z, lam, mu], [dist, eq, nrm])


def static_block(A, b, G, g, poses, lam, mu):
    """The static terms at many points at once: poses (3, n), lam (rows of A, n), mu (rows of G, n) ->
    dist (1, n), eq (2, n), nrm (1, n)."""
    A, b, G, g = (np.ascontiguousarray(q, float) for q in (A, b, G, g))
    F = _static_fn(A.tobytes(), b.tobytes(), A.shape[0], G.tobytes(), g.tobytes()).map(lam.shape[1])
    return F(poses, lam, mu)


@lru_cache(maxsize=8)
def _pair_fn(G_key: bytes, g_key: bytes) -> ca.Function:
    G = np.frombuffer(G_key).reshape(-1, 2)
    g = np.frombuffer(g_key)
    m = G.shape[0]
    zi, zj = ca.SX.sym("zi", 3), ca.SX.sym("zj", 3)
    lij, lji, s = ca.SX.sym("lij", m), ca.SX.sym("lji", m), ca.SX.sym("s", 2)
    dist, eq, nrm = pair_terms(zi, zj, lij, lji, s, G, g)
    return ca.Function("obca_pair", [zi, zj, lij, lji, s], [dist, eq, nrm])


def pair_block(G, g, zi, zj, lij, lji, s):
    G, g = (np.ascontiguousarray(q, float) for q in (G, g))
    return _pair_fn(G.tobytes(), g.tobytes()).map(lij.shape[1])(zi, zj, lij, lji, s)


def obstacle_hreps(scenario: Scenario) -> list[tuple[np.ndarray, np.ndarray]]:
    return [hrep_from_vertices(o) for o in scenario.obstacles]


# ---------------------------------------------------------------------------------------------------------
# points: where a block sits, as element coordinates u = t / h (columns of Z, or between them)
# ---------------------------------------------------------------------------------------------------------
# A block key is (obstacle, tag) for static blocks and (i, j, tag) for a car pair; the tag is the round
# that added the points, so later rounds add blocks instead of resizing old ones and a rebuilt problem can
# take the previous solution's values and multipliers block by block.
Points = dict  # block key -> sorted list of u


def ukey(u: float) -> float:
    return round(float(u), 9)


def merge_points(a: Points, b: Points) -> Points:
    out = {k: list(v) for k, v in a.items()}
    for k, v in b.items():
        out[k] = sorted({ukey(u) for u in out.get(k, [])} | {ukey(u) for u in v})
    return out


def points_of(points: Points, target) -> set[float]:
    """Every u that already has a block for obstacle m (target int) or pair (i, j) (target tuple)."""
    n = 1 if isinstance(target, int) else 2
    t = (target,) if n == 1 else tuple(target)
    return {ukey(u) for k, us in points.items() if tuple(k[:n]) == t for u in us}


TAG_STRIDE = 1000  # a tag whose key is taken already moves on by this much


def new_points(points: Points, candidates: Points, tag: int) -> Points:
    """The candidates (keyed by obstacle or pair) without a block yet, keyed with ``tag``; where that key is a
    block of ``points`` already (a stage that adds points a second time: a car's retry after its first try),
    with ``tag`` plus a multiple of TAG_STRIDE, since merging the returned blocks into ``points`` replaces a
    block of the same key."""
    out = {}
    for target, us in candidates.items():
        have = points_of(points, target)
        add = sorted({ukey(u) for u in us} - have)
        if add:
            t = tag
            while (key := (target, t) if isinstance(target, int) else (*target, t)) in points:
                t += TAG_STRIDE
            out[key] = add
    return out


def block_name(key) -> str:
    return "_".join(str(k) for k in key)


def static_distances(scenario: Scenario, Z: np.ndarray, us, degree: int,
                     obstacles: list[int] | None = None) -> np.ndarray:
    """Exact distance of the body at element coordinates us to each obstacle (or to those of the indices
    ``obstacles``, in their order): (M, len(us))."""
    z = np.asarray(states_at(ca.DM(Z), us, degree))
    P = body_vertices(scenario.vehicle, z[0], z[1], z[2])
    idx = range(len(scenario.obstacles)) if obstacles is None else obstacles
    return np.array([polygon_distance(P, np.asarray(scenario.obstacles[m], float)[None]) for m in idx]).reshape(
        len(idx), len(us))


@lru_cache(maxsize=32)
def _column_subset(degree: int, per_element: int) -> tuple[float, ...]:
    """The ``per_element`` collocation points of an element (element units, in (0, 1]) with the smallest
    largest gap between consecutive ones, this element's to the next's included; ties keep the end 1.0."""
    tau = [float(t) for t in column_u(1, degree)[1:]]
    best = None
    for sub in combinations(range(degree), per_element):
        us = [tau[k] for k in sub]
        gap = max([b - a for a, b in zip(us, us[1:], strict=False)] + [1.0 - us[-1] + us[0]])
        key = (round(gap, 9), 0 if degree - 1 in sub else 1)
        if best is None or key < best[0]:
            best = (key, tuple(us))
    return best[1]


def block_columns(n_elements: int, degree: int, per_element: int | None = None) -> np.ndarray:
    """Where static blocks may sit: u = 0 and, in each element, ``per_element`` of its collocation points
    (None or >= degree: every column)."""
    if per_element is None or per_element >= degree:
        return column_u(n_elements, degree)
    sub = np.asarray(_column_subset(degree, per_element))
    return np.concatenate([[0.0], (np.arange(n_elements)[:, None] + sub[None, :]).ravel()])


def static_selection(scenario: Scenario, Z: np.ndarray, degree: int, margin: float | None,
                     tag: int = 0, per_element: int | None = None) -> Points:
    """(obstacle, tag) -> the block columns (``block_columns``) whose warm-start distance is within
    ``margin`` (None: every one)."""
    N = (Z.shape[1] - 1) // degree
    us = [ukey(u) for u in block_columns(N, degree, per_element)]
    M = len(scenario.obstacles)
    if margin is None:
        return {(m, tag): list(us) for m in range(M)}
    D = static_distances(scenario, Z, us, degree)
    return {(m, tag): [us[c] for c in np.nonzero(D[m] < margin)[0]] for m in range(M) if (D[m] < margin).any()}


def corridor_selection(scenario: Scenario, nominal: np.ndarray, N: int, degree: int, elements_per_step: int,
                       margin: float, tag: int = 0, per_element: int | None = None) -> Points:
    """(obstacle, tag) -> the columns of each grid step whose obstacle lies within ``margin`` of the body at
    the step's nominal start or end pose (``nominal``: (K+1, 3) rear-axle poses): the obstacles the strategy
    takes the car near, wherever a warm start runs. A column on a step boundary belongs to both steps."""
    us = [ukey(u) for u in block_columns(N, degree, per_element)]
    K = len(nominal) - 1
    if K < 1 or not scenario.obstacles:
        return {}
    P = body_vertices(scenario.vehicle, nominal[:, 0], nominal[:, 1], nominal[:, 2])
    near = np.array([polygon_distance(P, np.asarray(o, float)[None]) for o in scenario.obstacles]).reshape(
        len(scenario.obstacles), K + 1) < margin
    step_near = near[:, :-1] | near[:, 1:]  # (M, K): near the step's start or end pose
    E = float(elements_per_step)
    cols = np.zeros((len(scenario.obstacles), len(us)), bool)
    for c, u in enumerate(us):
        k = min(int(np.floor(u / E + 1e-9)), K - 1)
        cols[:, c] = step_near[:, k]
        if k > 0 and abs(u - k * E) < 1e-9:  # on the boundary: the step before too
            cols[:, c] |= step_near[:, k - 1]
    return {(m, tag): [us[c] for c in np.nonzero(cols[m])[0]] for m in range(len(cols)) if cols[m].any()}


MAX_GAP = 0.6  # element units: consecutive block points closer than this are joined by an interval
SOLO = "solo"  # the last item of a block key whose points take no intervals (``cr_opt.stages.splits``)


def block_gap(key, max_gap: float | None) -> float | None:
    """The interval gap of one block: ``max_gap``, or None (every point alone) for a solo block."""
    return None if key[-1] == SOLO else max_gap


@dataclass
class Duals:
    """Dual variables of a set of blocks, by block key and variable suffix, and the points they belong to."""

    points: Points
    vals: dict = field(default_factory=dict)  # key -> {suffix: array}


StaticDuals = Duals
PairDuals = Duals


def intervals(us: list[float], max_gap: float | None = MAX_GAP) -> tuple[list[int], list[int], list[int]]:
    """(a, b, singles): consecutive point indices joined by an interval (gap <= max_gap), and the points in
    no interval.

    On an interval both ends share one separating direction. The clearance along a fixed direction has no
    sharp minimum between the ends (only the max of the per-point bounds has: where the closest features
    swap, the distance is V-shaped, and a solver slides that V between any set of points), so the interval
    form keeps the clearance between the points too. ``max_gap`` None: no intervals, every point alone."""
    a = [] if max_gap is None else [k for k in range(len(us) - 1) if us[k + 1] - us[k] <= max_gap]
    b = [k + 1 for k in a]
    inside = set(a) | set(b)
    return a, b, [k for k in range(len(us)) if k not in inside]


def _init(init: Duals | None, key, us, suffix: str, default: float):
    if init is not None and key in init.vals and list(init.points.get(key, [])) == list(us):
        return init.vals[key].get(suffix, default)
    return default


def _dual_var(nlp: NLP, name: str, rows: int, cols: int, init, reg: float):
    """A block of non-negative dual variables; ``reg`` > 0 adds reg * ||block||^2 to the objective, which makes the
    duals of a slack block unique (without it they may grow along a flat direction, and IPOPT's Newton
    steps degenerate)."""
    v = nlp.var(name, rows, cols, 0.0, INF, init)
    if reg > 0:
        nlp.f = nlp.f + reg * ca.sumsqr(v)
    return v


def add_static_obca(nlp: NLP, prefix: str, at, scenario: Scenario, points: Points, d_min: float | None,
                    init: Duals | None = None, reg: float = 0.0, norm_min: float = 0.0, soft: float = 0.0,
                    max_gap: float | None = MAX_GAP) -> list:
    """Static OBCA blocks; ``at(us)`` gives the car's states (symbolic or numeric) at element coordinates.
    Intervals share lambda (hence the separating direction A' lambda) between their two ends, each end has
    its own mu. With ``d_min`` None the distance bounds are returned (for the warm start's objective)
    instead of constrained."""
    G, g = body_hrep(scenario.vehicle)
    dists = []
    for key, us in points.items():
        if not us:
            continue
        A, b = obstacle_hreps(scenario)[key[0]]
        nm = f"{prefix}obs{block_name(key)}"
        ia, ib, single = intervals(list(us), block_gap(key, max_gap))
        poses = at(us)[:3, :]
        parts = []
        if ia:
            lam = _dual_var(nlp, f"{nm}lamI", A.shape[0], len(ia), _init(init, key, us, "lamI", 0.05), reg)
            for end, idx in (("A", ia), ("B", ib)):
                mu = _dual_var(nlp, f"{nm}mu{end}", G.shape[0], len(idx), _init(init, key, us, f"mu{end}", 0.05), reg)
                parts.append((end, static_block(A, b, G, g, poses[:, idx], lam, mu)))
        if single:
            lam = _dual_var(nlp, f"{nm}lamS", A.shape[0], len(single), _init(init, key, us, "lamS", 0.05), reg)
            mu = _dual_var(nlp, f"{nm}muS", G.shape[0], len(single), _init(init, key, us, "muS", 0.05), reg)
            parts.append(("S", static_block(A, b, G, g, poses[:, single], lam, mu)))
        _constrain(nlp, nm, parts, d_min, dists, norm_min, soft)
    return dists


def _constrain(nlp: NLP, name: str, parts: list, d_min: float | None, dists: list, norm_min: float = 0.0,
               soft: float = 0.0) -> None:
    """Add the (dist, eq, nrm) blocks of ``parts``: the equalities, the dual-norm bound norm_min <= ||.|| <= 1
    (an interval's B end shares its A end's direction, so it has none), and dist >= d_min, or collect dist
    when d_min is None (the dual warm starts maximise it).

    Why a lower bound on the norm: where two bodies overlap, every distance bound is negative and is largest
    at zero duals; duals near zero leave the constraint no gradient in the poses, and IPOPT stalls (tiny
    steps, restoration). With the norm kept up, the bound is minus a penetration depth along a real
    direction, whose gradient pushes the bodies apart. At a clear pose the bound only grows with the norm,
    so the optimum is the same.

    ``soft`` > 0 (elastic mode): dist + slack >= d_min with slack >= 0 and soft * slack in the objective, an
    exact penalty: the problem is feasible from any start, and where no clear pose exists the slack says
    by how much and where (the blocks' ``slk`` variables)."""
    for end, (dist, eq, nrm) in parts:
        nlp.subject_to(eq, name=f"{name}eq{end}")
        if end != "B":
            nlp.subject_to(nrm, norm_min ** 2, 1.0, name=f"{name}nrm{end}")
        if d_min is None:
            dists.append(ca.vec(dist))
        elif soft > 0:
            slack = nlp.var(f"{name}slk{end}", 1, dist.numel(), 0.0, INF, 0.0)
            nlp.f = nlp.f + soft * ca.sum2(slack)
            nlp.subject_to(ca.vec(dist) + ca.vec(slack), d_min, INF, name=f"{name}dist{end}")
        else:
            nlp.subject_to(dist, d_min, INF, name=f"{name}dist{end}")


STATIC_SUFFIXES = ("lamI", "muA", "muB", "lamS", "muS")
PAIR_SUFFIXES = ("lijA", "ljiA", "lijB", "ljiB", "sI", "lijS", "ljiS", "sS")


def duals_from(sol: Solution, prefix: str, points: Points, kind: str = "static") -> Duals:
    """The dual values of ``points``' blocks in a solution (kind "static" or "pair")."""
    out = Duals({k: list(c) for k, c in points.items() if c})
    sfx = STATIC_SUFFIXES if kind == "static" else PAIR_SUFFIXES
    for k in out.points:
        nm = f"{prefix}obs{block_name(k)}" if kind == "static" else f"p{block_name(k)}"
        out.vals[k] = {x: sol.values[nm + x] for x in sfx if nm + x in sol.values}
    return out


def static_duals_from(sol: Solution, prefix: str, points: Points) -> Duals:
    return duals_from(sol, prefix, points, "static")


def build_static_dual_ws(scenario: Scenario, Z: np.ndarray, points: Points, config: OptConfig) -> Problem:
    """Stage 3, H-OBCA: the trajectory Z fixed, maximise the sum of the distance bounds over the duals."""
    nlp = NLP("hobca_dual")
    Zd = ca.DM(Z)
    dists = add_static_obca(nlp, "", lambda us: states_at(Zd, us, config.degree), scenario, points, None,
                            norm_min=config.dual_norm_min, max_gap=config.interval_gap)
    nlp.minimize(-ca.sum1(ca.vertcat(*dists)) if dists else 0)
    return nlp.build(config)


# ---------------------------------------------------------------------------------------------------------
# car-car
# ---------------------------------------------------------------------------------------------------------
PairKey = tuple[int, int, int]  # (i, j, tag), i < j


def add_pair_obca(nlp: NLP, pose_at, points: Points, scenario: Scenario, d_min: float | None,
                  init: Duals | None = None, reg: float = 0.0, norm_min: float = 0.0, soft: float = 0.0,
                  max_gap: float | None = MAX_GAP) -> list:
    """Car-car blocks. ``pose_at(i, us)`` gives car i's states at element coordinates us (symbolic or
    numeric), held at its final state after its horizon. Intervals share the hyperplane direction s between
    their two ends, each end has its own lambda_ij, lambda_ji."""
    G, g = body_hrep(scenario.vehicle)
    m = G.shape[0]
    dists = []
    for pk, us in points.items():
        if not us:
            continue
        i, j = pk[0], pk[1]
        key = f"p{block_name(pk)}"
        ia, ib, single = intervals(list(us), block_gap(pk, max_gap))
        zi, zj = pose_at(i, us)[:3, :], pose_at(j, us)[:3, :]
        parts = []
        if ia:
            s = nlp.var(f"{key}sI", 2, len(ia), -1.0, 1.0, _init(init, pk, us, "sI", 0.0))
            for end, idx in (("A", ia), ("B", ib)):
                lij = _dual_var(nlp, f"{key}lij{end}", m, len(idx), _init(init, pk, us, f"lij{end}", 0.05), reg)
                lji = _dual_var(nlp, f"{key}lji{end}", m, len(idx), _init(init, pk, us, f"lji{end}", 0.05), reg)
                parts.append((end, pair_block(G, g, zi[:, idx], zj[:, idx], lij, lji, s)))
        if single:
            s = nlp.var(f"{key}sS", 2, len(single), -1.0, 1.0, _init(init, pk, us, "sS", 0.0))
            lij = _dual_var(nlp, f"{key}lijS", m, len(single), _init(init, pk, us, "lijS", 0.05), reg)
            lji = _dual_var(nlp, f"{key}ljiS", m, len(single), _init(init, pk, us, "ljiS", 0.05), reg)
            parts.append(("S", pair_block(G, g, zi[:, single], zj[:, single], lij, lji, s)))
        _constrain(nlp, key, parts, d_min, dists, norm_min, soft)
    return dists


def pair_duals_from(sol: Solution, points: Points) -> Duals:
    return duals_from(sol, "", points, "pair")


def build_pair_dual_ws(scenario: Scenario, Zs: dict[int, np.ndarray], points: Points,
                       config: OptConfig) -> Problem:
    """Stage 5: every car's trajectory fixed, maximise the car-car distance bounds over the duals."""
    nlp = NLP("joint_dual")
    Zd = {i: ca.DM(Z) for i, Z in Zs.items()}
    dists = add_pair_obca(nlp, lambda i, us: states_at(Zd[i], us, config.degree), points, scenario, None,
                          norm_min=config.dual_norm_min, max_gap=config.interval_gap)
    nlp.minimize(-ca.sum1(ca.vertcat(*dists)) if dists else 0)
    return nlp.build(config)
