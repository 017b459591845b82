"""Stage 5 and 6: car-car dual warm start and the joint multi-car OCP with one shared, free Ts.

Joint point c is the same instant for every car (same element length Ts / E, same degree), so car i's
column c meets car j's column c. After its horizon a ``stay`` car is held at its final state, which is a
decision variable; a ``leave`` car is gone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cr_opt.collocation import evaluate, radau
from cr_opt.config import OptConfig
from cr_opt.guide import CarGuide
from cr_opt.polytopes import body_vertices, polygon_distance
from cr_opt.scenario import Scenario
from cr_opt.stages.car import add_car
from cr_opt.stages.nlp import NLP, Problem
from cr_opt.stages.obca import PairDuals, PairKey, StaticDuals, add_pair_obca, add_static_obca

VIOLATION_TOL = 1e-3  # the verification tolerance on d_min


def pair_extent(gi: CarGuide, gj: CarGuide, last_i: int, last_j: int) -> int:
    """The last joint point at which both cars are present and at least one still moves."""
    si, sj = gi.on_arrival == "stay", gj.on_arrival == "stay"
    if si and sj:
        return max(last_i, last_j)
    if si:
        return last_j
    if sj:
        return last_i
    return min(last_i, last_j)


def pose_lookup(Zs: dict[int, object]):
    """pose_at(i, c): car i's state at joint point c, held at its last column after its horizon."""
    def pose_at(i: int, c: int):
        Z = Zs[i]
        return Z[:, min(c, Z.shape[1] - 1)]
    return pose_at


def pair_candidates(guides: dict[int, CarGuide], Zs: dict[int, np.ndarray]) -> dict[PairKey, list[int]]:
    ids = sorted(guides)
    out = {}
    for a, i in enumerate(ids):
        for j in ids[a + 1:]:
            n = pair_extent(guides[i], guides[j], Zs[i].shape[1] - 1, Zs[j].shape[1] - 1)
            out[(i, j)] = list(range(1, n + 1))  # point 0 is the fixed, grid-legal start
    return out


def pair_point_distances(scenario: Scenario, Zs: dict[int, np.ndarray], points: dict[PairKey, list[int]]):
    """Exact body distance of each pair at its joint points."""
    out = {}
    for (i, j), cols in points.items():
        if not cols:
            out[(i, j)] = np.zeros(0)
            continue
        ci = np.minimum(cols, Zs[i].shape[1] - 1)
        cj = np.minimum(cols, Zs[j].shape[1] - 1)
        Pi = body_vertices(scenario.vehicle, *Zs[i][:3, ci])
        Pj = body_vertices(scenario.vehicle, *Zs[j][:3, cj])
        out[(i, j)] = polygon_distance(Pi, Pj)
    return out


def pair_selection(scenario: Scenario, guides: dict[int, CarGuide], Zs: dict[int, np.ndarray],
                   margin: float | None) -> dict[PairKey, list[int]]:
    """Pairs/points with a car-car block: every candidate, or those the warm start puts within margin."""
    cand = pair_candidates(guides, Zs)
    if margin is None:
        return cand
    dist = pair_point_distances(scenario, Zs, cand)
    return {k: [c for c, dd in zip(cols, dist[k], strict=True) if dd < margin] for k, cols in cand.items()}


def build_pair_dual(scenario: Scenario, Zs: dict[int, np.ndarray], points: dict[PairKey, list[int]],
                    config: OptConfig) -> Problem:
    """Stage 5 for the trajectories Zs (numeric)."""
    from cr_opt.stages.obca import build_pair_dual_ws
    return build_pair_dual_ws(scenario, pose_lookup(Zs), points, config)


@dataclass
class JointInit:
    Z: dict[int, np.ndarray]
    U: dict[int, np.ndarray]
    static: dict[int, StaticDuals | None]
    pairs: PairDuals | None
    Ts: float


