"""``solve``: strategies -> verified trajectories, through the progressive stages of paper section 4.

1 Bezier guess, 2 strategy-guided OCP (per car, Ts = Ts_bar, longer steps where it fails), 3 H-OBCA
duals, 4 OBCA OCP (per car; a car that fails has its steps checked alone: a step no body can drive stops
the solve, named, and otherwise its retries start from those steps' solutions, chained one after the
other, or else stitched), 5 car-car
duals, 6 joint OCP with the free step time, one shared Ts or, with ``step_time: per_step``, one per grid step
shared by the cars (re-solved while the exact check finds violations; with ``joint_window`` set, a
horizon longer than ``joint_window + joint_overlap`` grid steps is solved a window of steps at a time,
``cr_opt.stages.windows``). With ``static_fallback`` set, a joint stage that fails with ``static_form``'s
car-obstacle blocks is solved again from the same start with each fallback form in turn. Where the joint stage fails
it is tried again from the sequential stage, in
which each car in turn keeps clear of the cars solved before it. A stage that fails is recorded and the
next stage still starts from its iterate.

With ``OptConfig.workers`` > 1 the cars' single-car stages and the joint stage's static forms run side by side
in forked workers (``cr_opt.parallel``), merged in the sequence's order, so the result is the sequence's.

The result is finished: ``status`` is "solved" when the joint solve converged and its exact check is clean
(or, where the joint stage failed, when the sequential stage's trajectories are clean: the result then
comes from that stage, at the common step time, with a warning); "failed:<stage>" names the stage whose
failure left no solution (a failed single-car stage that the joint stage recovers from, as when a grid
step needs more than Ts_bar, still gives "solved"); "timeout:<stage>" or "interrupted:<stage>" names the
stage that the time limit (``OptConfig.time_limit``) or a signal cut short. ``trajectories`` hold the
chosen stage's (the best so far: the Bezier guess at worst), with non-finite cars dropped, and
``verification`` is their independent check. Nothing here raises for a solver failure.

Stage records: name (bezier, guided, hobca_dual, obca, obca_steps, seq_dual, seq, joint_dual, joint),
vehicle (single-car stages), IPOPT status, iterations, solve seconds, objective; ``extra`` has
build_seconds (nlpsol creation), variables, constraints, max_violation, and for joint rounds the point
counts and the exact clearances.
"""

from __future__ import annotations

import itertools
import re
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from cr_opt.budget import Budget, SolverInterrupt
from cr_opt.collocation import element_lengths, evaluate, horizon, step_element_lengths, u_to_t
from cr_opt.config import OptConfig
from cr_opt.guide import CarGuide, car_guide
from cr_opt.parallel import Outcome, can_fork, cpus, relayed, run_tasks
from cr_opt.result import SIGNALS, CarTrajectory, OptResult, StageRecord
from cr_opt.stages.joint import (
    JointInit,
    build_joint,
    build_pair_dual,
    dense_check,
    joint_steps,
    pair_selection,
    step_times_of,
    tight_points,
)
from cr_opt.stages.nlp import STOPPED, Solution, use_budget
from cr_opt.stages.obca import (
    PairDuals,
    Points,
    StaticDuals,
    build_static_dual_ws,
    corridor_selection,
    merge_points,
    new_points,
    pair_duals_from,
    static_duals_from,
    static_selection,
)
from cr_opt.stages.reach import reach_active, reach_radii
from cr_opt.stages.single import bezier_states, build_guided, build_obca, guess_inputs
from cr_opt.stages.splits import changed_blocks, split_points, unclear_intervals
from cr_opt.stages.steps import chain, check_steps, stitch
from cr_opt.stages.windows import put_columns, window_columns, window_guides, window_plan, window_points
from cr_opt.strategies import Strategies

Progress = Callable[[str], None]


def resample(vid: int, Z: np.ndarray, U: np.ndarray, h, config: OptConfig, dt: float | None = None) -> CarTrajectory:
    """The collocation polynomials at t = 0, dt, 2 dt, ... and at the horizon itself (the last interval
    may be shorter than dt, so the final state is exact). ``h``: one element length, or one per element;
    ``dt`` defaults to config.dt."""
    dt = config.dt if dt is None else dt
    N = U.shape[1]
    T = horizon(element_lengths(h, N), N) if N else 0.0
    t = np.arange(0.0, T + 1e-9, dt)
    if T - t[-1] > 1e-9:
        t = np.append(t, T)
    if N == 0:
        z = np.repeat(Z[:, :1], len(t), axis=1)
        u = np.zeros((2, len(t)))
    else:
        z, u = evaluate(Z, U, h, config.degree, t)
    return CarTrajectory(vid, t, *z, *u)


def output_dt(config: OptConfig, Ts) -> float:
    """The resample step: config.dt, or finer where a step is shorter than 20 of them (the verification's
    sampling rule; ``Ts``: one step time, or one per grid step)."""
    from cr_opt.verify import SAMPLES_PER_STEP

    return min(config.dt, float(np.min(Ts)) / SAMPLES_PER_STEP)


def car_elements(g: CarGuide, config: OptConfig, Ts) -> np.ndarray:
    """Car g's element lengths under ``Ts`` (one step time, or one per grid step)."""
    return step_element_lengths(Ts, g.K, config.elements_per_step)


def _bezier_trajectory(scenario, g: CarGuide, config: OptConfig) -> CarTrajectory:
    T = g.K * config.Ts_bar
    t = np.arange(0.0, T + 1e-9, config.dt)
    z = bezier_states(scenario, g, config, t)

    def grad(q: np.ndarray) -> np.ndarray:
        return np.gradient(q, t) if len(t) > 1 else np.zeros_like(q)

    return CarTrajectory(g.id, t, *z, grad(z[3]), grad(z[4]))


class _Stop(Exception):
    """The budget ran out (or a signal came) during ``stage``."""

    def __init__(self, reason: str, stage: str):
        super().__init__(f"{reason}:{stage}")
        self.reason, self.stage = reason, stage

    def __reduce__(self):
        return type(self), (self.reason, self.stage)


class _Failed(Exception):
    """The solve cannot succeed: ``stage`` failed for a reason named in the run's problems."""

    def __init__(self, stage: str):
        super().__init__(stage)
        self.stage = stage


class _Run:
    """The state of one solve: stage records, the progressive trajectories, the best result so far."""

    def __init__(self, strategies: Strategies, config: OptConfig, say: Progress, budget: Budget):
        self.strategies, self.config, self.budget = strategies, config, budget
        self.printer = say  # the caller's progress function; ``say`` hands a worker's lines to it (relayed)
        self.say = relayed(say)
        self.scenario = strategies.scenario
        self.records: list[StageRecord] = []
        self.progressive: dict[str, dict[int, CarTrajectory]] = {}
        self.best: tuple[str, dict[int, CarTrajectory], float | None] | None = None
        self.problems: list[dict] = []
        self.warnings: list[str] = []
        self.blamed: set[tuple[str, int]] = set()  # (stage, car) whose steps were checked
        self.stitched: dict[int, np.ndarray] = {}  # car -> its OBCA step-check solutions, stitched (or chained)
        self.chained: dict[int, np.ndarray] = {}  # car -> the inputs of its chained steps (stages.steps.chain)
        self.guides: dict[int, CarGuide] = {}
        for v in self.scenario.vehicles:
            try:
                self.guides[v.id] = car_guide(self.scenario, strategies.states[v.id], v.id, config)
            except (KeyError, ValueError) as e:
                raise ValueError(f"strategies.vehicles[id={v.id}].states: {e}") from None
        self.ids = sorted(self.guides)
        self.stage = "bezier"  # the stage under way (set by check)
        self.last_blame: str | None = None  # where the last failed joint solve broke its constraints
        # worker processes for the pieces that run side by side (OptConfig.workers; 1 where fork is not usable)
        self.workers = (config.workers or cpus()) if can_fork() else 1

    def check(self, stage: str) -> None:
        """Stop here if the budget is spent; ``stage`` is the one a later stop names."""
        self.stage = stage
        reason = self.budget.reason
        if reason:
            raise _Stop(reason, stage)

    def record(self, name: str, sol: Solution, vehicle: int | None, **extra) -> None:
        """Store a solve; a solve that the budget stopped ends the run."""
        rec = StageRecord(name=name, status=sol.status, iterations=sol.iterations,
                          seconds=sol.seconds + sol.build_seconds,
                          objective=None if not np.isfinite(sol.objective) else sol.objective,
                          vehicle=vehicle, success=sol.success,
                          extra={"solve_seconds": sol.seconds, "build_seconds": sol.build_seconds,
                                 "variables": sol.size[0], "constraints": sol.size[1],
                                 "max_violation": sol.max_violation, **extra})
        if sol.max_slack:
            rec.extra["max_slack"] = sol.max_slack
        if sol.killed:
            rec.extra["killed"] = True
        self.records.append(rec)
        who = f" car {vehicle}" if vehicle is not None else ""
        its = "killed inside IPOPT (no answer after the stop)" if sol.killed else f"{sol.iterations} it"
        self.say(f"stage {name}{who}: {sol.status}, {its}, {rec.seconds:.2f} s "
                 f"(IPOPT {sol.seconds:.2f} s, {sol.size[0]} variables)")
        if sol.status == STOPPED:
            raise _Stop(self.budget.reason or "timeout", name)


