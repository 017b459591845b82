"""Stage 5 and 6: car-car dual warm start and the joint multi-car OCP with one shared, free Ts.

Every car uses the same element length h = Ts / E and degree, so element coordinate u = t / h is the same
instant for every car. Car-car and static blocks sit at points u: collocation columns, or (added by the
exact check) between them, where the state is the collocation polynomial, linear in the columns.
Consecutive points form intervals with one separating direction (``cr_opt.stages.obca.intervals``). After
its horizon a ``stay`` car is held at its final state, which is a decision variable; a ``leave`` car is
gone.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from cr_opt.collocation import column_u, evaluate_u, states_at, step_element_lengths
from cr_opt.config import OptConfig
from cr_opt.geometry import body_polygons as body_vertices
from cr_opt.geometry import polygon_distance, polygon_distances_within
from cr_opt.guide import CarGuide
from cr_opt.scenario import Scenario, present_until
from cr_opt.stages.car import add_car
from cr_opt.stages.halfplanes import add_static_halfplanes, halfplane_rows
from cr_opt.stages.nlp import NLP, Problem, Solution
from cr_opt.stages.obca import (
    PairDuals,
    Points,
    StaticDuals,
    add_pair_obca,
    add_static_obca,
    build_pair_dual_ws,
    new_points,
    static_distances,
    ukey,
)

VIOLATION_TOL = 1e-3  # the verification tolerance on d_min
SCAN_EXACT = 1.0  # m above the threshold within which the exact check computes exact car-obstacle distances


def n_elements(Z: np.ndarray, degree: int) -> int:
    return (Z.shape[1] - 1) // degree


def pair_extent(gi: CarGuide, gj: CarGuide, Ni: int, Nj: int) -> int:
    """The last element boundary (in elements) up to which both cars are on the map (the stay/leave rule)
    and one still moves."""
    last = max(Ni, Nj)
    return min(present_until(gi.on_arrival, Ni, last), present_until(gj.on_arrival, Nj, last))


def pair_candidates(guides: dict[int, CarGuide], Zs: dict[int, np.ndarray], degree: int) -> Points:
    """(i, j) -> every joint column at which the pair may meet (u = 0, the grid-legal start, excluded)."""
    ids = sorted(guides)
    out = {}
    for a, i in enumerate(ids):
        for j in ids[a + 1:]:
            Ni, Nj = n_elements(Zs[i], degree), n_elements(Zs[j], degree)
            ext = pair_extent(guides[i], guides[j], Ni, Nj)
            out[(i, j)] = [ukey(u) for u in column_u(ext, degree)[1:]]
    return out


def pair_point_distances(scenario: Scenario, Zs: dict[int, np.ndarray], points: Points, degree: int):
    """Exact body distance of each pair at its points."""
    out = {}
    for key, us in points.items():
        i, j = key[0], key[1]
        if not us:
            out[key] = np.zeros(0)
            continue
        zi = np.asarray(states_at(ca.DM(Zs[i]), us, degree))
        zj = np.asarray(states_at(ca.DM(Zs[j]), us, degree))
        out[key] = polygon_distance(body_vertices(scenario.vehicle, *zi[:3]),
                                       body_vertices(scenario.vehicle, *zj[:3]))
    return out


def pair_selection(scenario: Scenario, guides: dict[int, CarGuide], Zs: dict[int, np.ndarray],
                   config: OptConfig) -> Points:
    """(i, j, 0) -> points with a car-car block: every candidate (pair_margin None), or those the warm start
    puts within pair_margin."""
    cand = pair_candidates(guides, Zs, config.degree)
    if config.pair_margin is None:
        return {(*k, 0): us for k, us in cand.items()}
    dist = pair_point_distances(scenario, Zs, cand, config.degree)
    return {(*k, 0): [u for u, dd in zip(us, dist[k], strict=True) if dd < config.pair_margin]
            for k, us in cand.items()}


def build_pair_dual(scenario: Scenario, Zs: dict[int, np.ndarray], points: Points,
                    config: OptConfig) -> Problem:
    """Stage 5 for the (numeric) trajectories Zs."""
    return build_pair_dual_ws(scenario, Zs, points, config)


@dataclass
class JointInit:
    Z: dict[int, np.ndarray]
    U: dict[int, np.ndarray]
    static: dict[int, StaticDuals | None]
    pairs: PairDuals | None
    Ts: float | np.ndarray  # the shared step time, or one per grid step (config.step_time "per_step")
    # half-plane blocks: trajectories clear of the obstacles (the joint stage's first warm start), whose
    # directions serve where Z is inside an obstacle (from inside, the shortest way out may be the wrong side)
    clear: dict[int, np.ndarray] | None = None


def joint_steps(guides: dict[int, CarGuide]) -> int:
    """The number of step times of a per-step joint problem: the longest horizon in grid steps (at least 1)."""
    return max([1, *(g.K for g in guides.values())])


def step_times_of(sol: Solution) -> np.ndarray:
    """The joint solution's step times: one per grid step (a shared Ts gives one)."""
    return np.asarray(sol.values["Ts"], float).ravel()  # not clipped: the dynamics hold at these values


