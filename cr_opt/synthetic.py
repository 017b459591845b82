"""Hand-made, analytically known trajectories and results: test fixtures and demos for the I/O side.

Nothing here solves an NLP. :func:`simulate` integrates the kinematic bicycle exactly (fine RK4 substeps)
under zero-order-held inputs, so its arrays are consistent with their own inputs; :func:`straight_drive`
builds a rest-to-rest drive along the heading with a trapezoidal speed profile whose switching times lie on
the sample grid; :func:`parked` is a car standing still. :func:`make_result` wraps trajectories into an
:class:`~cr_opt.result.OptResult`, as ``cr_opt.solve.solve`` would return it.
"""

from __future__ import annotations

import math

import numpy as np

from cr_opt.result import CarTrajectory, OptResult, StageRecord
from cr_opt.scenario import Scenario
from cr_opt.strategies import Strategies


def _grid(T: float, dt: float) -> np.ndarray:
    n = int(round(T / dt))
    return np.arange(n + 1) * dt


def simulate(vid: int, x0: float, y0: float, psi0: float, a: np.ndarray, omega: np.ndarray, dt: float,
             wheelbase: float = 2.5, v0: float = 0.0, delta0: float = 0.0,
             substeps: int = 40) -> CarTrajectory:
    """Integrate the bicycle from rest (or v0, delta0) with a[k], omega[k] held on [k dt, (k+1) dt)."""
    a, omega = np.asarray(a, float), np.asarray(omega, float)
    n = len(a)
    z = np.zeros((n, 5))
    z[0] = [x0, y0, psi0, v0, delta0]
    h = dt / substeps

    def f(s: np.ndarray, ak: float, wk: float) -> np.ndarray:
        v, psi = s[3], s[2]
        return np.array([v * math.cos(psi), v * math.sin(psi), v * math.tan(s[4]) / wheelbase, ak, wk])

    for k in range(n - 1):
        s = z[k].copy()
        for _ in range(substeps):
            k1 = f(s, a[k], omega[k])
            k2 = f(s + h / 2 * k1, a[k], omega[k])
            k3 = f(s + h / 2 * k2, a[k], omega[k])
            k4 = f(s + h * k3, a[k], omega[k])
            s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        z[k + 1] = s
    t = np.arange(n) * dt
    return CarTrajectory(id=vid, t=t, x=z[:, 0], y=z[:, 1], psi=z[:, 2], v=z[:, 3], delta=z[:, 4],
                         a=a.copy(), omega=omega.copy())


def straight_drive(vid: int, start: tuple[float, float, float], distance: float, *, dt: float = 0.05,
                   accel: float = 1.0, v_max: float = 2.0, t0: float = 0.0) -> CarTrajectory:
    """A rest-to-rest straight drive of ``distance`` metres (negative: reversing) along heading start[2].

    Accelerate at ``accel`` to ``v_max``, cruise, brake at ``-accel``; the switching times are rounded onto
    the sample grid and the cruise speed adjusted so the distance is exact. ``t0`` seconds of standing still
    come first. Positions are the exact integrals of the zero-order-held accelerations.
    """
    x0, y0, psi = start
    sgn = 1.0 if distance >= 0 else -1.0
    dist = abs(distance)
    n_acc = max(1, int(round(v_max / accel / dt)))
    # cruise time so that v_c (n_acc dt) + v_c * t_c = dist with v_c = accel * n_acc * dt
    v_c = accel * n_acc * dt
    while v_c * n_acc * dt > dist:  # too short for full acceleration: accelerate for fewer samples
        n_acc -= 1
        v_c = accel * n_acc * dt
    n_cru = int(round((dist - v_c * n_acc * dt) / v_c / dt)) if n_acc else 0
    # scale the acceleration so the distance comes out exactly
    acc = dist / ((n_acc * dt) ** 2 + n_acc * dt * n_cru * dt) if n_acc else 0.0
    n_wait = int(round(t0 / dt))
    prof = np.concatenate([np.zeros(n_wait), np.full(n_acc, acc), np.zeros(n_cru), np.full(n_acc, -acc),
                           [0.0]])
    a = sgn * prof
    t = np.arange(len(a)) * dt
    v = np.concatenate([[0.0], np.cumsum(a[:-1] * dt)])
    s = np.concatenate([[0.0], np.cumsum(v[:-1] * dt + 0.5 * a[:-1] * dt * dt)])
    v[-1] = 0.0
    z = np.zeros_like(t)
    return CarTrajectory(id=vid, t=t, x=x0 + s * math.cos(psi), y=y0 + s * math.sin(psi),
                         psi=np.full_like(t, psi), v=v, delta=z.copy(), a=a, omega=z.copy())