def solve(strategies: Strategies, config: OptConfig | None = None, progress: Progress | None = None,
          budget: Budget | None = None) -> OptResult:
    """Run every stage on ``strategies`` within ``budget`` (default: ``config.time_limit`` from now) and
    return the finished result. Never raises for a solver failure, a timeout or an interrupt; raises
    TypeError/ValueError for bad input, naming the field."""
    if not isinstance(strategies, Strategies):
        raise TypeError(f"strategies: expected cr_opt.strategies.Strategies, got {type(strategies).__name__}")
    config = OptConfig() if config is None else config
    if not isinstance(config, OptConfig):
        raise TypeError(f"config: expected OptConfig, got {type(config).__name__}")
    config.validate()
    budget = Budget(config.time_limit) if budget is None else budget
    t0 = time.perf_counter()
    run = _Run(strategies, config, progress or (lambda _msg: None), budget)
    stopped: _Stop | None = None
    failed: _Failed | None = None
    joint_ok = False
    with use_budget(budget), budget.alarm():
        try:
            with budget.solver_call():  # a stop raises in the modelling too (the stages write no files)
                joint_ok = _stages(run)
        except _Stop as e:
            stopped = e
        except SolverInterrupt:  # while a problem was being built
            stopped = _Stop(budget.reason or "timeout", run.stage)
        except _Failed as e:
            failed = e
    run.config = config  # a static_fallback swaps the form for the joint stages
    if failed is not None:
        status = f"failed:{failed.stage}"
    elif stopped is not None:
        status = f"{stopped.reason}:{stopped.stage}"
        run.say(f"stage {stopped.stage}: stopped ({stopped.reason}) after {budget.elapsed():.1f} s")
    elif joint_ok:
        status = "solved"
    else:
        status = "failed:joint"
    if status != "solved" and run.last_blame:  # a failed or a stopped solve: where the joint stage last broke down
        run.warnings.append(f"the joint stage's last failed solve ended {run.last_blame}")
    return _finish(run, status, time.perf_counter() - t0)