def build_joint(scenario: Scenario, guides: dict[int, CarGuide], config: OptConfig,
                static_points: dict[int, Points], pair_points: Points, init: JointInit,
                warm: Solution | None = None, multipliers: list[Solution] | None = None) -> Problem:
    """Stage 6: every car, a shared Ts (one RL step) in Ts_bounds, static OBCA per car, car-car OBCA at
    ``pair_points``; each car starts from its own warm start. With ``warm`` (the previous round's solution)
    every block it shares with this problem starts from its values and multipliers; ``multipliers`` (the
    single-car OBCA solutions) give only multipliers, for the blocks they share."""
    nlp = NLP("joint")
    E = config.elements_per_step
    K = joint_steps(guides) if config.step_time == "per_step" else 1
    T0 = np.asarray(init.Ts, float).ravel()
    T0 = T0 if T0.size == K else np.full(K, float(np.max(T0)))  # a shared Ts starts every step
    Ts = nlp.var("Ts", 1, K, config.Ts_bounds[0], config.Ts_bounds[1], T0[None, :])
    Zsym = {}
    for i, g in guides.items():
        # element j of step k lasts T_k / E: one per element when the step times are per step
        h = Ts / E if K == 1 or not g.K else step_element_lengths(Ts, g.K, E)
        car = add_car(nlp, scenario, g, config, h, f"c{i}")
        Zsym[i] = car.Z

        def at(us, Z=car.Z):
            return states_at(Z, us, config.degree)

        if config.static_form != "obca":  # directions from this round's warm start
            add_static_halfplanes(nlp, f"c{i}", at, scenario, static_points[i], config.d_min + config.clearance_margin,
                                  halfplane_rows(scenario, init.Z[i], static_points[i], config.degree,
                                                 config.static_form == "halfplane", config.halfplane_corners,
                                                 None if init.clear is None else init.clear.get(i),
                                                 config.interval_gap))
        else:
            add_static_obca(nlp, f"c{i}", at, scenario, static_points[i], config.d_min + config.clearance_margin,
                            init.static.get(i), config.dual_reg, config.dual_norm_min, config.soft_joint,
                            config.interval_gap)
    add_pair_obca(nlp, lambda i, us: states_at(Zsym[i], us, config.degree), pair_points, scenario,
                  config.d_min + config.clearance_margin, init.pairs, config.dual_reg, config.dual_norm_min,
                  config.soft_joint, config.interval_gap)
    prob = nlp.build(config, warm=warm is not None or bool(multipliers), slow=config.joint_slow_iteration)
    for i in guides:
        prob.set_initial(f"c{i}Z", init.Z[i])
        prob.set_initial(f"c{i}U", init.U[i])
    if warm is not None:
        prob.warm_start(warm)
    for sol in multipliers or ():
        prob.warm_start(sol, primal=False)
    return prob


