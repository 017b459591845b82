"""Independent verification of multi-car trajectories (no CasADi, no NLP code: numpy and scipy only).

Input: the scenario, per-car sampled arrays (:class:`cr_opt.result.CarTrajectory`, rear-axle pose, all on
grids starting at t = 0) and ``d_min``. The checks:

* **sampling** - the arrays must be at least 20 samples per RL step (``dt <= Ts / 20``), else the distance
  checks between samples would be meaningless; a coarser input fails with a message that says so.
* **clearance** - exact signed polygon distances (:mod:`cr_opt.geometry`) car-obstacle at every sample, and
  car-car at every common time under the ``stay`` / ``leave`` rules of ``shared/formats.md``: after its last
  sample a ``stay`` car remains at its last pose until the last car's end; a ``leave`` car is gone. Passing
  needs ``clearance >= d_min - clearance_tol`` (1e-3).
* **bounds** - v, delta, a, omega and the rear-axle box, within ``bound_tol`` (1e-6).
* **dynamics** - the inputs (a, omega) are held per sample (zero-order hold by default; ``hold_period``
  holds them on intervals of that length from t = 0 instead, or on intervals from the given start times
  (elements of unequal length), which is exact for the NLP's inputs, constant per finite element;
  ``hold="foh"`` interpolates them linearly), v and delta are their exact integrals, and the kinematic
  bicycle
  ``x' = v cos psi, y' = v sin psi, psi' = v tan(delta) / wheelbase`` is integrated by
  ``scipy.integrate.solve_ivp`` from the first sample. The largest distance between the integrated and the
  given rear-axle positions is the drift; it must stay under ``drift_tol`` (0.1 m).
* **kinematics** - the given v and delta must agree with the motion of the poses: on every sample
  interval of length h, the rear axle's displacement along the mid-interval heading, divided by h, must
  match the mean of v at its ends (no-slip: the sideways displacement / h must be ~0 too), and the heading
  rate dpsi / h must match v tan(delta) / wheelbase at the interval's mean v and delta. Tolerances: speed
  ``kin_v_tol`` (0.05 m/s) + (a_max - a_min) h / 8, heading rate ``kin_yaw_tol`` (0.05 rad/s) +
  ((omega_max - omega_min) |v|_max / cos^2(delta_max) + (a_max - a_min) tan(delta_max)) h / (8 wheelbase);
  the h terms bound the midpoint error where a held input switches inside the interval (0.019 m/s and
  0.037 rad/s at h = 0.05 s with the paper's car). Solved trajectories measure below 0.01 m/s and 0.01
  rad/s; v negated, zeroed or scaled 1.5x, or delta halved, miss by 10x or more.
* **starts** - every car's first sample is the nominal pose of its start cells, at rest (1e-3).
* **goals** - every car ends with its rear axle in the back cell of its goal, its front axle in the front
  cell, its heading within ``heading_tol`` of the goal heading, and |v|, |delta| under their tolerances.

:func:`verify` returns a JSON-ready dict with the ``cr-trajectories/1`` keys ``passed``,
``min_clearance_static``, ``min_clearance_vehicles``, ``max_drift``, ``bounds_ok``, ``goals_ok``, besides
``kinematics_ok`` with ``max_speed_error`` (m/s) and ``max_yaw_rate_error`` (rad/s), and
``details`` (where and when the worst clearances occur, which bounds failed, per-car numbers). Between
samples a body point moves at most ``details.sample_motion_bound`` metres, which bounds how much a
clearance can dip between two samples.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp

from cr_opt.geometry import body_polygons, body_radius, front_axle, polygon_distances
from cr_opt.result import SIGNALS, CarTrajectory
from cr_opt.scenario import Scenario

SAMPLES_PER_STEP = 20
HOLDS = ("zoh", "foh")
DEFAULTS = dict(clearance_tol=1e-3, bound_tol=1e-6, drift_tol=0.1, heading_tol=math.pi / 10,
                goal_v_tol=0.05, goal_delta_tol=0.05, hold="zoh", hold_period=None, kin_v_tol=0.05,
                kin_yaw_tol=0.05)


class VerifyInputError(ValueError):
    """The arrays cannot be verified at all (ragged, non-finite, not starting at t = 0, unknown car)."""


def _r(x: float | None, nd: int = 6) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def _check_arrays(scenario: Scenario, trajs: Mapping[int, CarTrajectory]) -> None:
    ids = {v.id for v in scenario.vehicles}
    if not trajs:
        raise VerifyInputError("no trajectories to verify")
    for vid, tr in trajs.items():
        if vid not in ids:
            raise VerifyInputError(f"car {vid}: not a car of scenario {scenario.name} (ids {sorted(ids)})")
        n = len(tr.t)
        if n < 2:
            raise VerifyInputError(f"car {vid}: needs at least 2 samples, got {n}")
        for k in ("t",) + SIGNALS:
            arr = np.asarray(getattr(tr, k))
            if arr.shape != (n,):
                raise VerifyInputError(f"car {vid}: {k} has shape {arr.shape}, t has ({n},)")
            if not np.all(np.isfinite(arr)):
                raise VerifyInputError(f"car {vid}: {k} holds NaN or infinite values")
        if abs(tr.t[0]) > 1e-9:
            raise VerifyInputError(f"car {vid}: t must start at 0, starts at {tr.t[0]}")
        if np.any(np.diff(tr.t) <= 0):
            raise VerifyInputError(f"car {vid}: t is not strictly increasing")


# ------------------------------------------------------------------------------------------------------
# clearance
# ------------------------------------------------------------------------------------------------------
def _intervals(t: np.ndarray, bad: np.ndarray, d: np.ndarray) -> list[dict[str, float]]:
    """Contiguous runs of ``bad`` samples as [{t_from, t_to, worst, t_worst}]."""
    out = []
    idx = np.flatnonzero(bad)
    if idx.size == 0:
        return out
    splits = np.flatnonzero(np.diff(idx) > 1) + 1
    for run in np.split(idx, splits):
        k = run[np.argmin(d[run])]
        out.append({"t_from": _r(t[run[0]], 4), "t_to": _r(t[run[-1]], 4), "worst": _r(d[k]),
                    "t_worst": _r(t[k], 4)})
    return out


def static_clearance(scenario: Scenario, trajs: Mapping[int, CarTrajectory], threshold: float):
    """Car-obstacle distances at every sample. Returns (worst dict, per-car minimum, violations)."""
    worst: dict[str, Any] = {"value": math.inf}
    per_car: dict[int, float] = {}
    violations: list[dict[str, Any]] = []
    obstacles = [np.asarray(p, float) for p in scenario.obstacles]
    for vid, tr in trajs.items():
        bodies = body_polygons(scenario.vehicle, tr.x, tr.y, tr.psi)
        car_min = math.inf
        for m, poly in enumerate(obstacles):
            d = polygon_distances(bodies, poly)
            k = int(np.argmin(d))
            car_min = min(car_min, float(d[k]))
            if d[k] < worst["value"]:
                worst = {"value": float(d[k]), "vehicle": vid, "obstacle": m, "t": float(tr.t[k]),
                         "pose": [float(tr.x[k]), float(tr.y[k]), float(tr.psi[k])]}
            for iv in _intervals(tr.t, d < threshold, d):
                violations.append({"vehicle": vid, "obstacle": m, **iv})
        per_car[vid] = car_min
    return worst, per_car, violations


def _pose_at(tr: CarTrajectory, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    psi = np.unwrap(tr.psi)
    tc = np.minimum(t, tr.t[-1])  # past the end: the last pose (only used where the car is present)
    return np.interp(tc, tr.t, tr.x), np.interp(tc, tr.t, tr.y), np.interp(tc, tr.t, psi)


def pair_times(scenario: Scenario, trajs: Mapping[int, CarTrajectory]):
    """Every pair (i, j), i < j, with the common sample times at which both cars are on the map under the
    stay/leave rule (:meth:`Scenario.present`, each car's horizon ending at its last sample)."""
    ids = sorted(trajs)
    ends = {i: float(trajs[i].t[-1]) for i in ids}
    t_all = np.unique(np.concatenate([trajs[i].t for i in ids]))
    t_all = t_all[np.concatenate([[True], np.diff(t_all) > 1e-9])]
    on = {i: scenario.present(i, t_all, ends) for i in ids}
    for a_i, i in enumerate(ids):
        for j in ids[a_i + 1:]:
            yield i, j, t_all[on[i] & on[j]]


def vehicle_clearance(scenario: Scenario, trajs: Mapping[int, CarTrajectory], threshold: float):
    """Car-car distances at common times under the stay/leave rules. Returns (worst, per-pair, violations)."""
    worst: dict[str, Any] = {"value": math.inf}
    pairs: dict[str, float] = {}
    violations: list[dict[str, Any]] = []
    eps = 1e-9
    for i, j, t in pair_times(scenario, trajs):
        if t.size == 0:
            continue
        ti, tj = trajs[i], trajs[j]
        Bi = body_polygons(scenario.vehicle, *_pose_at(ti, t))
        Bj = body_polygons(scenario.vehicle, *_pose_at(tj, t))
        d = polygon_distances(Bi, Bj)
        k = int(np.argmin(d))
        pairs[f"{i}-{j}"] = float(d[k])
        if d[k] < worst["value"]:
            worst = {"value": float(d[k]), "pair": [i, j], "t": float(t[k]),
                     "after_end": [bool(t[k] > ti.t[-1] + eps), bool(t[k] > tj.t[-1] + eps)]}
        for iv in _intervals(t, d < threshold, d):
            violations.append({"pair": [i, j], **iv})
    return worst, pairs, violations


def clearance_series(scenario: Scenario, trajectories: Mapping[int, CarTrajectory] | Iterable[CarTrajectory]):
    """Clearance over time, for plots: ({car: (t, min distance to any obstacle)},
    {(i, j): (t, car-car distance)} at the common times under the stay/leave rules)."""
    trajs = _as_mapping(trajectories)
    obstacles = [np.asarray(p, float) for p in scenario.obstacles]
    static = {}
    for vid, tr in trajs.items():
        bodies = body_polygons(scenario.vehicle, tr.x, tr.y, tr.psi)
        d = np.full(len(tr.t), np.inf)
        for poly in obstacles:
            d = np.minimum(d, polygon_distances(bodies, poly))
        static[vid] = (np.asarray(tr.t), d)
    pairs = {}
    for i, j, t in pair_times(scenario, trajs):
        if t.size:
            d = polygon_distances(body_polygons(scenario.vehicle, *_pose_at(trajs[i], t)),
                                  body_polygons(scenario.vehicle, *_pose_at(trajs[j], t)))
            pairs[(i, j)] = (t, d)
    return static, pairs


# ------------------------------------------------------------------------------------------------------
# bounds
# ------------------------------------------------------------------------------------------------------
def check_bounds(scenario: Scenario, trajs: Mapping[int, CarTrajectory], tol: float):
    """Per car and signal: the range reached, the limit, and whether it holds within ``tol``."""
    p = scenario.vehicle
    limits = {"v": p.v, "delta": p.delta, "a": p.a, "omega": p.omega,
              "x": scenario.bounds["x"], "y": scenario.bounds["y"]}
    per_car: dict[int, dict[str, Any]] = {}
    failed: list[dict[str, Any]] = []
    for vid, tr in trajs.items():
        rows = {}
        for name, (lo, hi) in limits.items():
            arr = np.asarray(getattr(tr, name))
            excess = np.maximum(lo - arr, arr - hi)
            k = int(np.argmax(excess))
            ok = bool(excess[k] <= tol)
            rows[name] = {"min": _r(arr.min()), "max": _r(arr.max()), "limit": [lo, hi], "ok": ok}
            if not ok:
                failed.append({"vehicle": vid, "signal": name, "value": _r(arr[k]), "limit": [lo, hi],
                               "excess": _r(excess[k], 9), "t": _r(tr.t[k], 4)})
        per_car[vid] = rows
    return per_car, failed


# ------------------------------------------------------------------------------------------------------
# dynamics
# ------------------------------------------------------------------------------------------------------
def _held_pieces(t: np.ndarray, u: np.ndarray, period) -> tuple[np.ndarray, np.ndarray]:
    """Piecewise-constant input: (breakpoints b_0 = t_0 < b_1 < ..., value on [b_j, b_j+1)).

    Without a period each sample holds its value until the next sample. With a period P the input is
    constant on [j P, (j + 1) P) and takes the value of the first sample at or after j P (the NLP holds its
    inputs per finite element, and an element's boundaries need not lie on the sample grid). ``period`` may
    also be the intervals' start times, increasing from 0 (elements of unequal length: one step time per
    grid step).
    """
    if period is None:
        return t[:-1], u[:-1]
    if np.ndim(period):  # the intervals' start times (elements of unequal length)
        starts = np.asarray(period, float)
        starts = starts[starts < t[-1] - 1e-9]
    else:
        starts = np.arange(0.0, t[-1] - 1e-9, period)
    k = np.minimum(np.searchsorted(t, starts - 1e-9, side="left"), len(t) - 1)
    return starts, u[k]


def integrate_inputs(tr: CarTrajectory, wheelbase: float, hold: str = "zoh", period: float | None = None,
                     rtol: float = 1e-9, atol: float = 1e-10) -> dict[str, np.ndarray]:
    """Re-simulate a car from its first sample with its own inputs.

    ``zoh``: the inputs a, omega are held piecewise constant - per sample interval, or per ``period``
    seconds from t = 0 when the producer says its inputs are constant on such intervals (see
    :func:`_held_pieces`). ``foh``: linear between samples (for inputs that are continuous). Then v and
    delta are the exact integrals of the held inputs, and (x, y, psi) are integrated by ``solve_ivp``
    (DOP853) through the bicycle model. Returns the simulated x, y, psi, v, delta at the sample times.
    """
    if hold not in HOLDS:
        raise ValueError(f"unknown hold {hold!r}: use one of {HOLDS}")
    if period is not None and np.ndim(period):
        st = np.asarray(period, float)
        if st.size == 0 or abs(st[0]) > 1e-9 or np.any(np.diff(st) <= 0):
            raise ValueError("hold start times must increase from 0")
    elif period is not None and not period > 0:
        raise ValueError(f"hold period must be positive, got {period}")
    t = np.asarray(tr.t, float)
    a, w = np.asarray(tr.a, float), np.asarray(tr.omega, float)
    n = len(t)
    if hold == "zoh":
        bp, ua = _held_pieces(t, a, period)
        _, uw = _held_pieces(t, w, period)
        ca = cw = np.zeros_like(ua)
    else:
        bp, ua, uw = t[:-1], a[:-1], w[:-1]
        h = np.diff(t)
        ca, cw = np.diff(a) / h, np.diff(w) / h
    seg = np.diff(np.append(bp, t[-1]))
    V = float(tr.v[0]) + np.concatenate([[0.0], np.cumsum(ua * seg + 0.5 * ca * seg**2)])
    D = float(tr.delta[0]) + np.concatenate([[0.0], np.cumsum(uw * seg + 0.5 * cw * seg**2)])
    m = len(bp)

    # Python floats and bisect: the ODE solver calls this with one time at a time (numpy on scalars was 0.6 s of
    # a 4-car verification's 1.1 s)
    bpl, Vl, Dl, ual, uwl = bp.tolist(), V.tolist(), D.tolist(), ua.tolist(), uw.tolist()
    cal, cwl = np.broadcast_to(ca, ua.shape).tolist(), np.broadcast_to(cw, uw.shape).tolist()

    def held(s: float) -> tuple[float, float]:
        k = min(max(bisect.bisect_right(bpl, s) - 1, 0), m - 1)
        tau = s - bpl[k]
        return (Vl[k] + ual[k] * tau + 0.5 * cal[k] * tau * tau,
                Dl[k] + uwl[k] * tau + 0.5 * cwl[k] * tau * tau)

    def rhs(s: float, z: np.ndarray) -> list[float]:
        v, d = held(s)
        return [v * math.cos(z[2]), v * math.sin(z[2]), v * math.tan(d) / wheelbase]

    step = float(np.min(seg)) if period is None else min(float(np.max(np.diff(t))), float(np.min(seg)) if
                                                          np.ndim(period) else period)
    sol = solve_ivp(rhs, (t[0], t[-1]), [tr.x[0], tr.y[0], tr.psi[0]], method="DOP853", t_eval=t,
                    rtol=rtol, atol=atol, max_step=max(step, 1e-6) * 4)
    if not sol.success or sol.y.shape[1] != n:
        raise RuntimeError(f"car {tr.id}: the ODE solver failed: {sol.message}")
    v_s, d_s = np.array([held(s) for s in t.tolist()]).reshape(-1, 2).T
    return {"x": sol.y[0], "y": sol.y[1], "psi": sol.y[2], "v": v_s, "delta": d_s}


def check_dynamics(scenario: Scenario, trajs: Mapping[int, CarTrajectory], hold: str,
                   period: float | None = None):
    per_car: dict[int, dict[str, Any]] = {}
    for vid, tr in trajs.items():
        sim = integrate_inputs(tr, scenario.vehicle.wheelbase, hold=hold, period=period)
        pos = np.hypot(sim["x"] - tr.x, sim["y"] - tr.y)
        k = int(np.argmax(pos))
        per_car[vid] = {"max_drift": float(pos[k]), "t": _r(tr.t[k], 4),
                        "max_heading_drift": _r(np.max(np.abs(sim["psi"] - np.unwrap(tr.psi)))),
                        "max_v_drift": _r(np.max(np.abs(sim["v"] - tr.v))),
                        "max_delta_drift": _r(np.max(np.abs(sim["delta"] - tr.delta)))}
    return per_car


def check_kinematics(scenario: Scenario, trajs: Mapping[int, CarTrajectory], v_tol: float = 0.05,
                     yaw_tol: float = 0.05) -> dict[int, dict[str, Any]]:
    """Whether each car's v and delta agree with the motion of its poses (see the module docstring).

    Per car: the largest speed error (|mean v - displacement along the heading / h|), sideways speed and
    heading-rate error (|dpsi / h - v tan(delta) / wheelbase|), each with the time of its interval, the
    tolerances on the worst intervals, and ``ok``."""
    p = scenario.vehicle
    a_span, w_span = p.a[1] - p.a[0], p.omega[1] - p.omega[0]
    v_abs = max(abs(p.v[0]), abs(p.v[1]))
    d_abs = max(abs(p.delta[0]), abs(p.delta[1]))
    yaw_kink = (w_span * v_abs / math.cos(d_abs) ** 2 + a_span * math.tan(d_abs)) / (8 * p.wheelbase)
    out: dict[int, dict[str, Any]] = {}
    for vid, tr in trajs.items():
        t = np.asarray(tr.t, float)
        h = np.diff(t)
        psi = np.unwrap(np.asarray(tr.psi, float))
        dx, dy = np.diff(np.asarray(tr.x, float)), np.diff(np.asarray(tr.y, float))
        pm = 0.5 * (psi[1:] + psi[:-1])
        along = (dx * np.cos(pm) + dy * np.sin(pm)) / h
        side = (-dx * np.sin(pm) + dy * np.cos(pm)) / h
        vm = 0.5 * (np.asarray(tr.v[1:]) + np.asarray(tr.v[:-1]))
        dm = 0.5 * (np.asarray(tr.delta[1:]) + np.asarray(tr.delta[:-1]))
        v_err = np.maximum(np.abs(vm - along), np.abs(side))
        yaw_err = np.abs(np.diff(psi) / h - vm * np.tan(dm) / p.wheelbase)
        tol_v = v_tol + a_span * h / 8
        tol_yaw = yaw_tol + yaw_kink * h
        kv, ky = int(np.argmax(v_err / tol_v)), int(np.argmax(yaw_err / tol_yaw))
        out[vid] = {"max_speed_error": float(v_err.max()), "max_side_speed": float(np.abs(side).max()),
                    "max_yaw_rate_error": float(yaw_err.max()),
                    "t_speed": _r(t[kv], 4), "t_yaw_rate": _r(t[ky], 4),
                    "speed_tol": _r(tol_v[kv]), "yaw_rate_tol": _r(tol_yaw[ky]),
                    "ok": bool(v_err[kv] <= tol_v[kv] and yaw_err[ky] <= tol_yaw[ky])}
    return out


# ------------------------------------------------------------------------------------------------------
# goals
# ------------------------------------------------------------------------------------------------------
def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def check_goals(scenario: Scenario, trajs: Mapping[int, CarTrajectory], *, heading_tol: float,
                v_tol: float, delta_tol: float, tol: float = 1e-6) -> dict[int, dict[str, Any]]:
    """Whether each car ends with its axles in its goal cells, aligned and at rest."""
    L = scenario.cell_size
    out: dict[int, dict[str, Any]] = {}
    for vid, tr in trajs.items():
        goal = scenario.car(vid).goal
        x, y, psi = float(tr.x[-1]), float(tr.y[-1]), float(tr.psi[-1])
        fx, fy = (float(q) for q in front_axle(scenario.vehicle, x, y, psi))

        def inside(px: float, py: float, cell: tuple[int, int]) -> bool:
            return (cell[0] * L - tol <= px <= (cell[0] + 1) * L + tol
                    and cell[1] * L - tol <= py <= (cell[1] + 1) * L + tol)

        _, _, goal_psi = scenario.nominal_pose(goal)
        herr = abs(_wrap(psi - goal_psi))
        row = {"rear_in_back_cell": inside(x, y, goal.back),
               "front_in_front_cell": inside(fx, fy, goal.front),
               "heading_error": _r(herr), "heading_ok": herr <= heading_tol,
               "v_end": _r(tr.v[-1]), "delta_end": _r(tr.delta[-1]),
               "at_rest": abs(float(tr.v[-1])) <= v_tol and abs(float(tr.delta[-1])) <= delta_tol,
               "end_pose": [_r(x), _r(y), _r(psi)], "end_time": _r(tr.t[-1], 4)}
        row["ok"] = bool(row["rear_in_back_cell"] and row["front_in_front_cell"] and row["heading_ok"]
                         and row["at_rest"])
        out[vid] = row
    return out


def check_starts(scenario: Scenario, trajs: Mapping[int, CarTrajectory], tol: float = 1e-3):
    """Whether each car's first sample is its start: the nominal pose of its start cells, at rest."""
    out: dict[int, dict[str, Any]] = {}
    for vid, tr in trajs.items():
        x, y, psi = scenario.nominal_pose(scenario.car(vid).start)
        pos_err = math.hypot(float(tr.x[0]) - x, float(tr.y[0]) - y)
        psi_err = abs(_wrap(float(tr.psi[0]) - psi))
        rest = max(abs(float(tr.v[0])), abs(float(tr.delta[0])))
        out[vid] = {"position_error": _r(pos_err), "heading_error": _r(psi_err), "v0_delta0": _r(rest),
                    "ok": bool(pos_err <= tol and psi_err <= tol and rest <= tol)}
    return out


# ------------------------------------------------------------------------------------------------------
# the report
# ------------------------------------------------------------------------------------------------------
def _as_mapping(trajs: Mapping[int, CarTrajectory] | Iterable[CarTrajectory]) -> dict[int, CarTrajectory]:
    if isinstance(trajs, Mapping):
        return {int(k): v for k, v in trajs.items()}
    return {tr.id: tr for tr in trajs}


def verify(scenario: Scenario, trajectories: Mapping[int, CarTrajectory] | Iterable[CarTrajectory],
           d_min: float = 0.05, Ts: float | None = None, **options: Any) -> dict[str, Any]:
    """Verify trajectories; returns the report (see the module docstring). Options: see ``DEFAULTS``."""
    unknown = set(options) - set(DEFAULTS)
    if unknown:
        raise TypeError(f"verify: unknown option(s) {sorted(unknown)}; known: {sorted(DEFAULTS)}")
    opt = {**DEFAULTS, **options}
    trajs = _as_mapping(trajectories)
    _check_arrays(scenario, trajs)
    problems: list[str] = []

    max_dt = max(float(np.max(np.diff(tr.t))) for tr in trajs.values())
    sampling_ok = True
    if Ts is None:
        problems.append("Ts not given: the sampling density (>= 20 samples per RL step) was not checked")
    elif max_dt > Ts / SAMPLES_PER_STEP + 1e-9:
        sampling_ok = False
        problems.append(f"sampling too coarse: largest step {max_dt:.4g} s > Ts/{SAMPLES_PER_STEP} = "
                        f"{Ts / SAMPLES_PER_STEP:.4g} s (resample the trajectories finer, e.g. dt = "
                        f"{Ts / SAMPLES_PER_STEP:.3g})")
    threshold = d_min - opt["clearance_tol"]

    s_worst, s_per_car, s_viol = static_clearance(scenario, trajs, threshold)
    v_worst, v_pairs, v_viol = vehicle_clearance(scenario, trajs, threshold)
    b_per_car, b_failed = check_bounds(scenario, trajs, opt["bound_tol"])
    dyn = check_dynamics(scenario, trajs, opt["hold"], opt["hold_period"])
    kin = check_kinematics(scenario, trajs, opt["kin_v_tol"], opt["kin_yaw_tol"])
    goals = check_goals(scenario, trajs, heading_tol=opt["heading_tol"], v_tol=opt["goal_v_tol"],
                        delta_tol=opt["goal_delta_tol"], tol=opt["bound_tol"])
    starts = check_starts(scenario, trajs)
    starts_ok = all(st["ok"] for st in starts.values())
    for vid, st in starts.items():
        if not st["ok"]:
            problems.append(f"car {vid} does not start at its start pose at rest (position error "
                            f"{st['position_error']} m, heading error {st['heading_error']} rad, "
                            f"max |v|, |delta| {st['v0_delta0']})")
    missing = sorted({v.id for v in scenario.vehicles} - set(trajs))
    if missing:
        problems.append(f"no trajectory for car(s) {missing}")

    min_static = s_worst["value"]
    min_vehicles = v_worst["value"] if v_pairs else None
    max_drift = max(d["max_drift"] for d in dyn.values())
    static_ok = min_static >= threshold
    vehicles_ok = min_vehicles is None or min_vehicles >= threshold
    bounds_ok = not b_failed
    drift_ok = max_drift < opt["drift_tol"]
    goals_ok = all(g["ok"] for g in goals.values()) and not missing
    kinematics_ok = all(k["ok"] for k in kin.values())
    max_speed_error = max(k["max_speed_error"] for k in kin.values())
    max_yaw_rate_error = max(k["max_yaw_rate_error"] for k in kin.values())
    if not static_ok:
        problems.append(f"car {s_worst['vehicle']} comes within {min_static:.4f} m of obstacle "
                        f"{s_worst['obstacle']} at t = {s_worst['t']:.2f} s (d_min = {d_min})")
    if not vehicles_ok:
        i, j = v_worst["pair"]
        problems.append(f"cars {i} and {j} come within {min_vehicles:.4f} m at t = {v_worst['t']:.2f} s "
                        f"(d_min = {d_min})")
    for f in b_failed[:5]:
        problems.append(f"car {f['vehicle']}: {f['signal']} = {f['value']} outside {f['limit']} at "
                        f"t = {f['t']} s")
    if not drift_ok:
        vid = max(dyn, key=lambda k: dyn[k]["max_drift"])
        problems.append(f"car {vid}: integrating its inputs drifts {max_drift:.3f} m from its positions "
                        f"(t = {dyn[vid]['t']} s; limit {opt['drift_tol']} m)")
    for vid, k in kin.items():
        if not k["ok"]:
            problems.append(f"car {vid}: v and delta disagree with its poses (speed error "
                            f"{k['max_speed_error']:.3f} m/s near t = {k['t_speed']} s, tolerance {k['speed_tol']}; "
                            f"heading-rate error {k['max_yaw_rate_error']:.3f} rad/s near t = {k['t_yaw_rate']} s, "
                            f"tolerance {k['yaw_rate_tol']})")
    for vid, g in goals.items():
        if not g["ok"]:
            why = [k for k in ("rear_in_back_cell", "front_in_front_cell", "heading_ok", "at_rest")
                   if not g[k]]
            problems.append(f"car {vid} does not end in its goal: {', '.join(why)} failed")

    passed = bool(sampling_ok and static_ok and vehicles_ok and bounds_ok and drift_ok and goals_ok and starts_ok
                  and kinematics_ok)
    p = scenario.vehicle
    motion = 0.0
    for tr in trajs.values():
        step = np.hypot(np.diff(tr.x), np.diff(tr.y)) + np.abs(np.diff(np.unwrap(tr.psi))) * body_radius(p)
        motion = max(motion, float(step.max()))
    per_car = {}
    for vid in trajs:
        per_car[str(vid)] = {"min_clearance_static": _r(s_per_car[vid]),
                             "max_drift": _r(dyn[vid]["max_drift"]),
                             "bounds_ok": all(r["ok"] for r in b_per_car[vid].values()),
                             "goal_ok": goals[vid]["ok"], "end_time": _r(trajs[vid].t[-1], 4),
                             "on_arrival": scenario.car(vid).on_arrival,
                             "dynamics": dyn[vid], "kinematics": {k: (_r(v) if isinstance(v, float) else v)
                                                                  for k, v in kin[vid].items()},
                             "bounds": b_per_car[vid], "goal": goals[vid],
                             "start": starts[vid]}
    worst_static = {k: (_r(v) if isinstance(v, float) else v) for k, v in s_worst.items()}
    worst_vehicles = ({k: (_r(v) if isinstance(v, float) else v) for k, v in v_worst.items()}
                      if v_pairs else None)
    return {
        "passed": passed,
        "min_clearance_static": _r(min_static),
        "min_clearance_vehicles": _r(min_vehicles),
        "max_drift": _r(max_drift),
        "bounds_ok": bounds_ok,
        "goals_ok": goals_ok,
        "sampling_ok": sampling_ok,
        "starts_ok": starts_ok,
        "drift_ok": drift_ok,
        "kinematics_ok": kinematics_ok,
        "max_speed_error": _r(max_speed_error),
        "max_yaw_rate_error": _r(max_yaw_rate_error),
        "clearance_ok": bool(static_ok and vehicles_ok),
        "d_min": d_min,
        "problems": problems,
        "details": {
            "worst_static": worst_static,
            "worst_vehicles": worst_vehicles,
            "pairs": {k: _r(v) for k, v in v_pairs.items()},
            "static_violations": s_viol[:50],
            "vehicle_violations": v_viol[:50],
            "bound_violations": b_failed[:50],
            "max_sample_step": _r(max_dt),
            "Ts": Ts,
            "sample_motion_bound": _r(motion),
            "options": opt,
            "per_car": per_car,
        },
    }


def fmt_small(x: float) -> str:
    """Four decimals, or two significant digits for tiny magnitudes (drifts of 1e-6 m)."""
    return f"{x:.4f}" if x == 0 or abs(x) >= 1e-3 else f"{x:.1e}"


def summary_lines(report: dict[str, Any], max_problems: int = 8) -> list[str]:
    """A few human-readable lines for a verification report."""
    def num(x: float | None, unit: str = " m") -> str:
        return "n/a" if x is None else fmt_small(x) + unit

    ok = "PASSED" if report["passed"] else "FAILED"
    lines = [f"verification {ok}: clearance static {num(report['min_clearance_static'])}, vehicles "
             f"{num(report['min_clearance_vehicles'])} (d_min {report.get('d_min', '?')}), max drift "
             f"{num(report['max_drift'])}, bounds {'ok' if report['bounds_ok'] else 'VIOLATED'}, goals "
             f"{'ok' if report['goals_ok'] else 'NOT REACHED'}"
             + ("" if report.get("kinematics_ok", True) else ", v/delta DISAGREE with the poses")]
    probs = report.get("problems", [])
    lines += [f"  - {p}" for p in probs[:max_problems]]
    if len(probs) > max_problems:
        lines.append(f"  - ... and {len(probs) - max_problems} more (see the report's problems and details)")
    return lines