def _stages(run: _Run) -> bool:
    """Every stage in order; True when the joint stage converged with a clean exact check."""
    scenario, config, guides, ids, say = run.scenario, run.config, run.guides, run.ids, run.say
    progressive, record = run.progressive, run.record

    # 1. Bezier guess
    progressive["bezier"] = {}
    for i in ids:
        progressive["bezier"][i] = _bezier_trajectory(scenario, guides[i], config)
        run.records.append(StageRecord("bezier", "ok", vehicle=i))
        say(f"stage bezier car {i}: ok")
    run.best = ("bezier", dict(progressive["bezier"]), config.Ts_bar)

    car_cfg = {i: config for i in ids}  # per car: the config of its single-car stages (its fixed Ts)
    static_pts: dict[int, Points] = {}  # per car: its static block points and their duals (from stage 3 on)
    static_duals: dict[int, StaticDuals | None] = {}
    per_step = config.step_time == "per_step"
    # per car: how long each of its grid steps lasts in its latest single-car solve (free in the OBCA stage
    # with per-step times; else its Ts_bar)
    car_T = {i: np.full(guides[i].K, config.Ts_bar) for i in ids}

    def steps_of(i: int, sol: Solution, cfg: OptConfig) -> np.ndarray:
        T = sol.values.get(f"c{i}T")  # IPOPT may leave a variable a hair outside its bounds: clip
        return (np.clip(np.asarray(T, float).ravel(), *config.Ts_bounds) if T is not None
                else np.full(guides[i].K, cfg.Ts_bar))

    def single_stage(name: str, build, retry=None, blame_first=None, refine=None) -> tuple[dict, dict, dict, bool]:
        """Every car's solve, retried with longer steps (``retry``: Ts_bar factors, or car -> factors)
        where it fails; ``blame_first(i, sol, Ts)`` runs the step check after a car's first failure, before
        its (costly) retries; ``refine(i, sol, cfg)`` may re-solve a converged solve (the exact check)."""
        Z, U, sols, ok = {}, {}, {}, True
        progressive[name] = {}

        def attempt(i: int, cfg: OptConfig, **extra) -> Solution:
            sol = _clear(build(i, cfg).solve(), config)
            record(name, sol, i, Ts=cfg.Ts_bar, **extra, **clock_extra(i, sol, cfg))
            return refine(i, sol, cfg) if refine is not None and sol.success else sol

        def one_car(i: int) -> None:
            run.check(name)
            sol = attempt(i, car_cfg[i])
            if not sol.success and blame_first is not None:
                blame_first(i, sol, car_cfg[i].Ts_bar)
            factors = retry(i) if callable(retry) else (retry or ())
            tries = [f for f in factors if config.Ts_bounds[0] <= f * config.Ts_bar <= config.Ts_bounds[1]
                     and f * config.Ts_bar > car_cfg[i].Ts_bar + 1e-9]  # only steps longer than the car's now
            for factor in tries if not sol.success else ():
                run.check(name)
                cfg = replace(config, Ts_bar=config.Ts_bar * factor)
                sol2 = attempt(i, cfg, retry=True)
                if sol2.success or factor == tries[-1]:
                    sol, car_cfg[i] = sol2, cfg
                if sol2.success:
                    break
            Z[i], U[i], sols[i] = sol.values[f"c{i}Z"], sol.values[f"c{i}U"], sol
            car_T[i] = steps_of(i, sol, car_cfg[i])
            progressive[name][i] = resample(i, Z[i], U[i], car_elements(guides[i], config, car_T[i]), config,
                                            output_dt(config, car_T[i]) if car_T[i].size else None)

        if run.workers > 1 and len(ids) > 1:  # the cars side by side, merged in id order (the sequence's)
            run.check(name)
            answers = run_tasks([lambda i=i: _car_task(run, one_car, i, Z, U, sols, car_cfg, car_T,
                                                       progressive[name], static_pts, static_duals)
                                 for i in ids], min(run.workers, len(ids)), run.budget, messages=run.printer)
            for i, o in zip(ids, answers):
                _merge_car(run, o, i, Z, U, sols, car_cfg, car_T, progressive[name], static_pts, static_duals)
        else:
            for i in ids:
                one_car(i)
        ok = all(sols[i].success for i in ids)
        return Z, U, sols, ok

    def clock_extra(i: int, sol: Solution, cfg: OptConfig) -> dict:
        """The car's own step times for its stage record, where they were free (per-step OBCA)."""
        return {"step_times": _clock_json(steps_of(i, sol, cfg))} if f"c{i}T" in sol.values else {}

    def stage_clock():
        """One clock for every car: the longest step time of any car (shared), or per grid step the longest
        of the cars' times for that step (per_step)."""
        if not per_step:
            return max(c.Ts_bar for c in car_cfg.values())
        T = np.zeros(joint_steps(guides))
        for i in ids:
            T[:guides[i].K] = np.maximum(T[:guides[i].K], car_T[i])
        return np.where(T > 0, T, config.Ts_bar)

    def on_clock(i: int, Z: np.ndarray, U: np.ndarray, clock) -> tuple[np.ndarray, np.ndarray]:
        """Car i's path in element units, driven on ``clock`` instead of its own step times."""
        return retimed(Z, U, car_elements(guides[i], config, car_T[i]) / car_elements(guides[i], config, clock))

    def common(Z: dict, U: dict) -> dict[int, CarTrajectory]:
        """A single-car stage's trajectories, every car driven on one clock (stage_clock), as the result's
        verification and input hold assume."""
        T = stage_clock()
        return {i: resample(i, *on_clock(i, Z[i], U[i], T), car_elements(guides[i], config, T), config,
                            output_dt(config, T)) for i in ids}

    # 2. strategy-guided, per car, fixed Ts (retried with longer steps where it fails)
    Zg, Ug, gsols, ok = single_stage(
        "guided", lambda i, cfg: build_guided(scenario, guides[i], cfg, bezier_states(scenario, guides[i], cfg)),
        config.guided_retry)
    if ok:
        run.best = ("guided", common(Zg, Ug), stage_clock())
    _blame_steps(run, [i for i in ids if not gsols[i].success], "guided", obstacles=False,
                 Z=Zg, Ts={i: car_cfg[i].Ts_bar for i in ids})

    # 3. H-OBCA duals against the static obstacles
    def corridor(i: int, Z: np.ndarray, tag: int) -> Points:
        """The static blocks along car i's strategy (``obstacle_corridor``; none when it is off)."""
        if config.obstacle_corridor is None or config.obstacle_margin is None:
            return {}
        return corridor_selection(scenario, guides[i].nominal, (Z.shape[1] - 1) // config.degree, config.degree,
                                  config.elements_per_step, config.obstacle_corridor, tag=tag,
                                  per_element=config.static_columns)

    # the single-car OBCA stages' static blocks have duals to fit only in the OBCA form (obca_form)
    duals_on = config.obca_form == "obca"

    def car_ws(Z: np.ndarray, points: Points, i: int) -> StaticDuals | None:
        return _static_ws(run, Z, points, i) if duals_on else None

    def car_refit(duals, changed: Points, Z: np.ndarray, i: int, points: Points) -> StaticDuals | None:
        return _refit(run, duals, changed, Z, i, points) if duals_on else None

    for i in ids:
        run.check("hobca_dual")
        static_pts[i] = _static_points(scenario, Zg[i], config)
        static_duals[i] = car_ws(Zg[i], static_pts[i], i)

    # 4. OBCA, per car; its optimal duals warm-start the joint stage. A car that fails is retried with the
    # longer steps it has not tried yet, from its guided path driven slower
    guided_Ts = {i: car_cfg[i].Ts_bar for i in ids}

    def start_path(i: int) -> np.ndarray:
        """Where the car's OBCA solves start (in element units): its guided path, or once its steps were
        checked, those steps' own solutions stitched together (``stages.steps.stitch``)."""
        return run.stitched[i] if i in run.stitched else Zg[i]

    reach_tags = itertools.count(REACH_TAG)  # a fresh tag for every set of blocks the trust regions add

    def near_points(i: int, Z0: np.ndarray) -> Points:
        """``obca_reach``: the obstacles near Z0 without blocks get them (in static_pts[i]); returns those."""
        add = new_points(static_pts[i], {k[0]: us for k, us in _static_points(scenario, Z0, config).items()},
                         tag=next(reach_tags))
        if add:
            static_pts[i] = {**static_pts[i], **add}
        return add

    def reach_of(i: int, Z0: np.ndarray) -> np.ndarray | None:
        """Car i's trust region about its start Z0 (``obca_reach``), the obstacles near Z0 given blocks first."""
        if not config.obca_reach:
            return None
        static_duals[i] = _join(static_duals[i], car_ws(Z0, near_points(i, Z0), i))
        return reach_radii(scenario, Z0, static_pts[i], config.degree, config.d_min + config.clearance_margin)

    def obca_problem(i: int, cfg: OptConfig):
        if i in run.chained and per_step:  # a feasible start: each step at the slowest step time, as chained
            reach = reach_of(i, run.stitched[i])
            return build_obca(scenario, guides[i], cfg, run.stitched[i], run.chained[i], static_pts[i],
                              static_duals[i], step_times=np.full(guides[i].K, config.Ts_bounds[1]), free_steps=True,
                              reach=reach)
        if i in run.chained:
            Z0, U0 = retimed(run.stitched[i], run.chained[i], config.Ts_bounds[1] / cfg.Ts_bar)
        elif i in run.stitched:
            Z0, _ = retimed(run.stitched[i], np.zeros((2, 0)), config.Ts_bounds[1] / cfg.Ts_bar)
            U0 = guess_inputs(Z0, cfg, cfg.Ts_bar / config.elements_per_step)
        else:
            Z0, U0 = retimed(Zg[i], Ug[i], guided_Ts[i] / cfg.Ts_bar)
        reach = reach_of(i, Z0)
        return build_obca(scenario, guides[i], cfg, Z0, U0, static_pts[i], static_duals[i], reach=reach,
                          **({"free_steps": True} if per_step else {}))

    def blame_obca(i: int, sol: Solution, Ts: float) -> None:  # a step no body can drive: stop before retrying
        _blame_steps(run, [i], "obca", obstacles=True, Z={i: sol.values[f"c{i}Z"]}, Ts={i: Ts})
        # the retries take the obstacles along the strategy too: a failed solve may have left the warm start's
        # pruned set (on generated lots re-solves after the exact check were then infeasible, 250 s on a lot)
        if i in run.stitched:  # the retries start there: the obstacles near it, and every dual fitted to it
            how = "chained" if i in run.chained else "stitched"
            say(f"stage obca car {i}: retrying from its steps' own solutions, {how}, up to Ts = "
                f"{config.Ts_bounds[1]:g} s")
            static_pts[i] = merge_points(_static_points(scenario, run.stitched[i], config, STITCH_TAG),
                                         corridor(i, run.stitched[i], STITCH_TAG))
            static_duals[i] = car_ws(run.stitched[i], static_pts[i], i)
            if i in run.chained:  # clear of the obstacles at every point: no interval may read it as a cut
                changed = _split_unclear(run, i, run.stitched[i], static_pts, always=True)
                static_duals[i] = car_refit(static_duals[i], changed, run.stitched[i], i, static_pts[i])
        else:
            add = new_points(static_pts[i], {k[0]: us for k, us in corridor(i, Zg[i], CORRIDOR_TAG).items()},
                             tag=CORRIDOR_TAG)
            if add:
                static_pts[i] = {**static_pts[i], **add}
                static_duals[i] = _join(static_duals[i], car_ws(Zg[i], add, i))

    def obca_retries(i: int) -> tuple[float, ...]:
        """The longer steps to retry a failed car with; with its steps found drivable alone at the slowest
        step time, that one last."""
        if not config.obca_retry:
            return ()
        slowest = config.Ts_bounds[1] / config.Ts_bar
        if i in run.chained and per_step:  # free step times that start at the slowest: one retry is all
            return (slowest,)
        return (*config.guided_retry, slowest) if i in run.stitched else config.guided_retry

    def resolve(i: int, sol: Solution, cfg: OptConfig, duals, reach: np.ndarray | None = None) -> Solution:
        """Car i solved again from ``sol`` with its current blocks (an exact-check re-solve), capped at
        ``obca_refine_max_iter`` iterations, with the step times free where they were."""
        free = {"step_times": steps_of(i, sol, cfg), "free_steps": True} if f"c{i}T" in sol.values else {}
        capped = (cfg if config.obca_refine_max_iter is None
                  else replace(cfg, max_iter=min(cfg.max_iter, config.obca_refine_max_iter)))
        if not duals_on:  # half-plane blocks: directions from the start path where the solution is inside
            free["clear"] = start_path(i)
        return _clear(build_obca(scenario, guides[i], capped, sol.values[f"c{i}Z"], sol.values[f"c{i}U"],
                                 static_pts[i], duals, reach=reach, **free).solve(), config)

    def refine_reach(i: int, sol: Solution, cfg: OptConfig) -> Solution:
        """``obca_reach``: a converged solve that ends on its trust region, or that the exact check finds too
        close to an obstacle, is solved again from its solution, with the obstacles near it and where it came
        too close, in a trust region about it; up to ``obca_reach_rounds`` times."""
        for rnd in range(config.obca_reach_rounds + 1):
            Z, U = sol.values[f"c{i}Z"], sol.values[f"c{i}U"]
            T = steps_of(i, sol, cfg)
            chk = dense_check(scenario, {i: guides[i]}, {i: Z}, {i: U}, T if T.size else cfg.Ts_bar, config, {},
                              {i: static_pts[i]}, tag=next(reach_tags))
            add = chk.new_static.get(i) or {}
            bound = reach_active(sol, f"c{i}Z", scenario.vehicle)
            if not add and not bound:
                return sol
            if rnd == config.obca_reach_rounds:
                say(f"stage obca car {i}: still {'on its trust region' if bound else 'too close to an obstacle'} "
                    f"after {rnd} re-solves; the car's try has failed")
                sol.success = False
                return sol
            why = [f"exact check adds {sum(map(len, add.values()))} static points (clearance "
                   f"{chk.min_static:.3f} m)"] if add else []
            why += ["it ends on its trust region"] if bound else []
            say(f"stage obca car {i}: {'; '.join(why)}; solving again from there")
            duals = static_duals_from(sol, f"c{i}", static_pts[i]) if duals_on else None
            static_pts[i] = {**static_pts[i], **add}
            add = {**add, **near_points(i, Z)}
            # the new blocks' duals fitted at the solution, and at the start path for the car's retries
            duals = _join(duals, car_ws(Z, add, i))
            static_duals[i] = _join(static_duals[i], car_ws(start_path(i), add, i))
            reach = reach_radii(scenario, Z, static_pts[i], config.degree, config.d_min + config.clearance_margin)
            sol = resolve(i, sol, cfg, duals, reach)
            record("obca", sol, i, Ts=cfg.Ts_bar, refine=rnd + 1, start_clearance=_finite(chk.min_static),
                   **clock_extra(i, sol, cfg))
            if not sol.success:
                say(f"stage obca car {i}: the re-solve from its last solution failed; the car's try has failed")
                return sol
        return sol

    def _cut_check(i: int, sol: Solution, cfg: OptConfig) -> dict:
        """The exact check of the last allowed re-solve (``obca_cut_limit``): a car left deeper than that
        inside an obstacle has failed its try, so its retries follow (from there the joint stage failed in
        every form). Returns the clearance for the stage record."""
        if config.obca_cut_limit is None:
            return {}
        T = steps_of(i, sol, cfg)
        chk = dense_check(scenario, {i: guides[i]}, {i: sol.values[f"c{i}Z"]}, {i: sol.values[f"c{i}U"]},
                          T if T.size else cfg.Ts_bar, config, {}, {i: static_pts[i]}, tag=OBCA_TAG)
        if chk.min_static < -config.obca_cut_limit:
            sol.status, sol.success = INSIDE_OBSTACLE, False
        return {"end_clearance": _finite(chk.min_static)}

    def refine_obca(i: int, sol: Solution, cfg: OptConfig) -> Solution:
        """The exact check of a converged OBCA solve, as in the joint stage: the pruned static blocks may miss
        an obstacle the car moved into; add points where it comes too close and re-solve from the solution."""
        if config.obca_reach:
            return refine_reach(i, sol, cfg)
        rounds, rnd, restarted = (config.obca_refine_rounds if config.active_set else 0), 0, False
        while rnd < rounds:
            Z, U = sol.values[f"c{i}Z"], sol.values[f"c{i}U"]
            T = steps_of(i, sol, cfg)
            chk = dense_check(scenario, {i: guides[i]}, {i: Z}, {i: U}, T if T.size else cfg.Ts_bar, config, {},
                              {i: static_pts[i]}, tag=OBCA_TAG + rnd)
            add = chk.new_static.get(i)
            if not add:
                return sol
            say(f"stage obca car {i}: exact check adds {sum(map(len, add.values()))} static points "
                f"(clearance {chk.min_static:.3f} m)")
            duals = _join((static_duals_from(sol, f"c{i}", static_pts[i]) if duals_on else None), car_ws(Z, add, i))
            static_pts[i] = {**static_pts[i], **add}
            # the points stay for the car's retries, which start from start_path: their duals there too
            # (without them IPOPT started 0.05-duals below dual_norm_min: 70 iterations in 258 s on a lot)
            static_duals[i] = _join(static_duals[i], car_ws(start_path(i), add, i))
            changed = _split_unclear(run, i, Z, static_pts)
            duals = car_refit(duals, changed, Z, i, static_pts[i])
            static_duals[i] = car_refit(static_duals[i], changed, start_path(i), i, static_pts[i])
            sol = resolve(i, sol, cfg, duals)
            rnd += 1
            end = _cut_check(i, sol, cfg) if sol.success and rnd == rounds else {}
            record("obca", sol, i, Ts=cfg.Ts_bar, refine=rnd, start_clearance=_finite(chk.min_static), **end,
                   **clock_extra(i, sol, cfg))
            if sol.status == INSIDE_OBSTACLE:
                say(f"stage obca car {i}: the last re-solve converged {-end['end_clearance']:.3f} m inside an "
                    f"obstacle (obca_cut_limit {config.obca_cut_limit:g} m)")
            # it started inside the obstacle it met: from the start path (obca_refine_restart)
            if not sol.success and not restarted and config.obca_refine_restart:
                say(f"stage obca car {i}: the re-solve from the checked solution failed; again from its start "
                    f"path, with the added points")
                sol = _clear(obca_problem(i, cfg).solve(), config)
                record("obca", sol, i, Ts=cfg.Ts_bar, refine=rnd, restart=True, **clock_extra(i, sol, cfg))
                # that solve went its own way from the start path (on a lot: 0.84 m into a wall that its
                # blocks missed), so it gets an exact check of its own; a second restart is not tried
                restarted, rounds = True, max(rounds, rnd + 1)
            elif not sol.success:
                say(f"stage obca car {i}: the re-solve from the checked solution failed; the car's try has failed")
            if not sol.success:
                return sol
        return sol

    Zo, Uo, sols, ok = single_stage("obca", obca_problem, obca_retries, blame_first=blame_obca, refine=refine_obca)
    if ok:
        run.best = ("obca", common(Zo, Uo), stage_clock())
    _blame_steps(run, [i for i in ids if not sols[i].success], "obca", obstacles=True,
                 Z=Zo, Ts={i: car_cfg[i].Ts_bar for i in ids})
    for i in ids:
        static_duals[i] = static_duals_from(sols[i], f"c{i}", static_pts[i]) if duals_on else None
        if config.obstacle_margin is not None:  # the OBCA stage moved the car: extend the pruned set
            more = _static_points(scenario, Zo[i], config)
            add = new_points(static_pts[i], {k[0]: us for k, us in more.items()}, tag=1)
            if add:
                static_pts[i] = {**static_pts[i], **add}
                static_duals[i] = _join(static_duals[i], car_ws(Zo[i], add, i))

    # 5-6. the common step time, the car-car duals and the joint stage (see _joint_stage); the sequential
    # stage first where it is on, else where the joint stage fails from the single-car solutions
    Ts0 = stage_clock()
    Zc, Uc = {}, {}
    for i in ids:  # the same path in element units, driven on the common clock
        Zc[i], Uc[i] = on_clock(i, Zo[i], Uo[i], Ts0)
    seq_clean = False
    if config.sequential and len(ids) > 1:
        seq_clean = _seq_stage(run, Zc, Uc, Ts0, static_pts, static_duals)
    joint_ok, status, config, static_duals = _joint_forms(run, Zc, Uc, Ts0, static_pts, static_duals, sols,
                                                          duals_on)
    run.config = config  # the retries after it keep the last form tried
    if not joint_ok and config.joint_retry and not config.sequential and len(ids) > 1:
        # from the single-car solutions the joint stage failed: start again from trajectories in which each
        # car keeps clear of the cars before it (less overlap, another way into the problem)
        say(f"stage joint: {status}; retrying from the sequential stage")
        Zs, Us = {}, {}
        for i in ids:
            Zs[i], Us[i] = on_clock(i, Zo[i], Uo[i], Ts0)
        seq_clean = _seq_stage(run, Zs, Us, Ts0, static_pts, static_duals)
        joint_ok, status = _joint_stage(run, Zs, Us, Ts0, static_pts, static_duals, sols)
    if not joint_ok and seq_clean:  # the sequential trajectories are a solution too, at the common step time
        run.best = ("seq", progressive["seq"], Ts0)
        run.warnings.append(f"the joint stage did not converge ({status}); the trajectories are the sequential "
                            f"stage's, on the common clock ({_clock_text(Ts0)})")
        say(f"stage joint: {run.warnings[-1]}")
        return True
    return joint_ok


