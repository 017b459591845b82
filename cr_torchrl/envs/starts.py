"""Where training episodes start: the scenario's start, or (``random_start`` > 0) exploring starts.

With exploring starts each car, independently with probability ``p``, begins at a random pose instead of
its scenario start: a pose from which it can arrive alone under the env's rules (the planner's single-car
BFS) and that is not its goal. A configuration is kept only if it breaks no rule of the core (no shared
cell, no X-crossing, the body clearances of ``rules="body"``); a copy that finds none within a few draws
starts at the scenario's start. The policy then sees how to get home from states that epsilon-greedy
exploration from the one start reaches rarely (a car at the far end of a dead end, or out of the way of
another car), while greedy evaluation and ``cr-rollout`` always start at the scenario's start.
"""

from __future__ import annotations

import numpy as np

from cr_torchrl.grid.rules import GridCore, GridState

TRIES = 8  # draws per copy before it falls back to the scenario's start


class StartSampler:
    """``reset(batch)``: the start states of ``batch`` copies of ``core``'s scenario."""

    def __init__(self, core: GridCore, p: float = 0.0, seed: int = 0):
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"random_start must lie in [0, 1], got {p!r}")
        self.core, self.p = core, float(p)
        self.rng = np.random.default_rng(seed)
        self.front: list[np.ndarray] = []  # per car: [P_i, 2] candidate poses
        self.back: list[np.ndarray] = []
        if self.p > 0.0:
            self._candidates()

    def _candidates(self) -> None:
        from cr_torchrl.planner.heuristics import UNREACHABLE, car_moves, pose_table

        core = self.core
        table = pose_table(core)
        alone = ~core.too_near_obstacle(table.front, table.back)  # the obstacle rule of the pose itself
        for i in range(core.n):
            dist = car_moves(core, table, i).dist
            goal = (table.front == core.goal_front[i]).all(-1) & (table.back == core.goal_back[i]).all(-1)
            ok = alone & (dist < UNREACHABLE) & ~goal
            self.front.append(table.front[ok])
            self.back.append(table.back[ok])

    def seed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self, batch: int) -> GridState:
        core = self.core
        state = core.reset(batch)
        if self.p == 0.0:
            return state
        todo = np.arange(batch)
        for _ in range(TRIES):
            if not len(todo):
                break
            f, b = state.front[todo].copy(), state.back[todo].copy()
            move = self.rng.random((len(todo), core.n)) < self.p
            for i in range(core.n):
                k = np.nonzero(move[:, i])[0]
                if len(k) and len(self.front[i]):
                    pick = self.rng.integers(0, len(self.front[i]), len(k))
                    f[k, i], b[k, i] = self.front[i][pick], self.back[i][pick]
            present = np.ones((len(todo), core.n), dtype=bool)
            bad = core.colliding(f, b, present).any(1) | core.too_close(f, b, present).any((1, 2))
            keep = todo[~bad]
            state.front[keep], state.back[keep] = f[~bad], b[~bad]
            todo = todo[bad]
        return state
