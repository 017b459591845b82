"""The grid-world rules, written once as a batched numpy core.

Every consumer (the PettingZoo env, the batched TorchRL env, the planner, the replay check) steps cars
through :meth:`GridCore.step`. Arrays carry a leading batch dimension ``B`` (independent copies of the same
scenario) and a car dimension ``n``. numpy rather than torch: at the batch sizes used here (1 for the
PettingZoo env, up to a few thousand joint moves for the planner) numpy's per-call overhead is several
times lower, and the batched env hands the arrays to torch without copying.

Rules (shared/reference/parking_4v.md, section 3), per step, for every car that is still driving:

1. Apply the action. A move whose new front or back cell is a wall or off the map is not made: the car
   stays and gets ``r_c`` ("blocked").
2. Every car gets ``r_t``; then exactly one of: Stop gets ``r_s`` (a stopped car is not checked for
   collision or goal); a collision (a shared cell, or a diagonal car whose two other block cells are both
   held by one other car, or are both walls) gets ``r_c`` and marks the car; otherwise a car on its goal
   cells gets ``r_eta`` and is done.
3. Marked cars bounce back to their cells before the step (the reverse action exactly undoes a move).
4. If any car bounced, every unmarked moving car is checked once more against the new configuration, and
   one that now collides also bounces back, without penalty. The pass is not repeated. A car that reached
   its goal and is bounced here loses the arrival.
5. Every car gets ``r_d * d(s, eta)`` after the bounces (``frobenius``: the paper; ``center``: the distance
   between the midpoints of the front and back cells, as in the authors' code).
6. The episode truncates after ``max_steps`` steps.
7. A car that arrived under ``leave`` disappears; under ``stay`` it remains an obstacle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cr_opt.scenario import Scenario

ACTION_NAMES = ("Stop", "FR", "F", "FL", "BL", "B", "BR")
STOP, FR, F, FL, BL, B, BR = range(7)
N_ACTIONS = 7
# +1 forward, -1 backward, 0 stop; heading change in multiples of pi/4 (L = +1, R = -1; BL swings the
# rear left, i.e. turns the heading by -pi/4)
MOVE = np.array([0, 1, 1, 1, -1, -1, -1], dtype=np.int64)
TURN = np.array([0, -1, 0, 1, -1, 0, 1], dtype=np.int64)
# unit steps for the 8 headings k * pi/4, counter-clockwise from +x
DIRS = np.array([[1, 0], [1, 1], [0, 1], [-1, 1], [-1, 0], [-1, -1], [0, -1], [1, -1]], dtype=np.int64)
# heading index from (dx + 1, dy + 1); -1 where front and back are not 8-neighbours
_HEADING_LUT = np.full((3, 3), -1, dtype=np.int64)
for _k, (_dx, _dy) in enumerate(DIRS):
    _HEADING_LUT[_dx + 1, _dy + 1] = _k

DISTANCES = ("frobenius", "center")


def reverse_action(a):
    """The action that exactly undoes ``a``: (7 - a) mod 7."""
    return (7 - np.asarray(a)) % 7


def heading_index(front: np.ndarray, back: np.ndarray) -> np.ndarray:
    """Heading in multiples of pi/4 from the back cell to the front cell."""
    d = front - back
    return _HEADING_LUT[d[..., 0] + 1, d[..., 1] + 1]


def apply_action(front: np.ndarray, back: np.ndarray, action) -> tuple[np.ndarray, np.ndarray]:
    """Kinematics of one action, ignoring walls and other cars: the new (front, back) cells."""
    action = np.asarray(action)
    h = heading_index(front, back)
    d = DIRS[(h + TURN[action]) % 8]
    move = MOVE[action][..., None]
    nf = np.where(move > 0, front + d, np.where(move < 0, back, front))
    nb = np.where(move > 0, front, np.where(move < 0, back - d, back))
    return nf, nb


@dataclass(frozen=True)
class Rewards:
    """Reward weights (the paper's by default) and the distance term. ``scale`` multiplies the total."""

    collision: float = -1000.0
    stop: float = -10.0
    distance: float = -1.0
    time: float = -1.0
    goal: float = 10000.0
    metric: str = "frobenius"
    scale: float = 1.0

    def __post_init__(self):
        if self.metric not in DISTANCES:
            raise ValueError(f"reward.metric: unknown distance {self.metric!r}; use one of {DISTANCES}")
        if not self.scale > 0:
            raise ValueError(f"reward.scale: must be positive (it may not change what is optimised), "
                             f"got {self.scale}")


@dataclass
class GridState:
    """Batched configuration of every car. ``present`` cars hold their cells (driving, or parked)."""

    front: np.ndarray  # [B, n, 2] int64
    back: np.ndarray  # [B, n, 2] int64
    done: np.ndarray  # [B, n] bool: arrived
    present: np.ndarray  # [B, n] bool
    t: np.ndarray  # [B] int64: steps taken

    def copy(self) -> GridState:
        return GridState(self.front.copy(), self.back.copy(), self.done.copy(), self.present.copy(),
                         self.t.copy())

    @property
    def batch(self) -> int:
        return self.front.shape[0]

    def index(self, idx) -> GridState:
        return GridState(self.front[idx], self.back[idx], self.done[idx], self.present[idx], self.t[idx])

    def assign(self, mask: np.ndarray, other: GridState) -> None:
        """Overwrite the copies where ``mask`` [B] is set with ``other`` (same batch size)."""
        self.front[mask], self.back[mask] = other.front[mask], other.back[mask]
        self.done[mask], self.present[mask], self.t[mask] = other.done[mask], other.present[mask], other.t[mask]


@dataclass
class StepResult:
    state: GridState
    reward: np.ndarray  # [B, n] float32 (0 for cars that were not driving)
    terminated: np.ndarray  # [B, n] bool: arrived in this step
    truncated: np.ndarray  # [B, n] bool: still driving when the step limit was reached
    collided: np.ndarray  # [B, n] bool: penalised for a wall or a vehicle collision in this step
    bounced: np.ndarray  # [B, n] bool: moved back to its previous cells in this step
    active: np.ndarray  # [B, n] bool: was driving at the start of the step


class GridCore:
    """The rules for one scenario, applied to a batch of independent copies."""

    def __init__(self, scenario: Scenario, rewards: Rewards | None = None, max_steps: int = 500):
        if max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}")
        self.scenario = scenario
        self.rewards = rewards or Rewards()
        self.max_steps = int(max_steps)
        self.n = scenario.n_vehicles
        self.W, self.H = scenario.width, scenario.height
        walls = np.ones((self.W + 2, self.H + 2), dtype=bool)  # a ring of wall stands for "off the map"
        walls[1:-1, 1:-1] = np.array(scenario.wall_grid(), dtype=bool)
        self._walls_flat = walls.reshape(-1)
        self.start_front = np.array([v.start.front for v in scenario.vehicles], dtype=np.int64)
        self.start_back = np.array([v.start.back for v in scenario.vehicles], dtype=np.int64)
        self.goal_front = np.array([v.goal.front for v in scenario.vehicles], dtype=np.int64)
        self.goal_back = np.array([v.goal.back for v in scenario.vehicles], dtype=np.int64)
        self.stay = np.array([v.on_arrival == "stay" for v in scenario.vehicles], dtype=bool)
        self._eye = np.eye(self.n, dtype=bool)

    # -- helpers ---------------------------------------------------------------------------------------
    def _cid(self, cell: np.ndarray) -> np.ndarray:
        """Flat index into the padded wall grid; valid for cells at most one off the map."""
        return (cell[..., 0] + 1) * (self.H + 2) + (cell[..., 1] + 1)

    def wall(self, cell: np.ndarray) -> np.ndarray:
        c = np.clip(cell, -1, [self.W, self.H])
        return self._walls_flat[self._cid(c)]

    def reset(self, batch: int = 1) -> GridState:
        n = self.n
        return GridState(
            front=np.broadcast_to(self.start_front, (batch, n, 2)).copy(),
            back=np.broadcast_to(self.start_back, (batch, n, 2)).copy(),
            done=np.zeros((batch, n), dtype=bool),
            present=np.ones((batch, n), dtype=bool),
            t=np.zeros(batch, dtype=np.int64),
        )

    heading = staticmethod(heading_index)
    apply = staticmethod(apply_action)

    def colliding(self, front: np.ndarray, back: np.ndarray, present: np.ndarray) -> np.ndarray:
        """[B, n]: car i shares a cell with another present car, or is X-crossed (by a car or walls)."""
        cf, cb = self._cid(front), self._cid(back)
        other = present[:, None, :] & ~self._eye
        Fi, Bi = cf[:, :, None], cb[:, :, None]
        Fo, Bo = cf[:, None, :], cb[:, None, :]
        shared = (((Fi == Fo) | (Fi == Bo) | (Bi == Fo) | (Bi == Bo)) & other).any(-1)
        diag = (front[..., 0] != back[..., 0]) & (front[..., 1] != back[..., 1])
        c1 = self._cid(np.stack([front[..., 0], back[..., 1]], -1))
        c2 = self._cid(np.stack([back[..., 0], front[..., 1]], -1))
        c1e, c2e = c1[:, :, None], c2[:, :, None]
        crossed = ((((c1e == Fo) & (c2e == Bo)) | ((c1e == Bo) & (c2e == Fo))) & other).any(-1)
        walled = self._walls_flat[c1] & self._walls_flat[c2]
        return shared | (diag & (crossed | walled))

    def distance(self, front: np.ndarray, back: np.ndarray) -> np.ndarray:
        if self.rewards.metric == "frobenius":
            d2 = ((front - self.goal_front) ** 2).sum(-1) + ((back - self.goal_back) ** 2).sum(-1)
            return np.sqrt(d2)
        mid = (front + back) / 2.0
        gmid = (self.goal_front + self.goal_back) / 2.0
        return np.sqrt(((mid - gmid) ** 2).sum(-1))

    def at_goal(self, front: np.ndarray, back: np.ndarray) -> np.ndarray:
        return (front == self.goal_front).all(-1) & (back == self.goal_back).all(-1)

    # -- the step --------------------------------------------------------------------------------------
    def step(self, state: GridState, action: np.ndarray) -> StepResult:
        """One simultaneous step of every copy. Actions of cars that are not driving are ignored."""
        r = self.rewards
        action = np.asarray(action, dtype=np.int64)
        if action.shape != state.done.shape:
            raise ValueError(f"actions must have shape {state.done.shape}, got {action.shape}")
        if action.size and (action.min() < 0 or action.max() >= N_ACTIONS):
            raise ValueError(f"actions must be in [0, {N_ACTIONS}), got {action.min()}..{action.max()}")
        active = ~state.done & (state.t < self.max_steps)[:, None]
        act = np.where(active, action, STOP)
        front, back = state.front, state.back

        # 1. kinematics; moves into walls are not made
        nf, nb = self.apply(front, back, act)
        moving = act != STOP
        blocked = moving & (self.wall(nf) | self.wall(nb))
        keep = blocked[..., None]
        nf, nb = np.where(keep, front, nf), np.where(keep, back, nb)

        # 2. stop / collision / goal, on the configuration after everyone moved
        check = active & moving
        marked = check & self.colliding(nf, nb, state.present)
        reached = check & ~marked & self.at_goal(nf, nb)

        # 3. marked cars bounce back
        nf, nb = np.where(marked[..., None], front, nf), np.where(marked[..., None], back, nb)
        # 4. one more pass over the unmarked moving cars (only a bounce can create a new overlap)
        second = np.zeros_like(marked)
        if marked.any():
            second = check & ~marked & self.colliding(nf, nb, state.present)
            nf, nb = np.where(second[..., None], front, nf), np.where(second[..., None], back, nb)
            reached &= ~second

        # 5. rewards, the distance after the bounces
        reward = (r.time + r.collision * (blocked.astype(np.float64) + marked)
                  + r.stop * (active & ~moving) + r.goal * reached
                  + r.distance * self.distance(nf, nb))
        reward = np.where(active, reward * r.scale, 0.0).astype(np.float32)

        done = state.done | reached
        t = state.t + 1
        truncated = active & ~done & (t >= self.max_steps)[:, None]
        present = ~done | self.stay
        new = GridState(front=np.where(active[..., None], nf, front), back=np.where(active[..., None], nb, back),
                        done=done, present=present, t=t)
        return StepResult(state=new, reward=reward, terminated=reached, truncated=truncated,
                          collided=blocked | marked, bounced=marked | second, active=active)