CONTACTS_SHOWN = 3  # the closest contacts and the most violated other blocks that a failed joint solve names


def _blame_iterate(run: _Run, guides: dict, sol: Solution, Z: dict, U: dict, step0: int = 0) -> None:
    """Where a failed joint solve's last iterate breaks its constraints, in words, for its stage record
    (``last_iterate``), the log and, should the solve end unsolved, the result's warnings: the closest car-car
    and car-obstacle contacts below d_min by the exact check (with their grid steps, counted from 1, plus
    ``step0`` in a window), then the most violated blocks of other kinds (dynamics, strategy squares)."""
    Ts = step_times_of(sol)
    if sol.killed or not sol.iterations or not all(np.isfinite(v).all() for v in [Ts, *Z.values(), *U.values()]):
        return  # only the warm start came back, or the iterate is not finite: nothing to say
    config = run.config
    E = config.elements_per_step
    chk = dense_check(run.scenario, guides, Z, U, Ts, config, {}, {i: {} for i in guides})
    words, contacts = [], []
    for dist, kind, a, b, u in chk.contacts[:CONTACTS_SHOWN]:
        step = step0 + int(u // E) + 1
        contacts.append({"kind": kind, "car": a, ("other_car" if kind == "cars" else "obstacle"): b,
                         "step": step, "distance": round(dist, 4)})
        words.append(f"cars {a} and {b} {dist:.3f} m apart at grid step {step}" if kind == "cars" else
                     f"car {a} {dist:.3f} m from obstacle {b} at grid step {step}")
    other = sorted(((v, k) for k, v in sol.violations.items()
                    if not re.fullmatch(r"c\d+(obs|hp).*|p\d+_\d+.*", k)), reverse=True)[:CONTACTS_SHOWN]
    words += [f"{_block_words(k)} violated by {v:.2g}" for v, k in other]
    run.records[-1].extra["last_iterate"] = {"contacts": contacts, "violated": {k: round(v, 6) for v, k in other}}
    if not words:
        words = [f"no contact below d_min ({config.d_min:g} m) and no block violated beyond 1e-6"]
    run.last_blame = f"{sol.status} with {config.static_form} blocks; at its last iterate: " + "; ".join(words)
    run.say(f"stage joint: {run.last_blame}")


def _block_words(name: str) -> str:
    """A car's constraint block by its name (``cr_opt.stages.car``), in words."""
    m = re.fullmatch(r"c(\d+)(dyn|front_x|front_y)", name)
    if m is None:
        return f"block {name}"
    what = {"dyn": "dynamics", "front_x": "front-axle squares (x)", "front_y": "front-axle squares (y)"}[m.group(2)]
    return f"car {m.group(1)}'s {what}"


def _car_task(run: _Run, one_car: Callable[[int], None], i: int, *state: dict) -> dict:
    """``one_car(i)`` in a worker: car i's entries of the per-car ``state`` dicts afterwards, and what it added to
    ``run``, for ``_merge_car``; a stop or a failure is returned, not raised."""
    n0, w0, p0, blamed0 = len(run.records), len(run.warnings), len(run.problems), set(run.blamed)
    end = None
    try:
        one_car(i)
    except _Stop as e:
        end = ("stop", e.reason, e.stage)
    except _Failed as e:
        end = ("failed", e.stage)
    return {"end": end, "state": [d.get(i, _ABSENT) for d in state], "records": run.records[n0:],
            "warnings": run.warnings[w0:], "problems": run.problems[p0:], "blamed": run.blamed - blamed0,
            "stitched": run.stitched.get(i, _ABSENT), "chained": run.chained.get(i, _ABSENT)}


_ABSENT = "<absent>"  # a per-car entry that the worker's car did not have


def _merge_car(run: _Run, o: Outcome, i: int, *state: dict) -> None:
    """Car i's worker outcome into ``run`` and the per-car ``state`` dicts (as ``_car_task`` lists them); a stop
    or a failure in it is raised here, after what the car added is merged, as the sequence would have."""
    if o.kind == "killed":
        raise _Stop(run.budget.reason or "timeout", run.stage)
    if o.kind != "ok":
        raise o.value
    r = o.value
    for d, v in zip(state, r["state"]):
        if not (isinstance(v, str) and v == _ABSENT):
            d[i] = v
    for key in ("stitched", "chained"):
        v = r[key]
        if not (isinstance(v, str) and v == _ABSENT):
            getattr(run, key)[i] = v
    run.records.extend(r["records"])
    run.warnings.extend(r["warnings"])
    run.problems.extend(r["problems"])
    run.blamed |= r["blamed"]
    if r["end"] is not None:
        if r["end"][0] == "stop":
            raise _Stop(r["end"][1], r["end"][2])
        raise _Failed(r["end"][1])



def _form_config(base: OptConfig, forms: list[str], n: int) -> OptConfig:
    """The config of the joint stage in its n-th static form: every form but the last is watched; the first,
    where a fallback follows, is capped at joint_handover_iter iterations (a later one may need more: the
    free directions took 333 on a lot)."""
    last = n == len(forms) - 1
    cap = base.joint_handover_iter if n == 0 and not last else None
    return replace(base, static_form=forms[n], joint_slow_iteration=None if last and n else base.joint_slow_iteration,
                   max_iter=base.max_iter if cap is None else min(base.max_iter, cap))


def _form_task(run: _Run, forms: list[str], n: int, Zc: dict, Uc: dict, Ts0, static_pts: dict, static_duals: dict,
               sols: dict, duals_on: bool, tagged: bool) -> dict:
    """The joint stage in form n from copies of the start and the block sets. What it adds to ``run`` (records,
    warnings, problems, its best result) is taken back out and returned, with its outcome and its sets, for
    ``_joint_forms`` to merge in the order of the sequence. ``tagged``: its progress lines name the form."""
    ids, base, say = run.ids, run.config, run.say
    n0, w0, p0 = len(run.records), len(run.warnings), len(run.problems)
    best0, joint0, blame0 = run.best, run.progressive.get("joint"), run.last_blame
    pts, duals = dict(static_pts), dict(static_duals)
    if tagged:
        run.say = lambda msg: say(f"[{forms[n]}] {msg}")
    stop = None
    try:
        if forms[n] == "obca" and not duals_on:  # the single-car stages left no duals: fit them at the joint start
            for i in ids:
                duals[i] = _static_ws(run, Zc[i], pts[i], i)
        run.config = _form_config(base, forms, n)
        ok, status = _joint_stage(run, {i: Zc[i].copy() for i in ids}, {i: Uc[i].copy() for i in ids}, Ts0, pts,
                                  duals, sols)
    except _Stop as e:
        ok, status, stop = False, "stopped", (e.reason, e.stage)
    finally:
        run.config, run.say = base, say
    out = {"ok": ok, "status": status, "stop": stop, "records": run.records[n0:], "warnings": run.warnings[w0:],
           "problems": run.problems[p0:], "best": run.best if run.best is not best0 else None,
           "last_blame": run.last_blame, "static_pts": pts, "static_duals": duals}
    del run.records[n0:], run.warnings[w0:], run.problems[p0:]
    run.best, run.last_blame = best0, blame0
    if joint0 is None:
        run.progressive.pop("joint", None)
    else:
        run.progressive["joint"] = joint0
    return out


def _joint_forms(run: _Run, Zc: dict, Uc: dict, Ts0, static_pts: dict, static_duals: dict, sols: dict,
                 duals_on: bool) -> tuple[bool, str, OptConfig, dict]:
    """The joint stage in each static form in turn (``OptConfig.joint_forms``) until one converges clean,
    each from the same start. With ``workers`` > 1 the forms run side by side in forked workers, and a form
    that an earlier one's success makes unneeded is stopped, so the outcome is that of the sequence, sooner.
    Returns (converged clean, the last status, the config of the last form tried, the static duals that the
    retries after it start from); the last form tried leaves its block sets in ``static_pts``."""
    base = run.config
    forms = base.joint_forms()
    workers = min(run.workers, len(forms))

    def fallback_line(n: int, status: str) -> str:
        return (f"stage joint: {status} with {forms[n]} blocks; {'solving' if workers == 1 else 'solved beside it'} "
                f"again with {forms[n + 1]} blocks from the same start")

    def task(n: int) -> dict:
        return _form_task(run, forms, n, Zc, Uc, Ts0, static_pts, static_duals, sols, duals_on, workers > 1)

    done: list[tuple[int, Outcome]] = []
    if workers > 1:
        run.say(f"stage joint: the static forms {', '.join(forms)} side by side, {workers} at a time; the first "
                f"of them in this order that converges clean is kept")
        done = list(enumerate(run_tasks([lambda n=n: task(n) for n in range(len(forms))], workers, run.budget,
                                        accept=lambda r: r["ok"], messages=run.printer)))
    else:
        for n in range(len(forms)):
            done.append((n, Outcome("ok", task(n))))
            if not (done[-1][1].value["ok"] or done[-1][1].value["stop"]) and n + 1 < len(forms):
                run.say(fallback_line(n, done[-1][1].value["status"]))
            if done[-1][1].value["ok"] or done[-1][1].value["stop"]:
                break
    run.stage = "joint"
    ok, status, last = False, "not run", None
    for n, o in done:
        if o.kind == "dropped" and o.seconds > 0:
            run.say(f"stage joint: the {forms[n]} blocks' solve was stopped after {o.seconds:.1f} s: an earlier "
                    f"form converged clean")
    for n, o in done:  # in the order of the sequence, up to the form kept (or the one the budget stopped)
        if o.kind == "dropped":
            continue
        if o.kind == "killed":
            raise _Stop(run.budget.reason or "timeout", "joint")
        if o.kind == "raised":
            raise o.value
        r, last = o.value, n
        run.records.extend(r["records"])
        run.warnings.extend(r["warnings"])
        run.problems.extend(r["problems"])
        if r["best"] is not None:
            run.best = r["best"]
            if r["best"][0] == "joint":
                run.progressive["joint"] = r["best"][1]
        run.last_blame = r["last_blame"]
        ok, status = r["ok"], r["status"]
        if r["stop"]:
            raise _Stop(*r["stop"])
        if ok:
            break
        if workers > 1 and n + 1 < len(forms):
            run.say(fallback_line(n, status))
    if last is None:
        return False, status, base, static_duals
    static_pts.update(done[last][1].value["static_pts"])
    return ok, status, _form_config(base, forms, last), done[last][1].value["static_duals"]


def _seq_stage(run: _Run, Z: dict, U: dict, Ts0: float, static_pts: dict, static_duals: dict) -> bool:
    """The sequential stage on (Z, U), updated in place; True when its result is clean by the exact check
    (then it is the best result so far)."""
    scenario, config, guides, ids = run.scenario, run.config, run.guides, run.ids
    clean = False
    if _sequential(run, Z, U, Ts0, static_pts, static_duals, {}):
        chk = dense_check(scenario, guides, Z, U, Ts0, config, {}, {i: {} for i in ids}, tag=SEQ_TAG)
        clean = chk.clean
        run.say(f"stage seq: every car clear of the cars before it; exact check {'clean' if clean else 'not clean'}"
                f" (clearance {chk.min_pair:.3f} m to cars, {chk.min_static:.3f} m to obstacles)")
        if clean:
            run.best = ("seq", run.progressive["seq"], Ts0)
    for i in ids if config.obstacle_margin is not None else ():
        more = _static_points(scenario, Z[i], config)
        add = new_points(static_pts[i], {k[0]: us for k, us in more.items()}, tag=SEQ_TAG)
        if add:
            static_pts[i] = {**static_pts[i], **add}
            static_duals[i] = _join(static_duals[i], _static_ws(run, Z[i], add, i))
    return clean


def _joint_stage(run: _Run, Zc: dict, Uc: dict, Ts0, static_pts: dict, static_duals: dict,
                 sols: dict) -> tuple[bool, str]:
    """Stages 5 and 6 from (Zc, Uc) at Ts0 (see _joint_rounds): over the whole horizon, or with per-step
    times over a long one, window by window (``OptConfig.joint_window``, ``cr_opt.stages.windows``).
    Returns (converged with a clean exact check, the last joint status)."""
    config, guides, ids = run.config, run.guides, run.ids
    window = config.joint_window if config.step_time == "per_step" else None
    plan = window_plan(joint_steps(guides), window, config.joint_overlap)

    def best(Z: dict, U: dict, Ts) -> None:  # even with violations left, a converged joint solve beats the rest
        dt = output_dt(config, Ts)
        run.progressive["joint"] = {i: resample(i, Z[i], U[i], car_elements(guides[i], config, Ts), config, dt)
                                    for i in ids}
        run.best = ("joint", run.progressive["joint"], Ts)

    if len(plan) == 1:
        return _joint_rounds(run, guides, Zc, Uc, Ts0, static_pts, static_duals, sols, on_converged=best)[:2]
    return _windowed_joint(run, plan, Zc, Uc, Ts0, static_pts, best)


def _windowed_joint(run: _Run, plan: list, Zc: dict, Uc: dict, Ts0, static_pts: dict,
                    best: Callable) -> tuple[bool, str]:
    """The joint stage window by window (``plan``: ``window_plan``'s), each from the state the one before
    committed; then the exact check of the whole horizon."""
    config, guides, ids, say = run.config, run.guides, run.ids, run.say
    d, E = config.degree, config.elements_per_step
    Z = {i: Zc[i].copy() for i in ids}  # the whole horizon: each window writes its solution here
    U = {i: Uc[i].copy() for i in ids}
    T = np.asarray(Ts0, float).ravel().copy()
    status = "not run"
    for w, (k0, k1, kc) in enumerate(plan):
        starts = {i: Z[i][:, min(k0, guides[i].K) * E * d].copy() for i in ids}
        wg = window_guides(guides, k0, k1, starts)
        say(f"stage joint: window {w + 1}/{len(plan)}, grid steps {k0}-{k1} (keeps {k0}-{kc}), cars "
            f"{sorted(wg)}")
        e0 = k0 * E
        Zw, Uw, pts, duals = {}, {}, {}, {}
        for i, g in wg.items():
            Zw[i], Uw[i] = window_columns(Z[i], U[i], e0, e0 + g.K * E, d)
            pts[i] = window_points(static_pts[i], e0, e0 + g.K * E) if g.K else {}
            duals[i] = _static_ws(run, Zw[i], pts[i], i)
        K = joint_steps(wg)
        ok, status, out = _joint_rounds(run, wg, Zw, Uw, T[k0:k0 + K], pts, duals, {}, window=[k0, k1])
        if not ok:
            return False, status
        Zs, Us, Tw = out
        for i in wg:
            put_columns(Z[i], U[i], e0, Zs[i], Us[i], d)
        T[k0:k0 + K] = Tw
    best(Z, U, T)
    chk = dense_check(run.scenario, guides, Z, U, T, config, {}, {i: {} for i in ids})
    say(f"stage joint: {len(plan)} windows joined; exact check {'clean' if chk.clean else 'not clean'} "
        f"(clearance {chk.min_pair:.3f} m to cars, {chk.min_static:.3f} m to obstacles)")
    return chk.clean, status if chk.clean else "violations left"


def _joint_rounds(run: _Run, guides: dict, Zc: dict, Uc: dict, Ts0, static_pts: dict, static_duals: dict,
                  sols: dict, on_converged: Callable | None = None, **extra):
    """The car-car duals, then the joint OCP of ``guides`` from (Zc, Uc) at Ts0 with the exact check and
    re-solve (later rounds add blocks and start from the last round's primal-dual solution). Returns
    (converged with a clean exact check, the last joint status, the last converged (Z, U, Ts) or None);
    ``on_converged(Z, U, Ts)`` is called on every converged round; ``extra`` goes into the records. With
    ``static_form: halfplane_fixed`` a clean round is solved again ``halfplane_refits`` times with its own
    directions; a re-fit round that fails or is not clean leaves the clean round before it."""
    scenario, config, say = run.scenario, run.config, run.say
    ids = sorted(guides)
    obca = config.static_form == "obca"  # else the static blocks have no duals to warm-start
    run.check("joint_dual")
    pair_pts = pair_selection(scenario, guides, Zc, config)
    if not obca and config.halfplane_margin is not None and config.obstacle_margin is not None:
        for i in ids:  # blocks without duals are cheap: every obstacle a little farther away too
            wide = static_selection(scenario, Zc[i], config.degree, config.halfplane_margin,
                                    per_element=config.static_columns)
            add = new_points(static_pts[i], {k[0]: us for k, us in wide.items()}, tag=HALFPLANE_TAG)
            if add:
                static_pts[i] = {**static_pts[i], **add}
    if config.tight_margin > 0:
        tight_static, tight_pairs = tight_points(scenario, guides, Zc, config, static_pts, pair_pts, tag=2)
        pair_pts = {**pair_pts, **tight_pairs}
        for i, add in tight_static.items():
            static_pts[i] = {**static_pts[i], **add}
            if obca:
                static_duals[i] = _join(static_duals[i], _static_ws(run, Zc[i], add, i))
    pair_duals = _pair_ws(run, Zc, pair_pts)
    init = JointInit(Zc, Uc, static_duals, pair_duals, Ts0)
    warm = None
    status, out = "not run", None
    refits = config.halfplane_refits if config.static_form == "halfplane_fixed" else 0
    clean_out, clean_status = None, ""  # a converged round with a clean exact check, when a re-fit round follows
    checks = 0

    def keep_clean(why: str) -> tuple[bool, str, tuple]:
        say(f"stage joint: the re-fitted round {why}; keeping the clean round before it")
        if on_converged is not None:
            on_converged(*clean_out)
        return True, clean_status, clean_out

    for rnd in itertools.count():
        run.check("joint")
        # round 0 may start from each car's single-car multipliers (its OBCA solve)
        mult = [sols[i] for i in ids if i in sols] if rnd == 0 and config.joint_multipliers else None
        for i in ids:
            changed = _split_unclear(run, i, init.Z[i], static_pts)
            if obca and changed:
                init.static[i] = _refit(run, init.static.get(i), changed, init.Z[i], i, static_pts[i])
        prob = build_joint(scenario, guides, config, static_pts, pair_pts, init, warm, mult)
        sol = prob.solve()
        status = sol.status
        npair = sum(len(v) for v in pair_pts.values())
        nstat = sum(len(c) for p in static_pts.values() for c in p.values())
        run.record("joint", sol, None, round=rnd, pair_points=npair, static_points=nstat,
                   static_form=config.static_form, **extra)
        Z = {i: sol.values[f"c{i}Z"] for i in ids}
        U = {i: sol.values[f"c{i}U"] for i in ids}
        if not sol.success:
            _blame_iterate(run, guides, sol, Z, U, extra.get("window", (0,))[0])
            return keep_clean(f"ended {status}") if clean_out is not None else (False, status, out)
        Ts = step_times_of(sol)  # one, or one per grid step
        out = (Z, U, Ts)
        if on_converged is not None:
            on_converged(Z, U, Ts)
        chk = dense_check(scenario, guides, Z, U, Ts, config, pair_pts, static_pts, tag=rnd + 3)
        run.records[-1].extra.update(min_clearance_vehicles=_finite(chk.min_pair),
                                     min_clearance_static=_finite(chk.min_static))
        clean = not config.active_set or chk.clean
        if clean and refits > 0:
            # fixed half-plane directions restrict the cars: solve again with this solution's own directions
            refits -= 1
            clean_out, clean_status = out, status
            say("stage joint: clean; solving again with the half-plane directions of this solution")
            init = JointInit(Z, U, static_duals, pair_duals_from(sol, pair_pts), Ts, clear=Zc)
            warm = sol
            continue
        if clean:
            return True, status, out  # clean, or the check is off
        if clean_out is not None:
            return keep_clean("is not clean by the exact check")
        if checks == config.active_set_rounds:
            say("stage joint: violations left after the last round (active_set_rounds)")
            return False, "violations left", out
        checks += 1
        say(f"stage joint: exact check adds {sum(map(len, chk.new_pairs.values()))} car-car and "
            f"{sum(len(c) for p in chk.new_static.values() for c in p.values())} static points")
        sd: dict[int, StaticDuals | None] = {}
        for i in ids:
            sd[i] = static_duals_from(sol, f"c{i}", static_pts[i]) if obca else None
            if i in chk.new_static:
                static_pts[i] = {**static_pts[i], **chk.new_static[i]}
                if obca:
                    sd[i] = _join(sd[i], _static_ws(run, Z[i], chk.new_static[i], i))
        pd = pair_duals_from(sol, pair_pts)
        if chk.new_pairs:
            pair_pts = {**pair_pts, **chk.new_pairs}
            pd = _join(pd, _pair_ws(run, Z, chk.new_pairs))
        init = JointInit(Z, U, sd, pd, Ts, clear=Zc)
        warm = sol
    raise AssertionError("unreachable")


SEQ_TAG = 20  # block tag of the static points that the sequential stage's moves add
CORRIDOR_TAG = 24  # block tag of the static points along a failed car's strategy (obstacle_corridor)
STITCH_TAG = 25  # block tag of the static points around a car's stitched step-check path
HALFPLANE_TAG = 26  # block tag of the static points that halfplane_margin adds in the joint stage
REACH_TAG = 100  # first block tag of the static points that the OBCA stage's trust regions add (obca_reach)
OBCA_TAG = 30  # block tags of the static points that the OBCA stage's exact check adds (one per round)
SEQ_SOFT = 1000.0  # elastic car-car bounds in the sequential stage: it converges even where the fixed
# trajectories of the earlier cars leave no room, to the least overlap, which still helps the joint stage
SEQ_MAX_ITER = 300


def _sequential(run: _Run, Z: dict, U: dict, Ts: float, static_pts: dict, static_duals: dict,
                sols: dict) -> bool:
    """Each car in turn (id order), at the step time Ts, re-solved against the obstacles and the cars
    before it, wherever its trajectory comes within pair_margin of theirs (updates Z, U, and ``sols`` with
    the successful solves). True when every car ended collision-free with the cars before it."""
    scenario, config, guides = run.scenario, run.config, run.guides
    cfg = replace(config, Ts_bar=float(np.clip(np.max(Ts), *config.Ts_bounds)),
                  max_iter=min(config.max_iter, SEQ_MAX_ITER))
    dt = output_dt(config, Ts)
    run.progressive["seq"] = {}
    done: list[int] = []
    ok = True
    for i in run.ids:
        sub = {j: guides[j] for j in [*done, i]}
        pts = {k: us for k, us in pair_selection(scenario, sub, Z, config).items() if i in k[:2] and us}
        if pts:
            run.check("seq")
            duals = _pair_ws(run, Z, pts, name="seq_dual")
            changed = _split_unclear(run, i, Z[i], static_pts)
            static_duals[i] = _refit(run, static_duals[i], changed, Z[i], i, static_pts[i])
            sol = _clear(build_obca(scenario, guides[i], cfg, Z[i], U[i], static_pts[i], static_duals[i],
                                    others={j: Z[j] for j in done}, pair_points=pts, pair_duals=duals,
                                    pair_soft=SEQ_SOFT, step_times=Ts).solve(), config)
            run.record("seq", sol, i, Ts=_clock_json(Ts), pair_points=sum(map(len, pts.values())))
            if sol.success or sol.status == NOT_CLEAR:  # less overlap is a better start all the same
                Z[i], U[i] = sol.values[f"c{i}Z"], sol.values[f"c{i}U"]
                sols[i] = sol
            ok &= sol.success
        run.progressive["seq"][i] = resample(i, Z[i], U[i], car_elements(guides[i], config, Ts), config, dt)
        done.append(i)
    return ok


INSIDE_OBSTACLE = "Inside_Obstacle"  # a converged single-car re-solve that the exact check finds cutting an obstacle
NOT_CLEAR = "Not_Clear"  # an elastic OBCA solve that converged with slack left: no clear path at this Ts


def _clear(sol: Solution, config: OptConfig) -> Solution:
    """An elastic solve (``soft_obca``) counts as a success only where its slacks are (almost) zero."""
    slk = [np.max(v) for k, v in sol.values.items() if "slk" in k and v.size]
    sol.max_slack = float(max(slk)) if slk else 0.0
    if sol.success and sol.max_slack > config.clearance_margin / 2:
        sol.status, sol.success = NOT_CLEAR, False
    return sol


def _blame_steps(run: _Run, cars: list[int], stage: str, obstacles: bool, Z: dict, Ts: dict) -> None:
    """For each car that failed ``stage`` (the OBCA stage: at its first step time, before the costly retries;
    the guided stage: at every step time): drive each of its steps alone, as slowly as allowed
    (``cr_opt.stages.steps``). A step that cannot be driven even so is named in the problems and the
    solve stops here (no later stage can succeed); where every step is drivable alone, the solve goes on."""
    if run.config.step_check is None:
        return
    for i in cars:
        if (stage, i) in run.blamed:
            continue
        run.blamed.add((stage, i))
        run.check(f"{stage}_steps")
        states = run.strategies.states[i]
        verdicts = check_steps(run.scenario, run.guides[i], states, run.config, obstacles, Z=Z[i], Ts=Ts[i],
                               on_solve=lambda sol, k, i=i: run.record(f"{stage}_steps", sol, i, step=k))
        bad = [v for v in verdicts if v.drivable is False]
        if obstacles and not bad:
            Zs = stitch(run.scenario, run.guides[i], verdicts, run.config)
            if Zs is not None:
                run.stitched[i] = Zs
                ch = chain(run.scenario, run.guides[i], verdicts, run.config,
                           on_solve=lambda sol, k, i=i: run.record(f"{stage}_chain", sol, i, step=k)) \
                    if run.config.step_chain else None
                if ch is not None:
                    run.stitched[i], run.chained[i] = ch
                elif run.config.step_chain:
                    run.say(f"stage {stage} car {i}: its steps do not chain (one fails from where the last "
                            f"ended); the retries start from them stitched")
        for v in bad:
            run.problems.append(v.to_dict())
            run.say(f"problem: car {v.car}, step {v.step}: {v.reason}")
        for v in verdicts:
            if v.drivable is None:
                run.warnings.append(f"car {v.car}, step {v.step}: {v.reason}")
                run.say(f"warning: car {v.car}, step {v.step}: {v.reason}")
        if not bad:
            run.say(f"stage {stage} car {i}: no step found that cannot be driven alone; the solve goes on")
    if run.problems:
        raise _Failed(stage)


def _finite_car(tr: CarTrajectory) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(getattr(tr, k), float)))) for k in ("t",) + SIGNALS)


