"""How far a single-car OBCA solve may move the body: a trust region sized by the obstacles it does not model.

The OBCA stages model only the obstacles near their warm start (``obstacle_margin``); a solve with free step
times can drive the body straight through one it was not given (seen on a generated lot: 1.7 m into a wall
under the aisle), and the re-solve from inside that wall then fails. Here every collocation column gets a
reach: the start body's distance to the nearest obstacle that has no block at that column, less the clearance
asked. Every body point moves at most |d centre| + rho |d psi| (rho: the body's half-diagonal; a rotation by
d psi moves a point at radius r by at most r |d psi|), so a solve that keeps that bound under its reach cannot
come closer than the clearance to an obstacle that it does not model, at its columns. A solve that ends on
the bound is solved again from its solution with the obstacles near that solution (``reach_active``).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from cr_opt.collocation import column_u
from cr_opt.scenario import Scenario, VehicleParams
from cr_opt.stages.nlp import NLP, Solution
from cr_opt.stages.obca import Points, static_distances, ukey

REACH_MAX = 5.0  # m: a column farther than this from every unmodelled obstacle gets no bound
REACH_MIN = 0.05  # m: the least reach a column keeps (its nearest unmodelled obstacle is about at the clearance)
ACTIVE = 0.02  # m: a solution within this of its reach ends on the bound
SMOOTH = 1e-6  # m^2 (rad^2): keeps the norms differentiable at zero displacement


def body_centre(params: VehicleParams) -> tuple[float, float, float]:
    """(centre x, centre y) of the body box in the rear-axle frame, and its half-diagonal."""
    x0, x1, y0, y1 = params.body_box()
    return (x0 + x1) / 2, (y0 + y1) / 2, float(np.hypot((x1 - x0) / 2, (y1 - y0) / 2))


def reach_radii(scenario: Scenario, Z0: np.ndarray, points: Points, degree: int, clearance: float) -> np.ndarray:
    """Per column of ``Z0``: the distance of its body to the nearest obstacle without a block at that column,
    less ``clearance`` (at least REACH_MIN; inf where it is above REACH_MAX or no obstacle is unmodelled)."""
    N = (Z0.shape[1] - 1) // degree
    us = column_u(N, degree)
    M = len(scenario.obstacles)
    out = np.full(len(us), np.inf)
    if M == 0:
        return out
    modelled = np.zeros((M, len(us)), bool)
    col = {ukey(u): c for c, u in enumerate(us)}
    for key, pts in points.items():
        for u in pts:
            c = col.get(ukey(u))
            if c is not None:
                modelled[key[0], c] = True
    D = np.where(modelled, np.inf, static_distances(scenario, Z0, us, degree))
    r = np.maximum(D.min(axis=0) - clearance, REACH_MIN)
    return np.where(r > REACH_MAX, np.inf, r)


def _displacement(Z, Z0: np.ndarray, cols: np.ndarray, params: VehicleParams):
    """The bound |d centre| + rho |d psi| on how far the body moved, at ``cols`` (SX for a symbolic Z)."""
    cx, cy, rho = body_centre(params)
    idx = [int(c) for c in cols]
    x, y, psi = Z[0, idx], Z[1, idx], Z[2, idx]
    x0, y0, p0 = (np.asarray(Z0[k, idx], float).ravel() for k in range(3))

    def centre(x, y, psi, cos, sin):
        return x + cx * cos(psi) - cy * sin(psi), y + cx * sin(psi) + cy * cos(psi)

    if isinstance(Z, np.ndarray):
        qx, qy = centre(x, y, psi, np.cos, np.sin)
        sqrt = np.sqrt
    else:
        qx, qy = centre(x, y, psi, ca.cos, ca.sin)
        sqrt = ca.sqrt
    q0x, q0y = centre(x0, y0, p0, np.cos, np.sin)
    dx, dy, dp = qx - q0x.reshape(1, -1), qy - q0y.reshape(1, -1), psi - p0.reshape(1, -1)
    return sqrt(dx ** 2 + dy ** 2 + SMOOTH) + rho * sqrt(dp ** 2 + SMOOTH)


def add_reach(nlp: NLP, Z: ca.SX, Z0: np.ndarray, radii: np.ndarray, params: VehicleParams, name: str) -> dict:
    """Keep the body at every column with a finite radius within it of where Z0 has it. Returns what
    ``reach_active`` needs (for the solution's ``meta``)."""
    cols = np.nonzero(np.isfinite(radii))[0]
    if len(cols):
        nlp.subject_to(_displacement(Z, Z0, cols, params), -np.inf, radii[cols] + 2 * np.sqrt(SMOOTH), name=name)
    return {"Z0": np.asarray(Z0, float)[:3].copy(), "cols": cols, "radii": radii[cols]}


def reach_active(sol: Solution, zname: str, params: VehicleParams) -> bool:
    """Whether the solution ends on its reach bound at some column (then unmodelled obstacles may lie just
    beyond it: solve again from there)."""
    info = sol.meta.get("reach")
    if not info or not len(info["cols"]) or zname not in sol.values:
        return False
    moved = _displacement(np.asarray(sol.values[zname], float), info["Z0"], info["cols"], params).ravel()
    return bool(np.any(moved >= info["radii"] - ACTIVE))
