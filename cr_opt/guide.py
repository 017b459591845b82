"""From a car's grid strategy to the data of its continuous problem: strategy-guided squares, nominal poses,
motion directions, start state and final region."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from cr_opt.config import OptConfig
from cr_opt.scenario import Pose2, Scenario

Square = tuple[float, float, float, float]  # (xmin, xmax, ymin, ymax)


def cell_square(scenario: Scenario, cell: tuple[int, int], shrink: float = 0.0) -> Square:
    """The cell [x L, (x+1) L] x [y L, (y+1) L], shrunk inward by ``shrink`` on every side."""
    L = scenario.cell_size
    if not 0 <= shrink < L / 2:
        raise ValueError(f"shrink: {shrink} must be in [0, {L / 2}) for cell size {L}")
    x, y = cell
    return (x * L + shrink, (x + 1) * L - shrink, y * L + shrink, (y + 1) * L - shrink)


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def step_direction(prev: Pose2, nxt: Pose2) -> int:
    """+1 forward (new back = old front), -1 backward (new front = old back), 0 stop."""
    if nxt == prev:
        return 0
    if nxt.back == prev.front:
        return 1
    if nxt.front == prev.back:
        return -1
    raise ValueError(f"{prev} -> {nxt} is not a grid move")


@dataclass
class CarGuide:
    """Everything a single-car stage needs about one car."""

    id: int
    K: int  # number of RL steps
    back: list[Square]  # shrunk square for the rear axle at t = k Ts, k = 0..K
    front: list[Square]  # shrunk square for the front axle
    nominal: np.ndarray  # (K+1, 3) nominal rear-axle poses, headings unwrapped along the strategy
    directions: list[int]  # per step k -> k+1: +1, -1, 0
    z0: np.ndarray  # start state (x, y, psi, v=0, delta=0)
    goal_back_cell: Square  # unshrunk goal back cell (the paper's Table 1 box)
    goal_back: Square  # shrunk goal squares (the authors' final condition)
    goal_front: Square
    goal_psi: float  # goal heading, unwrapped consistently with the nominal headings
    on_arrival: str
    arrived: bool = True  # the strategy ends at the goal (else no final region, only rest)
    ends: bool = True  # the guide's last state ends the strategy: final condition and rest (a piece may not)


def car_guide(scenario: Scenario, states: list[Pose2], vid: int, config: OptConfig) -> CarGuide:
    """Guide data for car ``vid`` following ``states`` (states[0] = start, one entry per RL step)."""
    if not states:
        raise ValueError(f"car {vid}: empty strategy")
    car = next(v for v in scenario.vehicles if v.id == vid)
    raw = np.array([scenario.nominal_pose(s) for s in states], float)
    psi = raw[:, 2].copy()
    for k in range(1, len(psi)):  # unwrap: consecutive headings differ by at most pi/4
        psi[k] = psi[k - 1] + wrap(raw[k, 2] - psi[k - 1])
    nominal = np.column_stack([raw[:, :2], psi])
    dirs = []
    for k in range(1, len(states)):
        try:
            dirs.append(step_direction(states[k - 1], states[k]))
        except ValueError as e:
            raise ValueError(f"car {vid}, step {k}: {e}") from None
    gx, gy, gpsi = scenario.nominal_pose(car.goal)
    goal_psi = psi[-1] + wrap(gpsi - psi[-1])
    sh = config.shrink
    return CarGuide(
        id=vid, K=len(states) - 1,
        back=[cell_square(scenario, s.back, sh) for s in states],
        front=[cell_square(scenario, s.front, sh) for s in states],
        nominal=nominal, directions=dirs,
        z0=np.array([nominal[0, 0], nominal[0, 1], nominal[0, 2], 0.0, 0.0]),
        goal_back_cell=cell_square(scenario, car.goal.back, 0.0),
        goal_back=cell_square(scenario, car.goal.back, sh),
        goal_front=cell_square(scenario, car.goal.front, sh),
        goal_psi=float(goal_psi), on_arrival=car.on_arrival, arrived=states[-1] == car.goal,
    )


def guide_piece(guide: CarGuide, k0: int, k1: int, z0: np.ndarray | None = None) -> CarGuide:
    """The piece of ``guide`` from state k0 to state min(k1, K) (none left: the car stands at its last
    state, K = 0). It ends the strategy only where it reaches state K; ``z0`` (a full state) is where the
    piece starts, if known."""
    k0 = min(k0, guide.K)
    k1 = max(k0, min(k1, guide.K))
    ends = k1 == guide.K
    return replace(guide, K=k1 - k0, back=guide.back[k0:k1 + 1], front=guide.front[k0:k1 + 1],
                   nominal=guide.nominal[k0:k1 + 1], directions=guide.directions[k0:k1],
                   z0=guide.z0 if z0 is None else np.asarray(z0, float).copy(),
                   arrived=guide.arrived and ends, ends=ends)