def _finish(run: _Run, status: str, wall: float) -> OptResult:
    stage, trajectories, Ts = run.best if run.best is not None else (None, {}, None)
    steps = None if Ts is None else np.asarray(Ts, float).ravel()
    per_step = steps is not None and steps.size > 1
    result = OptResult(scenario=run.scenario, strategies=run.strategies, status=status,
                       Ts=None if steps is None else float(steps.max()),
                       step_times=[float(x) for x in steps] if per_step else None,
                       dt=run.config.dt if steps is None else output_dt(run.config, steps),
                       stages=run.records, trajectories=dict(trajectories), progressive=run.progressive,
                       stage=stage, wall_seconds=wall, problems=list(run.problems), warnings=list(run.warnings))
    finish(result, run.config)
    clock = ("n/a" if steps is None else f"{steps[0]:.3f} s" if not per_step else
             f"{steps.min():.2f}-{steps.max():.2f} s per step, {steps.sum():.1f} s in all")
    run.say(f"result: {result.status} (trajectories from stage {stage}, Ts = {clock}), {wall:.1f} s")
    return result


def finish(result: OptResult, config: OptConfig) -> OptResult:
    """Make a result what users get (in place, and returned): cars with non-finite values dropped (a
    diverged solve; a "solved" result with one becomes failed:nonfinite), how the inputs are held, and the
    verification of the final trajectories."""
    bad = sorted(i for i, tr in result.trajectories.items() if not _finite_car(tr))
    if bad:
        result.trajectories = {i: tr for i, tr in result.trajectories.items() if i not in bad}
        result.warnings.append(f"car(s) {bad}: the final trajectories hold NaN/inf values and were left out")
        if result.solved:
            result.status = "failed:nonfinite"
    for name, cars in list(result.progressive.items()):
        badp = sorted(i for i, tr in cars.items() if not _finite_car(tr))
        if badp:
            result.progressive[name] = {i: tr for i, tr in cars.items() if i not in badp}
            result.warnings.append(f"stage {name}: car(s) {badp} hold NaN/inf values and were left out")
    # the NLPs hold the inputs per finite element; the Bezier guess's are finite differences per sample
    Ts, E = result.Ts, config.elements_per_step
    held = result.stage not in (None, "bezier") and Ts is not None
    result.input_period = float(Ts) / E if held and not result.step_times else None
    result.input_starts = None
    if held and result.step_times:  # elements of unequal length: their start times, the same for every car
        h = step_element_lengths(result.step_times, len(result.step_times), E)
        result.input_starts = [float(x) for x in u_to_t(np.arange(len(h)), h, len(h))]
    shortest = None if Ts is None else float(min(result.step_times or [Ts]))  # 20 samples in the shortest step
    result.verification = verification(result.scenario, result.trajectories, config.d_min, shortest,
                                       result.input_period if result.input_starts is None else result.input_starts)
    return result


