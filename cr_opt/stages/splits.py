"""Intervals that read a clear start as infeasible, split into single points (``OptConfig.interval_split``).

An interval's two ends share one separating direction (``cr_opt.stages.obca.intervals``). Where the body
slides past an obstacle's corner the closest feature changes between the ends, and no single direction
clears both, though each end alone is clear: the problem then starts infeasible at a clear warm start
(measured on a tuning lot: 0.15 m short at blocks whose exact clearance was 0.059 m or more, and IPOPT
ended in restoration). Such an interval's points move to a solo block (key ending in ``SOLO``), where each
point has its own direction; every other interval stays, with the clearance it keeps between its points.
A split is for good: the points stay solo in every later problem of the car.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from cr_opt.collocation import states_at
from cr_opt.geometry import body_polygons as body_vertices
from cr_opt.geometry import separating_normals
from cr_opt.scenario import Scenario
from cr_opt.stages.halfplanes import gaps_along, shared_direction
from cr_opt.stages.obca import SOLO, Points, block_gap, intervals, ukey

SPLIT_TOL = 0.02  # m: an interval is split where its best shared direction falls this far short of its ends


def unclear_intervals(scenario: Scenario, Z: np.ndarray, points: Points, degree: int, bound: float,
                      max_gap: float | None, tol: float = SPLIT_TOL) -> Points:
    """Block key -> the points of its intervals whose ends are both clear of the obstacle at the trajectory
    Z but that no shared direction clears within ``tol`` of what its ends clear (capped at ``bound``): the
    intervals that read a (nearly) clear start as infeasible. An interval with an end inside the obstacle
    stays: there the shared direction is what keeps the body clear between its points once the solver has
    pushed it out."""
    out: Points = {}
    for key, us in points.items():
        ia, ib, _ = intervals(list(us), block_gap(key, max_gap))
        if not ia:
            continue
        W = np.asarray(scenario.obstacles[key[0]], float)
        z = np.asarray(states_at(ca.DM(Z), list(us), degree))
        P = body_vertices(scenario.vehicle, z[0], z[1], z[2])  # (n, 4, 2)
        own = separating_normals(P, W[None])
        exact = gaps_along(P, own[:, None, :], W)[:, 0]  # the signed distance of each point
        n = shared_direction(P[ia], P[ib], own[ia], own[ib], W)[:, None, :]
        shared = np.minimum(gaps_along(P[ia], n, W), gaps_along(P[ib], n, W))[:, 0]
        ends = np.minimum(exact[ia], exact[ib])
        bad = (ends > 0) & (shared < np.minimum(ends, bound) - tol)
        if bad.any():
            out[key] = sorted({ukey(us[k]) for r in np.nonzero(bad)[0] for k in (ia[r], ib[r])})
    return out


def split_points(points: Points, moved: Points) -> Points:
    """``points`` with each block's ``moved`` points in its solo block (created, or grown)."""
    out = {k: list(v) for k, v in points.items()}
    for key, us in moved.items():
        gone = set(us)
        rest = [u for u in out[key] if ukey(u) not in gone]
        if rest:
            out[key] = rest
        else:
            del out[key]
        solo = (*key, SOLO)
        out[solo] = sorted({ukey(u) for u in out.get(solo, [])} | gone)
    return out


def changed_blocks(before: Points, after: Points) -> Points:
    """The blocks of ``after`` whose points differ from ``before``'s (their duals need a new warm start)."""
    return {k: us for k, us in after.items() if list(before.get(k, [])) != list(us)}
