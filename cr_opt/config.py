"""Every option of the trajectory optimisation, in one typed dataclass.

``conf/opt/default.yaml`` mirrors the defaults field by field, so Hydra can compose it (``opt=default``) and
hand the mapping to :meth:`OptConfig.from_dict`.
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass, field, fields
from typing import Any

COSTS = ("paper", "authors")
FINALS = ("paper", "authors")
STEP_TIMES = ("shared", "per_step")
STATIC_FORMS = ("obca", "halfplane", "halfplane_fixed")
LINEAR_SOLVERS = ("mumps", "spral")  # what the casadi wheel ships; HSL is absent (and probing it can crash)
MU_STRATEGIES = ("adaptive", "monotone")
HESSIANS = ("exact", "limited-memory")


_EXPONENT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def _yaml_number(v: Any) -> Any:
    """A number written like 1e-2, which YAML 1.1 (PyYAML) reads as a string, as the float it means."""
    return float(v) if isinstance(v, str) and _EXPONENT.fullmatch(v.strip()) else v


class OptConfigError(ValueError):
    """A bad option. The message names the field."""

    def __init__(self, field: str, problem: str):
        self.field = field
        super().__init__(f"opt config: {field}: {problem}")


@dataclass
class OptConfig:
    """Options of the progressive NLPs.

    Discretisation: Radau collocation of ``degree`` on ``elements_per_step`` finite elements per RL step;
    ``Ts_bar`` is the fixed RL-step duration of the single-car stages and the initial guess of the shared
    ``Ts`` of the joint stage, which is bounded to ``Ts_bounds``. A car whose guided stage fails at Ts_bar
    (a grid step it cannot drive in Ts_bar, e.g. a diagonal move out of a slot) is retried with Ts_bar
    times each ``guided_retry`` factor; its single-car stages then keep that step time. A car whose OBCA
    stage fails (the obstacles leave too little room for the step time) is retried the same way with the
    longer factors it has not tried (``obca_retry``), from its guided path driven slower; once the step check
    has found each of its steps drivable alone, from those steps' solutions instead, and last at the
    slowest step time ``Ts_bounds[1]``, at which they were found drivable; with ``step_chain`` (and per-step
    times) once, from those steps solved one after the other, at that slowest time. The joint stage
    starts from the longest such step time with every car's warm start rescaled to it. ``step_time``
    ``"shared"`` frees that one Ts (the paper); ``"per_step"`` gives each grid step its own time T_k, in
    Ts_bounds and shared by every car at that step, so the cars stay synchronised at the step boundaries as
    the strategies require, while a slow step (a car reversing out of a slot) no longer slows every other.

    Cost ``"paper"``: the stage cost c = delta^2 + v^2 omega^2 + a^2 + 1 integrated over each car's horizon.
    The paper writes the first term as "psi^2"; it is the steering angle delta^2 (the authors' code
    penalises delta, and a heading penalty would depend on the arbitrary angle origin). ``"authors"``: the
    integral of a^2 + v^2 omega^2 + delta^2 plus, per car, (its total time Ts K_i)^2.

    Final condition ``"paper"`` (the paper's Table 1): the rear axle in the (unshrunk) goal back cell, the
    heading within +-pi/10 of the goal heading, and v = delta = 0; Table 1's text adds that the inputs are
    zero too, so a = omega = 0 on the last finite element (inputs are held per element, so the car stands
    still during it). ``"authors"``: the rear and front axles in the shrunk goal squares, v = delta = 0,
    a = omega = 0 on the last element, and with ``final_heading_fixed`` the goal heading exactly.

    Car-car constraints of the joint stage: a pair (i, j) at a collocation point gets its block only where
    the warm start puts the two bodies within ``pair_margin`` metres (None: every pair and point). With
    ``active_set`` the solution is then checked exactly on a dense grid, violated pairs/points are added
    and the problem re-solved, at most ``active_set_rounds`` times (a violation adds blocks at the midpoints
    between the collocation columns of its element; elements where the warm start comes within
    ``tight_margin`` of d_min get them from the start). The NLPs require ``d_min + clearance_margin`` at
    their points. Consecutive block points less than 0.6 element apart are joined into intervals whose two
    ends share one separating direction, which keeps the clearance between the points (see
    ``cr_opt.stages.obca.intervals``); the exact check is then usually clean after the first solve.
    ``obstacle_margin`` prunes the static obstacles the same way (None: every obstacle at every point).
    """

    degree: int = 5
    elements_per_step: int = 5
    Ts_bar: float = 3.0
    Ts_bounds: tuple[float, float] = (0.5, 10.0)
    step_time: str = "per_step"  # "per_step": one time per grid step, shared by the cars | "shared": the paper's Ts
    guided_retry: tuple[float, ...] = (1.5, 2.0)  # Ts_bar factors (within Ts_bounds) for a failed guided car
    shrink: float = 0.5
    d_min: float = 0.05
    clearance_margin: float = 0.01  # the NLPs ask d_min + this at their points: room for dips between them
    tight_margin: float = 0.1  # m, where a warm start is within d_min + this, blocks also sit between columns
    refine_points: int = 16  # uniform block points per element that the exact check finds violated
    cost: str = "paper"
    final: str = "paper"
    final_heading_tol: float = math.pi / 10
    final_heading_fixed: bool = False
    linear_solver: str = "mumps"
    mu_strategy: str = "adaptive"
    tol: float = 1e-2  # the authors' value; 4-car joint 132 it against 254 at 1e-3, same verification
    constr_viol_tol: float = 1e-4
    # the joint stage's exact-check re-solves start from the last round's primal-dual point; there IPOPT's
    # adaptive mu fell to 1e-10 at once and crept (60 steps of alpha ~1e-5): a floor on mu (None: IPOPT's)
    warm_mu_min: float | None = 1e-6
    max_iter: int = 1000
    # MUMPS's workspace, in percent above its own estimate. IPOPT's default, 1000, allocates 11x the estimate at
    # every factorisation: 17 % of a joint solve's time was the system time of zeroing it. IPOPT doubles the
    # value and refactorises when MUMPS reports too little, so a small one is safe
    mumps_mem_percent: int = 20
    pair_margin: float | None = 1.5
    active_set: bool = True
    joint_multipliers: bool = False  # start the joint stage from the OBCA stages' multipliers too
    obca_retry: bool = True  # retry a car whose OBCA stage fails with the guided_retry steps it has not tried
    # once the step check found every step drivable alone: solve the steps one after the other, each from where
    # the one before ended, with hard distance bounds, and start the car's retries there (stages.steps.chain)
    step_chain: bool = True
    dual_reg: float = 0.0  # weight of ||duals||^2 in the OCP objectives (unique OBCA duals)
    soft_obca: float = 0.0  # > 0: the single-car OBCA stages' distance bounds are elastic, with this penalty
    soft_joint: float = 0.0  # > 0: the joint stage's distance bounds are elastic, with this penalty
    dual_norm_min: float = 0.9  # lower bound on ||A' lambda|| and ||s|| in the OCPs (see stages.obca._constrain)
    step_check: float | None = 0.25  # m: a car failing its OBCA stage: a step whose body must cut deeper into an
    # obstacle even alone at the slowest step time is named and the solve stops (None: no check)
    joint_retry: bool = True  # a failed joint stage is tried again from the sequential stage's trajectories
    sequential: bool = False  # before the joint stage, each car in turn keeps clear of the cars solved before it
    # per_step only: a horizon longer than joint_window + joint_overlap grid steps is solved jointly a window
    # at a time, keeping joint_window steps of each (cr_opt.stages.windows; None: always the whole horizon).
    # Off by default: 8 + 3 solved 3 of 4 hard tuning lots (whole horizon 2) but 8 of 11 long fresh ones
    # (whole horizon 9), at a median time ratio of 1.02 (README, "The joint stage in windows")
    joint_window: int | None = None
    joint_overlap: int = 3  # grid steps solved past each window's kept ones, to warm-start the next
    active_set_rounds: int = 5
    obca_refine_rounds: int = 1  # exact-check re-solves of a converged single-car OBCA stage (0: none; more rounds
    # started inside an obstacle and made a generated lot worse: 122 s re-solves, then timeout:joint)
    # IPOPT iterations of such a re-solve from the checked solution (None: max_iter); where it stops short, it has
    # failed (see obca_refine_restart). Over seeds 46-51, 144 converged re-solves took a median of 57
    # iterations and three took 508-551; five failed ones ran 616-1000 (lot_s51_011: 1000 in 198 s)
    obca_refine_max_iter: int | None = 400
    # where that re-solve fails: True, the car is solved again once from its start path with the added points;
    # False, the car has failed its first try, and its retries start from its steps solved one after another.
    # False with joint_handover_iter 150, paired on 9 tuning lots of seeds 51-52: median 0.85x (0.63-1.49; the
    # 1.49 capped the middle fallback form, which no longer is); lot_s52_001 185.7 s -> 121.6 s
    obca_refine_restart: bool = False
    # m: the last re-solve is checked too; a car it leaves deeper than this inside an obstacle has failed its try
    # (None: accepted as converged, the joint stage's own exact check left to find it). On 3 tuning lots where it
    # acts: 1.68 m deep, the joint stage then took 11 rounds (167.0 s; failing the try: 47.6 s); 0.15 and 0.45 m
    # the joint stage cleared, and failing those tries cost a lot its solve (188.1 s -> timeout)
    obca_cut_limit: float | None = 0.5
    # a trust region in the single-car OBCA stage (cr_opt.stages.reach): at each column the body moves less than
    # its start body's distance to the nearest obstacle without a block there; a solve that ends on that bound,
    # or too close to an obstacle by the exact check, is solved again from its solution with the obstacles near
    # it, up to obca_reach_rounds times
    obca_reach: bool = False
    obca_reach_rounds: int = 4
    obstacle_margin: float | None = 0.75  # 11 strategy sets: 0.5 took 1.5x the joint time (two needed 2 rounds)
    obstacle_corridor: float | None = 0.75  # m: a car whose OBCA solve failed is retried with the obstacles this
    # near its body at each step's nominal start or end pose too, at that step's points (None: no corridor)
    # static blocks sit at this many of each element's collocation points, those with the smallest largest gap
    # (None: all of them); the exact check adds blocks where the clearance between them falls short. Off: at 2
    # of 5 a joint iteration cost a third less, but 2 of 7 tuning lots got slower and 1 ran out of time
    static_columns: int | None = None
    # the joint stage's car-obstacle blocks: "obca" (the paper's, with duals) | "halfplane" (the body beyond the
    # obstacle's supporting line along a direction, one variable) | "halfplane_fixed" (that direction fixed).
    # halfplane_fixed (corners 1.0, the OBCA fallback, the slow-iteration watch) against "obca" on the fresh
    # seed 49: 13 of 16 lots solved against 12, paired time median 0.90x. Without the watch (seed 48): 13
    # against 15, since two half-plane joint solves degenerated (3.8-4.1 s an iteration) and used the budget
    static_form: str = "halfplane_fixed"
    # the single-car OBCA stages' car-obstacle blocks, out of the same forms (the paper's: "obca")
    obca_form: str = "obca"
    # where the joint stage fails with static_form's blocks, it is solved again from the same start with these:
    # one form, or a list tried in turn (None: no other form); the retries after it (joint_retry) keep the last
    # form tried. halfplane then obca against obca alone: see README, "The joint stage's static blocks"
    static_fallback: str | list[str] | None = field(default_factory=lambda: ["halfplane", "obca"])
    # ms per iteration per 1000 variables: a joint solve whose last 3 iterations averaged slower is stopped and
    # has failed (None: no watch). With static_fallback, the last form tried is not watched. Joint solves
    # of seeds 47-48: at most 14 (median 5.7) where healthy; 271 and 733 where degenerate
    joint_slow_iteration: float | None = 100.0
    # the same watch on the single-car OBCA solves (ms per iteration per 1000 variables; None: none). On 4 tuning
    # lots healthy ones took 5-14; an exact-check re-solve took 52, 400 iterations in 157 s, and the lot ran out
    # of time, where the car's chained steps then solved in 7 s
    obca_slow_iteration: float | None = 30.0
    # IPOPT iterations of a joint solve in the first form, where a fallback follows (None: max_iter); past them the
    # next form takes over. Fixed-direction rounds that converged on seeds 50-52 took 26-144; failed ones 105-339
    joint_handover_iter: int | None = 150
    # IPOPT's Hessian of the Lagrangian in the joint stage: "exact" (built block by block) | "limited-memory"
    # (IPOPT's L-BFGS: no second derivatives, no inertia corrections)
    joint_hessian: str = "exact"  # limited-memory: slower on 3 of 4 tuning lots (parking_4v 24.1 s against 16.6 s)
    halfplane_corners: float | None = 1.0  # m: half-plane terms keep the body corners this near the nearest
    # "halfplane_fixed": re-solves of a clean joint solution with its own directions (parking_4v: trajectories
    # 19.5 s long instead of 20.7 s, OBCA 19.0 s, for 10 s more solving)
    halfplane_refits: int = 0
    # m: with half-plane blocks the joint stage also takes every obstacle this near a car's warm start (None:
    # obstacle_margin only). Off: 1.5 m made parking_4v and lot_s34_005 slower, lot_s34_000 no faster
    halfplane_margin: float | None = None
    # element units: OBCA blocks at consecutive points this close share one separating direction, which keeps
    # the clearance between them (None: every point alone, whose fit is exact where the body is clear; it solved
    # a tuning lot that times out with intervals, but made parking_4v 1.3x slower and solved 6 of 8 fresh lots
    # against 8 of 8: README, "Shared-direction intervals")
    interval_gap: float | None = 0.6
    # before each OBCA problem that starts from a converged solution, an interval whose ends are clear but that
    # no shared direction clears as well becomes single points, for good (``cr_opt.stages.splits``; README)
    interval_split: bool = False
    dense_check_points: int = 10  # samples per finite element of the exact check (and at least every dt/2)
    dt: float = 0.05
    time_limit: float | None = 300.0  # s for the whole solve (None: none); at the limit it stops and keeps its best
    # problems with more variables than this run IPOPT in a forked child that is killed just after the time
    # limit: one MUMPS factorisation of a diverging 58k-variable joint problem took 30 s, and no signal
    # reaches Python inside it (None: always in-process; so too without fork or off the main thread). Degenerate
    # joint problems of 5k and 15k variables took 3.8-4.1 s an iteration (MUMPS's workspace grown 256-fold) and the
    # 15k one ended a solve 64 s past its limit (it was 20k). A fork costs a few ms, so small problems stay in-process
    isolate_above: int | None = 2_000
    # worker processes for the pieces of a solve that can run side by side (cr_opt.parallel): the cars' single-car
    # stages, merged in car order, and the joint stage's static forms, raced, the first of them in static_fallback's
    # order that converges clean kept; so the result is the sequence's (None: every CPU this process may use; 1: one
    # process). Tuning lots, paired: 0.58-0.89x the one-process time (README, "Side by side on the machine's cores")
    workers: int | None = None
    print_level: int = 0
    ipopt: dict[str, Any] = field(default_factory=dict)  # extra IPOPT options, e.g. {mumps_pivtol: 1e-4}

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        def pos_int(name: str, lo: int = 1) -> None:
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise OptConfigError(name, f"expected an integer >= {lo}, got {v!r}")

        def pos_num(name: str, allow_zero: bool = False, allow_none: bool = False) -> None:
            v = getattr(self, name)
            if v is None and allow_none:
                return
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise OptConfigError(name, f"expected a number, got {v!r}")
            if v < 0 or (v == 0 and not allow_zero):
                raise OptConfigError(name, f"expected a {'non-negative' if allow_zero else 'positive'} "
                                     f"number, got {v!r}")

        def choice(name: str, options: tuple[str, ...]) -> None:
            v = getattr(self, name)
            if v not in options:
                raise OptConfigError(name, f"expected one of {list(options)}, got {v!r}")

        def flag(name: str) -> None:
            if not isinstance(getattr(self, name), bool):
                raise OptConfigError(name, f"expected true or false, got {getattr(self, name)!r}")

        pos_int("degree")
        pos_int("elements_per_step")
        pos_int("max_iter")
        pos_int("mumps_mem_percent", 0)
        pos_int("active_set_rounds", 0)
        pos_int("obca_refine_rounds", 0)
        if self.obca_refine_max_iter is not None:
            pos_int("obca_refine_max_iter")
        pos_int("dense_check_points")
        if self.static_columns is not None:
            pos_int("static_columns")
        if self.joint_window is not None:
            pos_int("joint_window")
        pos_int("joint_overlap", 0)
        pos_int("refine_points")
        pos_int("print_level", 0)
        if self.isolate_above is not None:
            pos_int("isolate_above", 0)
        if self.workers is not None:
            pos_int("workers")
        for n in ("Ts_bar", "d_min", "tol", "constr_viol_tol", "dt", "final_heading_tol"):
            pos_num(n)
        pos_num("shrink", allow_zero=True)
        pos_num("clearance_margin", allow_zero=True)
        pos_num("tight_margin", allow_zero=True)
        pos_num("warm_mu_min", allow_none=True)
        pos_num("pair_margin", allow_zero=True, allow_none=True)
        pos_num("obstacle_margin", allow_zero=True, allow_none=True)
        pos_num("obstacle_corridor", allow_zero=True, allow_none=True)
        pos_num("interval_gap", allow_zero=True, allow_none=True)
        pos_num("time_limit", allow_none=True)
        pos_num("halfplane_corners", allow_none=True)
        pos_int("halfplane_refits", 0)
        pos_num("halfplane_margin", allow_none=True)
        pos_num("dual_reg", allow_zero=True)
        pos_num("dual_norm_min", allow_zero=True)
        if self.dual_norm_min >= 1:
            raise OptConfigError("dual_norm_min", f"{self.dual_norm_min} leaves no room below the bound 1; use < 1")
        pos_num("soft_obca", allow_zero=True)
        pos_num("soft_joint", allow_zero=True)
        if self.shrink >= 1.25:
            raise OptConfigError("shrink", f"{self.shrink} leaves no square of a 2.5 m cell; use < 1.25")
        b = self.Ts_bounds
        if (not isinstance(b, (list, tuple)) or len(b) != 2
                or not all(isinstance(q, (int, float)) and not isinstance(q, bool) for q in b)
                or not 0 < b[0] < b[1]):
            raise OptConfigError("Ts_bounds", f"expected [low, high] with 0 < low < high, got {b!r}")
        self.Ts_bounds = (float(b[0]), float(b[1]))
        if not self.Ts_bounds[0] <= self.Ts_bar <= self.Ts_bounds[1]:
            raise OptConfigError("Ts_bar", f"{self.Ts_bar} is outside Ts_bounds {list(self.Ts_bounds)}")
        r = self.guided_retry
        if (not isinstance(r, (list, tuple))
                or not all(isinstance(q, (int, float)) and not isinstance(q, bool) and q > 0 for q in r)):
            raise OptConfigError("guided_retry", f"expected a list of positive factors, got {r!r}")
        self.guided_retry = tuple(float(q) for q in r)
        choice("step_time", STEP_TIMES)
        choice("static_form", STATIC_FORMS)
        choice("obca_form", STATIC_FORMS)
        fb = self.static_fallback
        if isinstance(fb, (list, tuple)):
            if not fb or not all(isinstance(f, str) and f in STATIC_FORMS for f in fb):
                raise OptConfigError("static_fallback", f"expected a form or a non-empty list of forms out of "
                                     f"{list(STATIC_FORMS)}, got {fb!r}")
            self.static_fallback = list(fb)
        elif fb is not None:
            choice("static_fallback", STATIC_FORMS)
        pos_num("joint_slow_iteration", allow_none=True)
        pos_num("obca_slow_iteration", allow_none=True)
        pos_num("obca_cut_limit", allow_zero=True, allow_none=True)
        if self.joint_handover_iter is not None:
            pos_int("joint_handover_iter", 1)
        choice("joint_hessian", HESSIANS)
        choice("cost", COSTS)
        choice("final", FINALS)
        choice("linear_solver", LINEAR_SOLVERS)
        choice("mu_strategy", MU_STRATEGIES)
        if not isinstance(self.ipopt, dict) or not all(isinstance(k, str) for k in self.ipopt):
            raise OptConfigError("ipopt", f"expected a mapping of IPOPT option names to values, got {self.ipopt!r}")
        flag("final_heading_fixed")
        flag("active_set")
        flag("joint_multipliers")
        flag("obca_retry")
        flag("obca_refine_restart")
        flag("obca_reach")
        pos_int("obca_reach_rounds")
        flag("step_chain")
        flag("sequential")
        flag("joint_retry")
        flag("interval_split")
        pos_num("step_check", allow_zero=True, allow_none=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> OptConfig:
        """Build from a flat mapping (a YAML file or a Hydra node); unknown keys are an error."""
        if data is None:
            return cls()
        if not isinstance(data, dict):
            try:  # an OmegaConf DictConfig
                from omegaconf import OmegaConf
                data = OmegaConf.to_container(data, resolve=True)
            except Exception as e:  # noqa: BLE001 - anything not a mapping is the caller's error
                raise OptConfigError("<config>", f"expected a mapping, got {type(data).__name__}") from e
            if not isinstance(data, dict):
                raise OptConfigError("<config>", f"expected a mapping, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        for k in data:
            if k not in known:
                raise OptConfigError(str(k), f"unknown option; known options are {sorted(known)}")
        kw = {k: _yaml_number(v) for k, v in data.items()}
        if isinstance(kw.get("ipopt"), dict):
            kw["ipopt"] = {k: _yaml_number(v) for k, v in kw["ipopt"].items()}
        for k in ("Ts_bounds", "guided_retry"):
            if isinstance(kw.get(k), list):
                kw[k] = tuple(kw[k])
        for k in ("Ts_bar", "d_min", "tol", "constr_viol_tol", "dt", "shrink", "final_heading_tol", "time_limit"):
            if isinstance(kw.get(k), int) and not isinstance(kw.get(k), bool):
                kw[k] = float(kw[k])
        return cls(**kw)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["Ts_bounds"] = list(self.Ts_bounds)
        d["guided_retry"] = list(self.guided_retry)
        return d

    def joint_forms(self) -> list[str]:
        """The joint stage's static forms in the order they are tried: ``static_form``, then each
        ``static_fallback`` form not tried before."""
        fb = self.static_fallback
        forms = [self.static_form]
        for f in [fb] if isinstance(fb, str) else list(fb or ()):
            if f not in forms:
                forms.append(f)
        return forms

    def hessian(self, problem: str) -> str:
        """The Hessian choice for an NLP by its name: ``joint_hessian`` for ``joint``; every other is exact."""
        return self.joint_hessian if problem == "joint" else "exact"

    def ipopt_options(self) -> dict[str, Any]:
        """nlpsol options for IPOPT."""
        return {
            "ipopt.linear_solver": self.linear_solver,
            "ipopt.mu_strategy": self.mu_strategy,
            "ipopt.tol": self.tol,
            "ipopt.constr_viol_tol": self.constr_viol_tol,
            "ipopt.max_iter": self.max_iter,
            "ipopt.print_level": self.print_level,
            "ipopt.sb": "yes",
            "print_time": False,
            # MUMPS's own matrix scaling stalled the guided stage on strategies with stop steps (1000 it
            # against 10 without it; scripts/bench_opt_solvers.py)
            "ipopt.mumps_scaling": 0,
            "ipopt.mumps_permuting_scaling": 0,
            "ipopt.mumps_mem_percent": self.mumps_mem_percent,
            **{f"ipopt.{k}": v for k, v in self.ipopt.items()},
        }