def verification(scenario, trajectories: dict[int, CarTrajectory], d_min: float, Ts: float | None,
                 period) -> dict | None:
    """The independent check (:func:`cr_opt.verify.verify`), or a failed report that says why it could not
    run; None when there is nothing to verify."""
    from cr_opt.verify import VerifyInputError, verify

    if not trajectories:
        return None
    try:
        return verify(scenario, trajectories, d_min=d_min, Ts=Ts, hold_period=period)
    except (VerifyInputError, RuntimeError) as e:
        return {"passed": False, "min_clearance_static": None, "min_clearance_vehicles": None,
                "max_drift": None, "bounds_ok": False, "goals_ok": False, "d_min": d_min,
                "problems": [f"could not verify: {e}"], "error": str(e)}


def retimed(Z: np.ndarray, U: np.ndarray, r) -> tuple[np.ndarray, np.ndarray]:
    """The same path in element units with every element r times shorter in time: v * r, a * r^2,
    omega * r (positions, headings and steering angles unchanged, the dynamics still hold). ``r`` may be
    one ratio per element: each element is retimed by its own, and the speed at a boundary between
    elements of different ratios takes the earlier one's (a warm start, not a solution, there)."""
    Z, U = Z.copy(), U.copy()
    N = U.shape[1]
    r = np.asarray(r, float)
    if r.ndim and N:  # the ratio of each column's element (column 0 belongs to element 0)
        d = (Z.shape[1] - 1) // N
        Z[3] *= r[np.concatenate([[0], np.repeat(np.arange(N), d)])]
    elif not r.ndim:
        Z[3] *= r
    U[0] *= r * r
    U[1] *= r
    return Z, U