def build_joint(scenario: Scenario, guides: dict[int, CarGuide], config: OptConfig,
                static_points: dict[int, dict[int, list[int]]], pair_points: dict[PairKey, list[int]],
                init: JointInit) -> Problem:
    """Stage 6: every car, a shared Ts (one RL step) in Ts_bounds, static OBCA per car, car-car OBCA at
    ``pair_points``; each car starts from its own warm start."""
    nlp = NLP("joint")
    Ts = nlp.var("Ts", 1, 1, config.Ts_bounds[0], config.Ts_bounds[1], init.Ts)
    h = Ts / config.elements_per_step
    Zsym = {}
    for i, g in guides.items():
        car = add_car(nlp, scenario, g, config, h, f"c{i}")
        add_static_obca(nlp, f"c{i}", car.Z, scenario, static_points[i], config.d_min, init.static.get(i))
        Zsym[i] = car.Z
    add_pair_obca(nlp, pose_lookup(Zsym), pair_points, scenario, config.d_min, init.pairs)
    prob = nlp.build(config)
    for i in guides:
        prob.set_initial(f"c{i}Z", init.Z[i])
        prob.set_initial(f"c{i}U", init.U[i])
    return prob


def _bracket(t: np.ndarray, h: float, degree: int) -> list[int]:
    """The collocation columns just before and after each time t."""
    rd = radau(degree)
    j = np.floor(t / h + 1e-12).astype(int)
    s = t / h - j
    r = np.clip(np.searchsorted(rd.tau, s, side="right") - 1, 0, degree - 1)
    base = j * degree + r
    return sorted({int(c) for c in np.concatenate([base, base + 1])})


def dense_violations(scenario: Scenario, guides: dict[int, CarGuide], Z: dict[int, np.ndarray],
                     U: dict[int, np.ndarray], Ts: float, config: OptConfig,
                     pair_points: dict[PairKey, list[int]], static_points: dict[int, dict[int, list[int]]]):
    """Exact dense check of a joint solution: (new pair points, new static points, min pair clearance,
    min static clearance). A point is new if a sample near it is closer than d_min - 1e-3 and it has no
    block yet."""
    E, d = config.elements_per_step, config.degree
    h = Ts / E
    n = config.dense_check_points

    def bodies(i: int, t: np.ndarray) -> np.ndarray:  # evaluate() clips t to the horizon: the stay rule
        z = evaluate(Z[i], U[i], h, d, t)[0]
        return body_vertices(scenario.vehicle, z[0], z[1], z[2])

    def grid(last_col: int) -> np.ndarray:
        T = _column_time(last_col, h, d)
        return np.linspace(0.0, T, max(1, int(np.ceil(T / h - 1e-9))) * n + 1)

    thr = config.d_min - VIOLATION_TOL
    new_pairs: dict[PairKey, list[int]] = {}
    min_pair = np.inf
    for (i, j) in pair_candidates(guides, Z):
        ext = pair_extent(guides[i], guides[j], Z[i].shape[1] - 1, Z[j].shape[1] - 1)
        if ext < 1:
            continue
        t = grid(ext)
        dist = polygon_distance(bodies(i, t), bodies(j, t))
        min_pair = min(min_pair, float(dist.min()))
        bad = t[dist < thr]
        if len(bad):
            have = set(pair_points.get((i, j), []))
            add = [c for c in _bracket(bad, h, d) if c not in have and 1 <= c <= ext]
            if add:
                new_pairs[(i, j)] = add
    new_static: dict[int, dict[int, list[int]]] = {}
    min_static = np.inf
    for i in guides:
        t = grid(Z[i].shape[1] - 1)
        P = bodies(i, t)
        for m, o in enumerate(scenario.obstacles):
            dist = polygon_distance(P, np.asarray(o, float)[None])
            min_static = min(min_static, float(dist.min()))
            bad = t[dist < thr]
            if len(bad):
                have = set(static_points[i].get(m, []))
                add = [c for c in _bracket(bad, h, d) if c not in have and c < Z[i].shape[1]]
                if add:
                    new_static.setdefault(i, {})[m] = add
    return new_pairs, new_static, min_pair, min_static


def _column_time(c: int, h: float, degree: int) -> float:
    """Time of joint point c."""
    j, r = divmod(c, degree)
    return float(h * (j + radau(degree).tau[r])) if r else float(h * j)


def merge_points(a: dict, b: dict) -> dict:
    out = {k: list(v) for k, v in a.items()}
    for k, v in b.items():
        out[k] = sorted(set(out.get(k, [])) | set(v))
    return out
