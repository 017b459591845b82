"""One car's decision variables and constraints, shared by the guided, OBCA and joint stages."""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from cr_opt.collocation import dynamics_residuals, horizon, point_times, quadrature, step_element_lengths
from cr_opt.config import OptConfig
from cr_opt.guide import CarGuide
from cr_opt.model import NX, bicycle
from cr_opt.scenario import Scenario
from cr_opt.stages.nlp import INF, NLP


@dataclass
class CarVars:
    guide: CarGuide
    Z: ca.SX  # (5, N d + 1)
    U: ca.SX  # (2, N)
    N: int  # finite elements
    zname: str
    uname: str

    @property
    def last(self) -> int:
        return self.Z.shape[1] - 1


def running_cost(config: OptConfig) -> ca.Function:
    z, u = ca.SX.sym("z", NX), ca.SX.sym("u", 2)
    c = z[4] ** 2 + (z[3] * u[1]) ** 2 + u[0] ** 2  # delta^2 + v^2 omega^2 + a^2
    if config.cost == "paper":
        c = c + 1.0
    return ca.Function("c", [z, u], [c])


def _intersect(a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float]:
    lo, hi = max(a[0], b[0]), min(a[1], b[1])
    if lo > hi:  # an empty box makes IPOPT fail obscurely; keep it a point at the nearer edge
        lo = hi = min(max(a[0], b[0]), b[1])
    return lo, hi


def add_car(nlp: NLP, scenario: Scenario, guide: CarGuide, config: OptConfig, h, prefix: str,
            fixed_start: bool = True) -> CarVars:
    """Collocated states and inputs of one car with its bounds, start, strategy-guided and final
    constraints, and its running cost added to ``nlp.f``. ``h`` is the element length (number or symbol), or
    one per element (symbols: the joint stage's step times, one per grid step).

    ``fixed_start`` False: the start is only held to the squares of ``guide``'s first state, moving (a piece
    of a strategy). A guide that does not end its strategy (``guide.ends`` False, a piece of it) gets no final
    condition: the piece ends moving in its last squares."""
    final = guide.ends
    vp = scenario.vehicle
    d, E = config.degree, config.elements_per_step
    N = guide.K * E
    npts = N * d + 1
    lb = np.full((NX, npts), -INF)
    ub = np.full((NX, npts), INF)
    lb[0], ub[0] = scenario.bounds["x"]
    lb[1], ub[1] = scenario.bounds["y"]
    lb[3], ub[3] = vp.v
    lb[4], ub[4] = vp.delta
    if fixed_start:
        lb[:, 0] = ub[:, 0] = guide.z0
    for k in range(0 if not fixed_start else 1, guide.K + 1):  # rear axle in the back square at t = k Ts
        c = k * E * d
        sq = guide.back[k]
        lb[0, c], ub[0, c] = _intersect((lb[0, c], ub[0, c]), (sq[0], sq[1]))
        lb[1, c], ub[1, c] = _intersect((lb[1, c], ub[1, c]), (sq[2], sq[3]))
    ulb = np.tile(np.array([vp.a[0], vp.omega[0]])[:, None], (1, N))
    uub = np.tile(np.array([vp.a[1], vp.omega[1]])[:, None], (1, N))
    if N and final:
        box = guide.goal_back_cell if config.final == "paper" else guide.goal_back
        f = npts - 1
        if guide.arrived:
            lb[0, f], ub[0, f] = _intersect((lb[0, f], ub[0, f]), (box[0], box[1]))
            lb[1, f], ub[1, f] = _intersect((lb[1, f], ub[1, f]), (box[2], box[3]))
            if config.final == "paper":
                tol = config.final_heading_tol - 1e-6  # strictly inside: a check at the bound must not flip
                lb[2, f], ub[2, f] = guide.goal_psi - tol, guide.goal_psi + tol
            elif config.final_heading_fixed:
                lb[2, f] = ub[2, f] = guide.goal_psi
        lb[3:, f] = ub[3:, f] = 0.0  # at rest
        ulb[:, -1] = uub[:, -1] = 0.0  # and the inputs are zero on the last element
    zn, un = f"{prefix}Z", f"{prefix}U"
    Z = nlp.var(zn, NX, npts, lb, ub)
    U = nlp.var(un, 2, N, ulb, uub)
    fdyn = bicycle(vp.wheelbase)
    nlp.subject_to(dynamics_residuals(Z, U, h, fdyn, d), name=f"{prefix}dyn")
    wb = vp.wheelbase
    if guide.K:  # front axle in the front square at t = k Ts
        k0 = 1 if fixed_start else 0
        cols = [k * E * d for k in range(k0, guide.K + 1)]
        sq = np.array(guide.front[k0:])
        nlp.subject_to(Z[0, cols] + wb * ca.cos(Z[2, cols]), sq[:, 0], sq[:, 1], name=f"{prefix}front_x")
        nlp.subject_to(Z[1, cols] + wb * ca.sin(Z[2, cols]), sq[:, 2], sq[:, 3], name=f"{prefix}front_y")
    if N:
        nlp.f = nlp.f + quadrature(Z, U, h, running_cost(config), d)
        if config.cost == "authors":
            nlp.f = nlp.f + horizon(h, N) ** 2
    return CarVars(guide, Z, U, N, zn, un)


def car_times(guide: CarGuide, config: OptConfig, Ts) -> np.ndarray:
    """Times of the car's collocation columns (``Ts``: one step time, or one per grid step)."""
    return point_times(guide.K * config.elements_per_step, config.degree,
                       step_element_lengths(Ts, guide.K, config.elements_per_step))
