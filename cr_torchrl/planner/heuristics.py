"""Per-car pose tables, single-car moves through the grid core, and BFS distances.

A car's pose is its (front, back) pair of free, 8-neighbouring cells: about a hundred in ``parking_4v``.
Everything the search needs per car is precomputed here once, always through :class:`GridCore` (the rules
are not re-implemented): which of the 7 actions a car can take alone from each pose (no wall block, no
diagonal squeeze between walls), where it lands, and whether that move arrives. The BFS distance from each
pose to a car's arrival is the per-car heuristic; the max over cars bounds the makespan, the sum bounds
the total moves.

The body rules (obstacle clearance, move check) act here through the core too: a move they refuse is a
collision of the car alone, so it is not a legal single-car move, and the BFS distance stays a lower bound
under them. Car-to-car clearance is the core's small translation-invariant table
(:mod:`cr_torchrl.grid.body`), so nothing here grows with the square of the number of poses.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from cr_opt.scenario import Pose2
from cr_torchrl.grid.rules import DIRS, N_ACTIONS, STOP, GridCore, GridState

UNREACHABLE = np.iinfo(np.int32).max // 4
STEP_COST = 1 << 20  # cost of a step: > any number of moves in a plan, so the makespan is compared first


@dataclass
class PoseTable:
    """Every pose of a car on the map, and the lookups between cells and pose indices."""

    front: np.ndarray  # [P, 2] int64
    back: np.ndarray  # [P, 2]
    lut: np.ndarray  # [W, H, 8] pose index from (back cell, heading), -1 if none

    @property
    def size(self) -> int:
        return len(self.front)

    def index(self, front: np.ndarray, back: np.ndarray) -> np.ndarray:
        """Pose indices of (front, back) arrays [..., 2] (both cells free and neighbours)."""
        h = GridCore.heading(front, back)
        return self.lut[back[..., 0], back[..., 1], h]

    def index_of(self, pose: Pose2) -> int:
        i = int(self.index(np.array(pose.front), np.array(pose.back)))
        if i < 0:
            raise ValueError(f"front {list(pose.front)} back {list(pose.back)} is not a pose on the map")
        return i

    def pose(self, i: int) -> Pose2:
        return Pose2(front=(int(self.front[i, 0]), int(self.front[i, 1])),
                     back=(int(self.back[i, 0]), int(self.back[i, 1])))


def pose_table(core: GridCore) -> PoseTable:
    """Every (front, back) pair of free 8-neighbouring cells, ordered by back cell (x, then y), then heading."""
    W, H = core.W, core.H
    x, y, h = (a.reshape(-1) for a in np.meshgrid(np.arange(W), np.arange(H), np.arange(8), indexing="ij"))
    backs = np.stack([x, y], -1)
    fronts = backs + DIRS[h]
    ok = ~core.wall(backs) & ~core.wall(fronts)
    lut = np.full((W, H, 8), -1, dtype=np.int64)
    lut[x[ok], y[ok], h[ok]] = np.arange(int(ok.sum()))
    return PoseTable(fronts[ok], backs[ok], lut)


def single_car_core(core: GridCore, car: int) -> GridCore:
    """The same rules with only car ``car`` on the map (the body tables come from the cache)."""
    sc = core.scenario
    # the rewards are not read from these steps; the path metric would only build its BFS tables again
    rewards = replace(core.rewards, metric="frobenius")
    return GridCore(replace(sc, vehicles=(sc.vehicles[car],)), rewards=rewards, max_steps=core.max_steps,
                    rules=core.rules)


@dataclass
class CarMoves:
    """What one car can do alone, from every pose: ``legal[P, 7]``, ``target[P, 7]``, ``arrives[P, 7]``."""

    legal: np.ndarray  # bool; Stop is always legal
    target: np.ndarray  # int64 pose index after the move (the pose itself for Stop / illegal)
    arrives: np.ndarray  # bool: the move ends on the goal (and so the car is done)
    dist: np.ndarray  # [P] int64: fewest moves from the pose to arrival (UNREACHABLE if impossible)


def car_moves(core: GridCore, table: PoseTable, car: int) -> CarMoves:
    """Step the car alone from every pose with every action in one batched core call."""
    one = single_car_core(core, car)
    P = table.size
    f = np.repeat(table.front, N_ACTIONS, axis=0)[:, None, :]  # [P*7, 1, 2]
    b = np.repeat(table.back, N_ACTIONS, axis=0)[:, None, :]
    act = np.tile(np.arange(N_ACTIONS), P)[:, None]
    st = GridState(front=f, back=b, done=np.zeros((P * N_ACTIONS, 1), bool),
                   present=np.ones((P * N_ACTIONS, 1), bool), t=np.zeros(P * N_ACTIONS, np.int64))
    res = one.step(st, act)
    ok = ~(res.collided[:, 0] | res.bounced[:, 0])
    tgt = table.index(res.state.front[:, 0], res.state.back[:, 0])
    ok &= tgt >= 0
    tgt = np.where(ok, tgt, np.repeat(np.arange(P), N_ACTIONS))
    legal = ok.reshape(P, N_ACTIONS)
    legal[:, STOP] = True
    target = tgt.reshape(P, N_ACTIONS)
    target[~legal] = np.arange(P)[:, None].repeat(N_ACTIONS, 1)[~legal]
    arrives = (res.terminated[:, 0].reshape(P, N_ACTIONS)) & legal
    arrives[:, STOP] = False
    return CarMoves(legal=legal, target=target, arrives=arrives, dist=_arrival_distance(legal, target, arrives))


def _arrival_distance(legal: np.ndarray, target: np.ndarray, arrives: np.ndarray) -> np.ndarray:
    """BFS backwards from the arriving moves: dist[p] = fewest moves from p until the car arrives."""
    P = legal.shape[0]
    preds: list[list[int]] = [[] for _ in range(P)]
    for p, a in zip(*np.nonzero(legal)):
        if a != STOP and not arrives[p, a]:
            preds[target[p, a]].append(int(p))
    dist = np.full(P, UNREACHABLE, dtype=np.int64)
    queue: deque[int] = deque()
    for p in np.nonzero(arrives.any(1))[0]:
        dist[p] = 1
        queue.append(int(p))
    while queue:
        q = queue.popleft()
        for p in preds[q]:
            if dist[p] == UNREACHABLE:
                dist[p] = dist[q] + 1
                queue.append(p)
    return dist