def _clock_json(T):
    """A clock for a stage record: one step time, or the list of them."""
    T = np.asarray(T, float).ravel()
    return float(T[0]) if T.size == 1 else [round(float(x), 4) for x in T]


def _clock_text(T) -> str:
    T = np.asarray(T, float).ravel()
    return f"Ts = {T[0]:.3f} s" if T.size == 1 else f"step times {T.min():.2f}-{T.max():.2f} s"


def _join(a, b):
    """Dual warm starts of disjoint block sets, as one."""
    if a is None or b is None:
        return a if b is None else b
    out = type(a)({**a.points, **b.points})
    for f in vars(a):
        if f != "points":
            getattr(out, f).update(getattr(a, f))
            getattr(out, f).update(getattr(b, f))
    return out


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _static_points(scenario, Z: np.ndarray, config: OptConfig, tag: int = 0) -> Points:
    """The static blocks a warm start Z needs: obstacles within ``obstacle_margin``, at ``static_columns``."""
    return static_selection(scenario, Z, config.degree, config.obstacle_margin, tag=tag,
                            per_element=config.static_columns)


def _static_ws(run: _Run, Z, points, i) -> StaticDuals | None:
    if not any(points.values()):
        return None
    run.check("hobca_dual")
    sol = build_static_dual_ws(run.scenario, Z, points, run.config).solve()
    run.record("hobca_dual", sol, i)
    return static_duals_from(sol, "", points)


