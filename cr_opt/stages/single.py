"""Single-car stages: the Bezier guess (1), the strategy-guided OCP (2) and the OBCA OCP (4).

Each ``build_*`` makes a :class:`~cr_opt.stages.nlp.Problem` from data with its initial guess set;
solving is ``problem.solve()``. The RL step lasts the fixed Ts_bar here; the joint stage frees it, and with
one step time per grid step (``step_time: per_step``) so does the OBCA stage, per step (``free_steps``).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from cr_opt.bezier import bezier_guess
from cr_opt.collocation import element_lengths, states_at, step_element_lengths
from cr_opt.config import OptConfig
from cr_opt.guide import CarGuide
from cr_opt.scenario import Scenario
from cr_opt.stages.car import add_car, car_times
from cr_opt.stages.halfplanes import add_static_halfplanes, halfplane_rows
from cr_opt.stages.nlp import NLP, Problem
from cr_opt.stages.obca import PairDuals, Points, StaticDuals, add_pair_obca, add_static_obca
from cr_opt.stages.reach import add_reach


def prefix(guide: CarGuide) -> str:
    """Block-name prefix of a car, the same in every stage, so that blocks carry over between them."""
    return f"c{guide.id}"


def bezier_states(scenario: Scenario, guide: CarGuide, config: OptConfig, t: np.ndarray | None = None,
                  Ts: float | None = None) -> np.ndarray:
    """Stage 1: the Bezier guess (5, len(t)), at the collocation points when t is None."""
    Ts = config.Ts_bar if Ts is None else Ts
    if t is None:
        t = car_times(guide, config, Ts)
    vp = scenario.vehicle
    return bezier_guess(guide.nominal, guide.directions, Ts, t, vp.wheelbase, vp.delta[1])


def guess_inputs(Z: np.ndarray, config: OptConfig, h: float) -> np.ndarray:
    """Element-wise inputs from finite differences of v and delta over each element."""
    d = config.degree
    N = (Z.shape[1] - 1) // d
    if N == 0:
        return np.zeros((2, 0))
    ends = Z[3:5, d::d] - Z[3:5, 0:-1:d]
    U = ends / h
    U[:, -1] = 0.0
    return U


def build_guided(scenario: Scenario, guide: CarGuide, config: OptConfig, Z0: np.ndarray,
                 U0: np.ndarray | None = None) -> Problem:
    """Stage 2: the single-car strategy-guided OCP with Ts = Ts_bar, warm-started at (Z0, U0)."""
    nlp = NLP(f"guided_{guide.id}")
    h = config.Ts_bar / config.elements_per_step
    car = add_car(nlp, scenario, guide, config, h, prefix(guide))
    prob = nlp.build(config)
    prob.set_initial(car.zname, Z0)
    prob.set_initial(car.uname, guess_inputs(Z0, config, h) if U0 is None else U0)
    return prob


def build_obca(scenario: Scenario, guide: CarGuide, config: OptConfig, Z0: np.ndarray, U0: np.ndarray,
               points: dict[int, list[float]], duals: StaticDuals | None, others: dict[int, np.ndarray] | None = None,
               pair_points: Points | None = None, pair_duals: PairDuals | None = None,
               pair_soft: float = 0.0, step_times=None, free_steps: bool = False,
               clear: np.ndarray | None = None, reach: np.ndarray | None = None) -> Problem:
    """Stage 4: stage 2 plus OBCA against the static obstacles at ``points``, warm-started from the guided
    trajectory and the H-OBCA duals. With ``others`` (car id -> its fixed state matrix at the same step
    time) the car also keeps clear of those cars, at ``pair_points`` (keys (i, j, tag), one of i, j this
    car): the sequential stage, where each car drives around the ones solved before it; ``pair_soft`` > 0
    makes those car-car bounds elastic with that penalty. ``step_times`` (one per grid step, or one for all;
    default Ts_bar) fix how long each step lasts; with ``free_steps`` they are variables in Ts_bounds
    (``{prefix}T``) that start there, the single-car form of one step time per grid step: a slow step
    (reversing out of a slot) no longer forces its pace on the car's other steps. ``config.obca_form`` other
    than "obca" makes the static blocks half-planes (``cr_opt.stages.halfplanes``; ``duals`` unused), their
    directions from Z0, or from ``clear`` where Z0's body is inside an obstacle. ``reach`` (per column of Z0, m;
    ``cr_opt.stages.reach``) bounds how far the body may move from Z0: not into an obstacle without blocks."""
    nlp = NLP(f"obca_{guide.id}")
    E = config.elements_per_step
    T0 = np.full(guide.K, config.Ts_bar) if step_times is None else element_lengths(step_times, guide.K)
    h = step_element_lengths(T0, guide.K, E) if step_times is not None else config.Ts_bar / E
    if free_steps and guide.K:
        T = nlp.var(f"{prefix(guide)}T", 1, guide.K, config.Ts_bounds[0], config.Ts_bounds[1], T0[None, :])
        h = step_element_lengths(T, guide.K, E)
    car = add_car(nlp, scenario, guide, config, h, prefix(guide))
    d = config.d_min + config.clearance_margin

    def at(us):
        return states_at(car.Z, us, config.degree)

    if config.obca_form == "obca":
        add_static_obca(nlp, prefix(guide), at, scenario, points, d, duals, config.dual_reg, config.dual_norm_min,
                        config.soft_obca, config.interval_gap)
    else:  # directions (free in their normal cones, or fixed) from the start path
        add_static_halfplanes(nlp, prefix(guide), at, scenario, points, d,
                              halfplane_rows(scenario, Z0, points, config.degree, config.obca_form == "halfplane",
                                             config.halfplane_corners, clear, config.interval_gap))
    if others:
        fixed = {j: ca.DM(Z) for j, Z in others.items()}

        def pose_at(j: int, us):
            return states_at(car.Z if j == guide.id else fixed[j], us, config.degree)

        add_pair_obca(nlp, pose_at, pair_points or {}, scenario, d, pair_duals, config.dual_reg, config.dual_norm_min,
                      pair_soft, config.interval_gap)
    meta = {}
    if reach is not None:
        meta["reach"] = add_reach(nlp, car.Z, Z0, reach, scenario.vehicle, f"{prefix(guide)}reach")
    prob = nlp.build(config, slow=config.obca_slow_iteration)
    prob.meta = meta
    prob.set_initial(car.zname, Z0)
    prob.set_initial(car.uname, U0)
    return prob