def _refined(u: np.ndarray, dist_at, thr: float, dist: np.ndarray | None = None, near: float = 0.02,
             k: int = 20):
    """Distances on the grid u, resampled k times finer around every sample within ``near`` of thr: where
    a corner passes a corner the distance has a sharp minimum that a grid of dt / 2 misses by millimetres."""
    dist = dist_at(u) if dist is None else dist
    close = np.nonzero(dist < thr + near)[0]
    if not len(close):
        return u, dist
    lo, hi = np.maximum(close - 1, 0), np.minimum(close + 1, len(u) - 1)
    extra = np.unique(np.concatenate([np.linspace(u[a], u[b], 2 * k + 1) for a, b in zip(lo, hi, strict=True)]))
    uu = np.concatenate([u, extra])
    dd = np.concatenate([dist, dist_at(extra)])
    order = np.argsort(uu, kind="stable")
    return uu[order], dd[order]


def element_midpoints(elements, degree: int) -> list[float]:
    """The midpoints between consecutive collocation columns of the given elements (element units)."""
    tau = column_u(1, degree)
    mids = (tau[:-1] + tau[1:]) / 2
    return sorted({ukey(j + m) for j in elements for m in mids})


def _violated(u: np.ndarray, dist: np.ndarray, thr: float, degree: int, fine: int) -> list[float]:
    """Points for the samples below thr: the worst sample of every run, and the columns, the midpoints
    between them and a uniform grid of ``fine`` points of its element. The distance of two polygons has
    kinks (where the closest features change), and the solver slides such a kink between any sparse set of
    points, so the violated element and its neighbours get points at a spacing the clearance margin can
    absorb."""
    bad = dist < thr
    if not bad.any():
        return []
    last = max(int(np.ceil(u[-1] - 1e-9)), 1)
    worst, k = [], 0
    while k < len(u):
        if bad[k]:
            e = k
            while e + 1 < len(u) and bad[e + 1]:
                e += 1
            worst.append(float(u[k + int(np.argmin(dist[k:e + 1]))]))
            k = e + 1
        else:
            k += 1
    elems = {e for q in u[bad] for e in range(int(np.floor(q)) - 1, int(np.floor(q)) + 2) if 0 <= e < last}
    cols = [ukey(j + c) for j in elems for c in column_u(1, degree)[1:]]
    grid = [ukey(j + (k + 0.5) / fine) for j in elems for k in range(fine)]
    # and a cluster around each worst sample: the kink moves a little each round
    step = 1.0 / (4 * fine)
    cluster = [ukey(q + k * step) for q in worst for k in range(-8, 9) if 0 <= q + k * step <= last]
    return sorted({ukey(q) for q in worst} | set(cols) | set(grid) | set(cluster)
                  | set(element_midpoints(elems, degree)))


def tight_points(scenario: Scenario, guides: dict[int, CarGuide], Z: dict[int, np.ndarray],
                 config: OptConfig, static_points: dict[int, Points], pair_points: Points, tag: int):
    """Blocks between the columns where a warm start is already tight: (new static points per car, new
    pair points)."""
    d = config.degree
    lim = config.d_min + config.tight_margin
    new_static: dict[int, Points] = {}
    for i in guides:
        cand: Points = {}
        for key, us in static_points[i].items():
            dist = static_distances(scenario, Z[i], us, d, [key[0]])[0]
            elems = {min(int(np.floor(q)), n_elements(Z[i], d) - 1) for q, dd in zip(us, dist, strict=True)
                     if dd < lim}
            if elems:
                cand[key[0]] = element_midpoints(elems, d)
        add = new_points(static_points[i], cand, tag)
        if add:
            new_static[i] = add
    cand_p: Points = {}
    dist = pair_point_distances(scenario, Z, pair_points, d)
    for key, us in pair_points.items():
        ext = pair_extent(guides[key[0]], guides[key[1]], n_elements(Z[key[0]], d), n_elements(Z[key[1]], d))
        elems = {min(int(np.floor(q)), ext - 1) for q, dd in zip(us, dist[key], strict=True) if dd < lim}
        if elems:
            cand_p[(key[0], key[1])] = element_midpoints(elems, d)
    return new_static, new_points(pair_points, cand_p, tag)