def _split_unclear(run: _Run, i: int, Z: np.ndarray, static_pts: dict, always: bool = False) -> Points:
    """``interval_split`` (or ``always``): car i's intervals that no shared direction clears at its warm start Z
    (each end clear) become single points, in ``static_pts[i]``; returns the blocks that changed."""
    config = run.config
    if not (config.interval_split or always) or config.interval_gap is None:
        return {}
    moved = unclear_intervals(run.scenario, Z, static_pts[i], config.degree, config.d_min + config.clearance_margin,
                              config.interval_gap)
    if not moved:
        return {}
    new = split_points(static_pts[i], moved)
    changed = changed_blocks(static_pts[i], new)
    static_pts[i] = new
    run.say(f"car {i}: {sum(map(len, moved.values()))} interval ends that no shared direction clears at the start "
            f"become single points")
    return changed


def _refit(run: _Run, duals: StaticDuals | None, changed: Points, Z: np.ndarray, i: int,
           points: Points) -> StaticDuals | None:
    """``duals`` of the blocks ``points`` with the ``changed`` blocks' fitted again at Z."""
    if not changed:
        return duals
    fresh = _static_ws(run, Z, changed, i)
    if duals is None:
        return fresh
    keep = [k for k in duals.points if k in points and k not in changed]
    kept = type(duals)({k: duals.points[k] for k in keep}, {k: duals.vals[k] for k in keep if k in duals.vals})
    return _join(kept, fresh)


def _pair_ws(run: _Run, Z, points, name: str = "joint_dual") -> PairDuals | None:
    if not any(points.values()):
        return None
    run.check(name)
    sol = build_pair_dual(run.scenario, Z, points, run.config).solve()
    run.record(name, sol, None, pair_points=sum(len(v) for v in points.values()))
    return pair_duals_from(sol, points)


__all__ = ["finish", "resample", "retimed", "solve", "verification"]
