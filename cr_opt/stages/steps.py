"""Which grid step of a strategy no car body can drive: each step of one car alone, as slowly as allowed.

A step k -> k+1 is a small OCP: one car, ``elements_per_step`` elements at the slowest step time
(``Ts_bounds[1]``), from anywhere in the step's start squares (moving; the strategy's start is fixed for
k = 0) to its end squares (at rest in the goal region for the last step), under the speed, steering and
rate limits. Without obstacles it says whether the kinematics allow the step at all; with them, the
distance bounds are elastic (``soft`` penalty) and the smallest slack says how close to an obstacle the
body must come. Every other step of the strategy can only make a step harder, so a step that fails here
cannot be driven in any solution: the solve stops early and names it, instead of spending minutes in the
later stages.

IPOPT's verdicts are local, both ways: a step reported drivable is not proven to be, and an elastic solve
can settle in a path that cuts a little into a wall where another path would clear it (seen on a generated
lot: 0.21 m from both starts tried, and the full problem then drove the step at Ts = 9.8 s). So a step is
called undrivable only when the kinematics refuse it or the body must cut deeper than ``step_check``
metres (0.25 by default) into an obstacle from every start tried; a shallower cut is reported as doubtful
and the solve goes on.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace

import numpy as np

from cr_opt.collocation import states_at
from cr_opt.config import OptConfig
from cr_opt.guide import CarGuide, guide_piece
from cr_opt.scenario import Pose2, Scenario
from cr_opt.stages.car import add_car
from cr_opt.stages.nlp import NLP, Problem, Solution
from cr_opt.stages.obca import (
    Points,
    add_static_obca,
    build_static_dual_ws,
    merge_points,
    static_distances,
    static_duals_from,
    static_selection,
)
from cr_opt.stages.single import bezier_states, guess_inputs, prefix

SOFT = 100.0  # elastic penalty of the step problems (per metre of slack)
INFEASIBLE = ("Infeasible_Problem_Detected",)  # IPOPT's (local) claim of no feasible point
MOVES = {1: "forward", -1: "backward", 0: "stop"}


@dataclass
class StepVerdict:
    car: int
    step: int  # the transition step - 1 -> step (1-based, as in the strategies file)
    drivable: bool | None  # None: the solver did not settle it (e.g. its iteration limit)
    reason: str = ""
    slack: float = 0.0  # how far (m) the body must come inside d_min of an obstacle
    Z: np.ndarray | None = field(default=None, repr=False)  # the step's columns at the slowest step time

    def to_dict(self) -> dict:
        return {"car": self.car, "step": self.step, "reason": self.reason}


def step_guide(guide: CarGuide, k: int) -> CarGuide:
    """The piece of ``guide`` from state k to state k + 1."""
    return guide_piece(guide, k, k + 1)


def build_step(scenario: Scenario, guide: CarGuide, config: OptConfig, k: int, obstacles: bool,
               Z0: np.ndarray | None = None, z0: np.ndarray | None = None, soft: float = SOFT,
               k1: int | None = None, points: Points | None = None) -> Problem:
    """The OCP of step k -> k + 1 of one car alone at the slowest step time (see the module doc), from
    ``Z0`` (the step's columns at that step time) or else the Bezier guess. ``z0`` (a full state) fixes
    where the step starts and makes it end at rest, ``k1`` makes it the steps k -> k1 (``chain``); ``soft``
    0 makes the distance bounds hard; ``points`` are the static blocks (default: those near ``Z0``)."""
    cfg = replace(config, Ts_bar=config.Ts_bounds[1])
    sub = step_guide(guide, k) if z0 is None else guide_piece(guide, k, k + 1 if k1 is None else k1, z0=z0)
    nlp = NLP(f"step_{guide.id}_{k + 1}")
    h = cfg.Ts_bar / cfg.elements_per_step
    car = add_car(nlp, scenario, sub, cfg, h, prefix(guide), fixed_start=k == 0 or z0 is not None)
    if z0 is not None and not sub.ends:  # the next piece starts here; at rest, it can turn the wheels first
        nlp.subject_to(car.Z[3, -1], 0.0, 0.0, name=f"{prefix(guide)}rest")
    if Z0 is None:
        Z0 = bezier_states(scenario, sub, cfg)
    if obstacles and scenario.obstacles:
        pts = piece_points(scenario, Z0, cfg) if points is None else points
        # the duals start fitted to the start path, as in the OBCA stage: from the default duals the distance
        # bounds of a clear path read as deep cuts (a straight reverse 0.35 m from a wall: "3.6 m into it")
        ws = build_static_dual_ws(scenario, Z0, pts, cfg).solve() if any(pts.values()) else None
        init = static_duals_from(ws, "", pts) if ws is not None and ws.success else None
        add_static_obca(nlp, prefix(guide), lambda us: states_at(car.Z, us, cfg.degree), scenario, pts,
                        cfg.d_min + cfg.clearance_margin, init, cfg.dual_reg, max(cfg.dual_norm_min, 0.5), soft,
                        cfg.interval_gap)
    prob = nlp.build(cfg)
    prob.set_initial(car.zname, Z0)
    prob.set_initial(car.uname, guess_inputs(Z0, cfg, h))
    return prob


def piece_points(scenario: Scenario, Z: np.ndarray, config: OptConfig) -> Points:
    """The static blocks of a step problem: the obstacles within 1 m (or ``obstacle_margin``) of ``Z``."""
    return static_selection(scenario, Z, config.degree, max(config.obstacle_margin or 0.0, 1.0))


def _cells(p: Pose2) -> str:
    return f"front {list(p.front)} back {list(p.back)}"


def verdict(sol: Solution, scenario: Scenario, guide: CarGuide, states: list[Pose2], k: int,
            config: OptConfig) -> StepVerdict:
    slk = [float(np.max(v)) for name, v in sol.values.items() if "slk" in name and v.size]
    slack = max(slk, default=0.0)
    move = (f"{MOVES[guide.directions[k]]} from {_cells(states[k])} to {_cells(states[k + 1])}")
    slow = f"even alone at the slowest step time ({config.Ts_bounds[1]:g} s)"
    if sol.status in INFEASIBLE:  # the elastic obstacles are always satisfiable: the kinematics are at fault
        return StepVerdict(guide.id, k + 1, False, f"{move}: cannot be driven {slow}: the speed, steering and "
                           f"rate limits do not allow it inside the strategy's squares ({sol.status})", slack)
    if not sol.success:
        return StepVerdict(guide.id, k + 1, None, f"{move}: not settled ({sol.status})", slack)
    if slack > config.clearance_margin / 2:
        gap = config.d_min + config.clearance_margin - slack
        worst = max(((float(np.max(v)), name) for name, v in sol.values.items() if "slk" in name and v.size),
                    default=(0.0, ""))[1]
        m = re.search(r"obs(\d+)_", worst)
        where = ""
        if m:
            o = np.asarray(scenario.obstacles[int(m.group(1))])
            where = (f" {m.group(1)} (x {o[:, 0].min():.1f}-{o[:, 0].max():.1f} m, y {o[:, 1].min():.1f}-"
                     f"{o[:, 1].max():.1f} m)")
        how = (f"cut {-gap:.2f} m into obstacle{where}" if gap < 0 else
               f"come within {gap:.2f} m of obstacle{where}, below d_min {config.d_min:g} m")
        if -gap > config.step_check:
            return StepVerdict(guide.id, k + 1, False, f"{move}: cannot be driven {slow}: the body must {how}", slack)
        return StepVerdict(guide.id, k + 1, None, f"{move}: doubtful: {slow} the solver's best path makes the body "
                           f"{how}", slack)
    return StepVerdict(guide.id, k + 1, True, slack=slack)


def check_steps(scenario: Scenario, guide: CarGuide, states: list[Pose2], config: OptConfig, obstacles: bool,
                Z: np.ndarray | None = None, Ts: float | None = None, on_solve=None) -> list[StepVerdict]:
    """Every moving step of one car, alone; ``on_solve(sol, step)`` sees each solve (for the stage table).
    A step found undrivable from the Bezier guess is tried again from the car's trajectory ``Z`` (state
    matrix at step time ``Ts``) where one is given: IPOPT's verdict is local, and either start may find
    the way."""
    from cr_opt.solve import retimed  # the one retiming rule (solve imports this module)

    E, d = config.elements_per_step, config.degree
    out = []
    for k in range(guide.K):
        if guide.directions[k] == 0:
            continue  # a stop is drivable: stand still
        starts = [None]
        if Z is not None and Ts is not None:
            piece = Z[:, k * E * d:(k + 1) * E * d + 1]
            starts.append(retimed(piece, np.zeros((2, E)), Ts / config.Ts_bounds[1])[0])
        for Z0 in starts:
            sol = build_step(scenario, guide, config, k, obstacles, Z0).solve()
            if on_solve is not None:
                on_solve(sol, k + 1)
            v = verdict(sol, scenario, guide, states, k, config)
            if sol.success:
                v.Z = sol.values[f"{prefix(guide)}Z"]
            if v.drivable is not False:
                break
        out.append(v)
    return out


def stitch(scenario: Scenario, guide: CarGuide, verdicts: list[StepVerdict], config: OptConfig) -> np.ndarray | None:
    """The car's whole state matrix at the slowest step time, made of the step check's solutions (the
    Bezier guess on standing steps): a warm start in which each step is one the car can drive alone, where
    the guided path may cut a wall. The pieces need not meet at the step boundaries (a boundary column
    holds the later step's start). None unless every moving step has a converged solve that is not ruled
    undrivable (a doubtful step's path still helps)."""
    moving = [k for k in range(guide.K) if guide.directions[k] != 0]
    by_step = {v.step - 1: v for v in verdicts}
    if any(k not in by_step or by_step[k].drivable is False or by_step[k].Z is None for k in moving):
        return None
    cfg = replace(config, Ts_bar=config.Ts_bounds[1])
    Z = bezier_states(scenario, guide, cfg)
    span = config.elements_per_step * config.degree
    for k in moving:
        Z[:, k * span:(k + 1) * span + 1] = by_step[k].Z
    return Z


def clear_of_obstacles(scenario: Scenario, Z: np.ndarray, config: OptConfig) -> bool:
    """Whether the body along Z keeps d_min from every obstacle, at ``dense_check_points`` samples per element."""
    if not scenario.obstacles:
        return True
    N = (Z.shape[1] - 1) // config.degree
    us = np.linspace(0.0, N, N * config.dense_check_points + 1)
    return bool(static_distances(scenario, Z, us, config.degree).min() >= config.d_min)


MAX_CHAIN_PIECE = 4  # grid steps: the longest piece chain solves at once when a step fails from the last's end
CHAIN_CHECKS = 3  # solves of a piece, each with the blocks near the last solution added


def chain(scenario: Scenario, guide: CarGuide, verdicts: list[StepVerdict], config: OptConfig,
          on_solve=None) -> tuple[np.ndarray, np.ndarray] | None:
    """The car's whole trajectory at the slowest step time, its steps solved alone one after the other, each
    from the state where the one before ended, at rest, and with hard distance bounds; each starts from the
    step check's solution (the Bezier guess on standing steps). Unlike ``stitch``, the pieces meet and keep
    clear of the obstacles they were given: a start for the car's OBCA retries that is feasible up to the
    points the exact check may add. Where a step fails from where the last one ended (seen: the last step,
    which must stop in the goal, after a step that ended in its squares' far corner), it is solved again
    together with the steps before it, from where they started, up to ``MAX_CHAIN_PIECE`` steps at once.
    ``(Z, U)``, or None where even that fails. ``on_solve(sol, step)`` sees each solve (its last step)."""
    by_step = {v.step - 1: v for v in verdicts}
    span = config.elements_per_step * config.degree
    cfg = replace(config, Ts_bar=config.Ts_bounds[1])

    def guess(k: int) -> np.ndarray:  # step k's columns: the step check's solution, or the Bezier guess
        v = by_step.get(k)
        return v.Z if v is not None and v.Z is not None else bezier_states(scenario, step_guide(guide, k), cfg)

    pieces: list[tuple[int, np.ndarray, np.ndarray]] = []  # (first step, Z, U), in order; each ends at rest
    for k in range(guide.K):
        merged: list[tuple[int, np.ndarray, np.ndarray]] = []  # pieces taken back, to solve again with step k
        while True:
            k0 = merged[0][0] if merged else k
            start = merged[0][1][:, 0] if merged else (pieces[-1][1][:, -1] if pieces else np.asarray(guide.z0, float))
            Z0 = np.hstack([*[Z[:, :-1] for _, Z, _ in merged], guess(k)])
            Z0[:, 0] = start
            # the blocks near each solution too: it may leave its start's (seen: 0.5 m into a wall that was not
            # near the start)
            pts = piece_points(scenario, Z0, cfg)
            for _ in range(CHAIN_CHECKS):
                sol = build_step(scenario, guide, config, k0, True, Z0, z0=start, soft=0.0, k1=k + 1,
                                 points=pts).solve()
                if on_solve is not None:
                    on_solve(sol, k + 1)
                if not sol.success:
                    break
                Z0 = sol.values[f"{prefix(guide)}Z"]
                more = merge_points(pts, piece_points(scenario, Z0, cfg))
                # near obstacles it was not given is no fault where it keeps clear of them (seen: a 4-step
                # piece that solved three times, nearer new walls each time, and the car's chain was lost)
                if more == pts or clear_of_obstacles(scenario, Z0, config):
                    break
                pts = more
            else:
                sol.success = False  # still near obstacles it was not given
            if sol.success:
                pieces.append((k0, sol.values[f"{prefix(guide)}Z"], sol.values[f"{prefix(guide)}U"]))
                break
            if not pieces or k + 1 - pieces[-1][0] > MAX_CHAIN_PIECE:
                return None
            merged.insert(0, pieces.pop())
    if not pieces:
        return None
    Z = np.hstack([pieces[0][1], *[p[1][:, 1:] for p in pieces[1:]]])
    U = np.hstack([p[2] for p in pieces])
    assert Z.shape[1] == guide.K * span + 1
    return Z, U