@dataclass
class Check:
    """The exact dense check of a joint solution."""

    new_pairs: Points
    new_static: dict[int, Points]
    min_pair: float
    min_static: float
    # every car pair and car-obstacle pair closer than d_min - 1e-3 somewhere: (distance, "cars" | "obstacle",
    # car, the other car or the obstacle, element coordinate u of its closest sample), closest first
    contacts: list[tuple[float, str, int, int, float]] = field(default_factory=list)

    @property
    def clean(self) -> bool:
        return not self.new_pairs and not self.new_static


def dense_check(scenario: Scenario, guides: dict[int, CarGuide], Z: dict[int, np.ndarray],
                U: dict[int, np.ndarray], Ts, config: OptConfig, pair_points: Points,
                static_points: dict[int, Points], tag: int = 1) -> Check:
    """Sample every car's collocation polynomials ``dense_check_points`` times per element, and at least
    every dt / 2; wherever a
    car-car or car-obstacle distance falls below d_min - 1e-3, those samples and the midpoints of their
    elements become new block points (tagged ``tag``), unless they have one already."""
    E, d = config.elements_per_step, config.degree
    h = float(np.max(Ts)) / E  # the longest element (``Ts``: one step time, or one per grid step)
    n = max(config.dense_check_points, int(np.ceil(h / (0.5 * config.dt))))  # finer than the output grid

    def bodies(i: int, u: np.ndarray) -> np.ndarray:  # evaluate_u() clips u to the horizon: the stay rule
        z = evaluate_u(Z[i], U[i], d, u)[0] if U[i].shape[1] else np.repeat(Z[i][:, :1], len(u), 1)
        return body_vertices(scenario.vehicle, z[0], z[1], z[2])

    thr = config.d_min - VIOLATION_TOL
    cand_pairs: Points = {}
    contacts: list[tuple[float, str, int, int, float]] = []
    min_pair = np.inf
    for (i, j) in pair_candidates(guides, Z, d):
        ext = pair_extent(guides[i], guides[j], n_elements(Z[i], d), n_elements(Z[j], d))
        if ext < 1:
            continue
        u = np.linspace(0.0, ext, ext * n + 1)
        u, dist = _refined(u, lambda q, i=i, j=j: polygon_distance(bodies(i, q), bodies(j, q)), thr)
        min_pair = min(min_pair, float(dist.min()))
        cand_pairs[(i, j)] = [ukey(q) for q in _violated(u, dist, thr, d, config.refine_points) if q > 0]
        k = int(np.argmin(dist))
        if dist[k] < thr:
            contacts.append((float(dist[k]), "cars", i, j, float(u[k])))
    new_static: dict[int, Points] = {}
    min_static = np.inf
    for i in guides:
        N = n_elements(Z[i], d)
        u0 = np.linspace(0.0, N, max(N, 1) * n + 1)
        P = bodies(i, u0)
        cand: Points = {}
        for m, o in enumerate(scenario.obstacles):
            O = np.asarray(o, float)[None]
            # exact wherever the body may come within SCAN_EXACT of the obstacle (min_static is exact there)
            u, dist = _refined(u0, lambda q, i=i, O=O: polygon_distances_within(bodies(i, q), O, thr + SCAN_EXACT),
                               thr, polygon_distances_within(P, O, thr + SCAN_EXACT))
            min_static = min(min_static, float(dist.min()))
            cand[m] = [ukey(q) for q in _violated(u, dist, thr, d, config.refine_points)]
            k = int(np.argmin(dist))
            if dist[k] < thr:
                contacts.append((float(dist[k]), "obstacle", i, m, float(u[k])))
        add = new_points(static_points[i], cand, tag)
        if add:
            new_static[i] = add
    return Check(new_points(pair_points, cand_pairs, tag), new_static, min_pair, min_static, sorted(contacts))