def parked(vid: int, pose: tuple[float, float, float], T: float, dt: float = 0.05) -> CarTrajectory:
    """A car standing still at ``pose`` for T seconds."""
    t = _grid(T, dt)
    z = np.zeros_like(t)
    return CarTrajectory(id=vid, t=t, x=np.full_like(t, pose[0]), y=np.full_like(t, pose[1]),
                         psi=np.full_like(t, pose[2]), v=z.copy(), delta=z.copy(), a=z.copy(), omega=z.copy())


def make_result(scenario: Scenario, trajectories: dict[int, CarTrajectory], *, Ts: float = 2.0,
                dt: float = 0.05, status: str = "solved", strategies: Strategies | None = None,
                stages: list[StageRecord] | None = None,
                progressive: dict[str, dict[int, CarTrajectory]] | None = None) -> OptResult:
    """An OptResult as the NLP side would hand it over (for tests and demos)."""
    if strategies is None:
        states = {v.id: [v.start, v.goal] for v in scenario.vehicles}
        strategies = Strategies(scenario=scenario, states=states,
                                arrived={v.id: True for v in scenario.vehicles}, source={"kind": "manual"})
    if stages is None:
        stages = [StageRecord(name="bezier", status="ok"),
                  StageRecord(name="joint", status="Solve_Succeeded", iterations=12, seconds=0.5,
                              objective=1.0)]
    return OptResult(scenario=scenario, strategies=strategies, status=status, Ts=Ts, dt=dt, stages=stages,
                     trajectories=dict(trajectories), progressive=progressive or {})


def lane_scenario(cars: list[dict], extra_obstacles: list | None = None) -> Scenario:
    """A two-lane road, 14 x 4 cells of 2.5 m: lanes y = 1 and y = 2, walls below and above.

    ``cars`` are scenario vehicle dicts (id, start, goal, on_arrival). The walls are the obstacles
    y in [0, 2.5] and y in [7.5, 10]: a car centred in a lane has 0.35 m to its wall, and two cars in the
    two lanes side by side have 2.5 - 1.8 = 0.7 m between them.
    """
    from cr_opt.scenario import scenario_from_dict

    obstacles = [[[0.0, 0.0], [35.0, 0.0], [35.0, 2.5], [0.0, 2.5]],
                 [[0.0, 7.5], [35.0, 7.5], [35.0, 10.0], [0.0, 10.0]]] + list(extra_obstacles or [])
    return scenario_from_dict({
        "name": "lane", "cell_size": 2.5,
        "map": ["##############", "#............#", "#............#", "##############"],
        "vehicles": cars, "obstacles": obstacles,
        "bounds": {"x": [2.5, 32.5], "y": [2.5, 7.5]},
    }, source="<lane>")


def car(vid: int, start: tuple, goal: tuple, on_arrival: str = "leave") -> dict:
    """A vehicle dict: start/goal as ((front x, y), (back x, y))."""
    return {"id": vid, "start": {"front": list(start[0]), "back": list(start[1])},
            "goal": {"front": list(goal[0]), "back": list(goal[1])}, "on_arrival": on_arrival}
