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
   between the midpoints of the front and back cells, as in the authors' code; ``path``: the fewest moves
   that take the car alone from its pose to its goal under these rules, the planner's BFS, so that a car
   in a dead end or facing the wrong way is not pulled straight at its goal through the walls).
6. The episode truncates after ``max_steps`` steps.
7. A car that arrived under ``leave`` disappears; under ``stay`` it remains an obstacle.

``rules="plain"`` is exactly the above (the paper's rules). ``rules="body"`` (:class:`Rules`) adds what real
car bodies need, each check a table lookup at step time (the tables, :mod:`cr_torchrl.grid.body`, are built
once per scenario and cached). A car's body is ``VehicleParams.body_box`` at ``Scenario.nominal_pose``:

- in step 1, a move whose new pose puts the body closer than ``obstacle_clearance`` (default 0.05 m) to
  an obstacle polygon (the scenario's, or those derived from its walls), or that fails the move check, is
  refused like a move into a wall: it is not made and the car gets ``r_c``. It concerns the car alone, so
  it is the car's own fault whatever the others do. The move check: the body swept along the move (the
  Bezier interpolation ``cr_opt`` starts from, ``cr_opt.bezier.bezier_guess``, sampled so that no body
  point moves more than 0.1 m between samples) must keep ``move_clearance`` from the obstacles. By
  default it covers only a car's moves from its start pose (``move_check="start"``), at -0.5 m (the Bezier
  is a proxy: it may cut 0.5 m into an obstacle). Measured on 13 lots (scripts/bench_move_check.py):
  every car whose single-car OBCA stage failed at every step time started with a reversing turn out of
  its slot whose Bezier cuts 1.38 m into the walls (cr_opt holds a car at its start pose exactly, at
  rest); the same moves later in a plan, where cr_opt's squares leave the axles room, and first moves
  that cut 0.09 m, were driven. On every move at +0.05 m the check left 12 of the 13 lots (parking_4v
  among them) without a plan.
- in step 2, two more kinds of collision, each marking (``r_c``, bounce-back) only the cars that moved:
  ``no_handover``, a car enters a cell that another car on the map held before the step (the entering
  car is marked, not the one that left), and ``body_clearance`` (default 0.3 m), two bodies on the map
  closer than that (every moving car of such a pair is marked; a car that stopped, or is parked, is not).
  A ``leave`` car counts at its arrival step and is gone after it.
- step 4's extra pass checks the body clearance too (a handover cannot newly arise there: it depends only
  on the cells before the step and the unmarked cars' new cells, which the pass does not change).

Each check can be set on its own (``Rules(no_handover=..., body_clearance=..., ...)``, ``None`` switches a
clearance off); the planner and the replay check use the same rules through this core.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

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

DISTANCES = ("frobenius", "center", "path")
RULES = ("plain", "body")


MOVE_CHECKS = ("all", "reverse", "start")


@dataclass(frozen=True)
class Rules:
    """The body checks on top of the plain grid rules (module doc). A clearance of ``None`` is off; a
    number (metres, >= 0) is on, 0 meaning only that the bodies may not overlap. ``Rules()`` is ``plain``.

    The move check measures the body along cr_opt's Bezier interpolation, which is a proxy path (the
    optimiser moves off it), so ``move_clearance`` may be negative: a penetration of the proxy that is
    tolerated. ``move_check`` says which moves it covers: ``all``, only the ``reverse`` ones, or only the
    moves of a car from its ``start`` pose (where cr_opt holds it at the exact nominal pose, at rest; at
    every later step its axles may stand anywhere in the shrunk cell squares)."""

    no_handover: bool = False
    body_clearance: float | None = None  # car to car, at the nominal poses
    obstacle_clearance: float | None = None  # car to obstacle, at the nominal poses
    move_clearance: float | None = None  # car swept along the move to obstacle (the move check)
    move_check: str = "all"  # the moves the move check covers: all, reverse only, or from the start pose only

    def __post_init__(self):
        for name in ("body_clearance", "obstacle_clearance", "move_clearance"):
            v = getattr(self, name)
            if v is None:
                continue
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                    and (v >= 0 or name == "move_clearance")):
                raise ValueError(f"{name} must be a distance >= 0 in metres (or None: off), got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.move_check not in MOVE_CHECKS:
            raise ValueError(f"move_check: unknown value {self.move_check!r}; use one of {MOVE_CHECKS}")
        object.__setattr__(self, "no_handover", bool(self.no_handover))

    @property
    def active(self) -> bool:
        """Any check beyond the plain rules."""
        return self.no_handover or self.bodies

    @property
    def bodies(self) -> bool:
        """Any check that needs the body tables."""
        return any(v is not None for v in (self.body_clearance, self.obstacle_clearance, self.move_clearance))

    @property
    def name(self) -> str:
        """``plain``, ``body`` (the defaults), or ``custom``."""
        return "plain" if self == PLAIN else "body" if self == BODY else "custom"

    def to_dict(self) -> dict[str, Any]:
        return {"rules": self.name, "no_handover": self.no_handover, "body_clearance": self.body_clearance,
                "obstacle_clearance": self.obstacle_clearance, "move_clearance": self.move_clearance,
                "move_check": self.move_check}


PLAIN = Rules()
BODY = Rules(no_handover=True, body_clearance=0.3, obstacle_clearance=0.05, move_clearance=-0.5, move_check="start")
_UNSET: Any = object()


def make_rules(rules: str | Rules = "plain", *, no_handover: bool | None = None, body_clearance: Any = _UNSET,
               obstacle_clearance: Any = _UNSET, move_clearance: Any = _UNSET, move_check: str | None = None) -> Rules:
    """``rules`` (``"plain"``, ``"body"`` or a :class:`Rules`) with some checks set on their own: a keyword
    left out keeps the preset's value; for the clearances ``None`` switches that check off."""
    if isinstance(rules, str):
        if rules not in RULES:
            raise ValueError(f"rules: unknown value {rules!r}; use one of {RULES}")
        rules = PLAIN if rules == "plain" else BODY
    elif not isinstance(rules, Rules):
        raise ValueError(f"rules: expected one of {RULES} or a Rules, got {rules!r}")
    kw: dict[str, Any] = {}
    if no_handover is not None:
        kw["no_handover"] = no_handover
    if move_check is not None:
        kw["move_check"] = move_check
    for name, v in (("body_clearance", body_clearance), ("obstacle_clearance", obstacle_clearance),
                    ("move_clearance", move_clearance)):
        if v is not _UNSET:
            kw[name] = v
    return replace(rules, **kw) if kw else rules


def _gap(d: float) -> str:
    """A signed body distance in words: 'x m from' or, for an overlap, 'x m inside'."""
    return f"{d:.3f} m from" if d >= 0 else f"{-d:.3f} m inside"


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

    def __init__(self, scenario: Scenario, rewards: Rewards | None = None, max_steps: int = 500,
                 rules: str | Rules = "plain"):
        if max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}")
        self.scenario = scenario
        self.rewards = rewards or Rewards()
        self.max_steps = int(max_steps)
        self.rules = make_rules(rules)
        self.n = scenario.n_vehicles
        self.W, self.H = scenario.width, scenario.height
        walls = np.ones((self.W + 2, self.H + 2), dtype=bool)  # a ring of wall stands for "off the map"
        walls[1:-1, 1:-1] = np.array(scenario.wall_grid(), dtype=bool)
        self._walls_flat = walls.reshape(-1)
        self.start_front = np.array([v.start.front for v in scenario.vehicles], dtype=np.int64).reshape(-1, 2)
        self.start_back = np.array([v.start.back for v in scenario.vehicles], dtype=np.int64).reshape(-1, 2)
        self.goal_front = np.array([v.goal.front for v in scenario.vehicles], dtype=np.int64).reshape(-1, 2)
        self.goal_back = np.array([v.goal.back for v in scenario.vehicles], dtype=np.int64).reshape(-1, 2)
        self.stay = np.array([v.stays for v in scenario.vehicles], dtype=bool)
        self._eye = np.eye(self.n, dtype=bool)
        self.tables = None
        self._alone_ok = self._close = self._start_pid = None
        self._path = None  # [n, W, H, 8] the path metric's moves to the goal, built on first use
        if self.rules.bodies:
            self._build_body_lookups()

    def _build_body_lookups(self) -> None:
        """Boolean lookups of the body checks from the (cached) exact distance tables."""
        from cr_torchrl.grid.body import body_tables

        r = self.rules
        every_move = r.move_clearance is not None and r.move_check != "start"
        self.tables = t = body_tables(self.scenario, r.body_clearance or 0.0, max(r.obstacle_clearance or 0.0,
                                      r.move_clearance or 0.0), every_move)
        if r.body_clearance is not None:
            # close[hi * 8 + hj, code_j - code_i + off]: bodies too close, with code = x * M + y of the back
            # cell; M > 2 H makes the offset unique, and offsets beyond the pair table's reach are never close
            R = t.R
            self._M = M = 2 * self.H + 1
            span = (self.W - 1) * M + (self.H - 1)
            self._off = span
            close = np.zeros((64, 2 * span + 1), dtype=bool)
            dx, dy = np.meshgrid(np.arange(-R, R + 1), np.arange(-R, R + 1), indexing="ij")
            dx, dy = dx.reshape(-1), dy.reshape(-1)
            fits = (np.abs(dx) <= self.W - 1) & (np.abs(dy) <= self.H - 1)
            dx, dy = dx[fits], dy[fits]
            near = (t.pair < r.body_clearance).reshape(64, 2 * R + 1, 2 * R + 1)[:, dx + R, dy + R]
            close[:, dx * M + dy + span] = near
            self._close = close
        # alone_ok[pose, action]: the obstacle rule at the pose the move ends in, and the move check
        if r.obstacle_clearance is None and r.move_clearance is None:
            return
        n_pose = len(t.obstacle)
        pid = np.arange(n_pose)
        h, cell = pid % 8, pid // 8
        back = np.stack([cell // (self.H + 2) - 1, cell % (self.H + 2) - 1], -1)
        front = back + DIRS[h]
        ok = np.ones((n_pose, N_ACTIONS), dtype=bool)
        for a in range(1, N_ACTIONS):
            if r.obstacle_clearance is not None:
                nf, nb = apply_action(front, back, np.full(n_pose, a))
                inside = ((nb >= -1) & (nb <= [self.W, self.H])).all(-1)
                lim = [self.W, self.H]
                ok[:, a] = ~inside | ~self.too_near_obstacle(np.clip(nf, -1, lim), np.clip(nb, -1, lim))
            if r.move_clearance is not None and r.move_check in ("all", "reverse") and (r.move_check == "all"
                                                                                        or MOVE[a] < 0):
                ok[:, a] &= t.swept[:, a] >= r.move_clearance
        self._alone_ok = ok
        if r.move_clearance is not None and r.move_check == "start":  # per car, only at its start pose
            from cr_torchrl.grid.body import swept_at

            self._start_pid = self._pose_id(self.start_front, self.start_back)  # [n]
            self._start_swept = swept_at(self.scenario, self.start_front, self.start_back,
                                         max(r.move_clearance, r.obstacle_clearance or 0.0))  # [n, 7]
            self._start_ok = self._start_swept >= r.move_clearance
            self._start_ok[:, STOP] = True

    # -- helpers ---------------------------------------------------------------------------------------
    def _cid(self, cell: np.ndarray) -> np.ndarray:
        """Flat index into the padded wall grid; valid for cells at most one off the map."""
        return (cell[..., 0] + 1) * (self.H + 2) + (cell[..., 1] + 1)

    def _self(self, n: int) -> np.ndarray:
        """[n, n] identity (the scenario's cars, or any n for the diagnostics and tests)."""
        return self._eye if n == self.n else np.eye(n, dtype=bool)

    def _pose_id(self, front: np.ndarray, back: np.ndarray) -> np.ndarray:
        """Pose id of the body tables: padded back-cell id * 8 + heading."""
        return self._cid(back) * 8 + heading_index(front, back)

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

    def too_close(self, front: np.ndarray, back: np.ndarray, present: np.ndarray) -> np.ndarray:
        """[B, n, n]: the bodies of cars i and j (both on the map) are closer than the body clearance."""
        if self._close is None:
            return np.zeros(front.shape[:2] + (self.n,), dtype=bool)
        h = heading_index(front, back)
        code = back[..., 0] * self._M + back[..., 1]
        near = self._close[h[:, :, None] * 8 + h[:, None, :], code[:, None, :] - code[:, :, None] + self._off]
        return near & present[:, None, :] & present[:, :, None] & ~self._self(front.shape[1])

    def handover(self, front0: np.ndarray, back0: np.ndarray, front: np.ndarray, back: np.ndarray,
                 present: np.ndarray, moving: np.ndarray) -> np.ndarray:
        """[B, n, n]: moving car i enters a cell that car j, on the map, held before the step."""
        # a move enters exactly one cell: the new front going forward (the new back is the old front),
        # the new back going backward
        fwd = (back == front0).all(-1)
        enter = self._cid(np.where(fwd[..., None], front, back))[:, :, None]
        of, ob = self._cid(front0)[:, None, :], self._cid(back0)[:, None, :]
        hit = (enter == of) | (enter == ob)
        return hit & moving[:, :, None] & present[:, None, :] & ~self._self(front.shape[1])

    def too_near_obstacle(self, front: np.ndarray, back: np.ndarray) -> np.ndarray:
        """[...]: the body at the pose (front, back) [..., 2] is closer than the obstacle clearance to an
        obstacle (all False where the rules have no obstacle clearance)."""
        if self.tables is None or self.rules.obstacle_clearance is None:
            return np.zeros(np.shape(front)[:-1], dtype=bool)
        return self.tables.obstacle[self._pose_id(front, back)] < self.rules.obstacle_clearance

    def alone_refused(self, front: np.ndarray, back: np.ndarray, action: np.ndarray) -> np.ndarray:
        """[B, n]: the move of ``action`` from (front, back) [B, n, 2] breaks the obstacle rule or the move
        check (off the map or into a wall is the wall rule's, not this)."""
        if self._alone_ok is None:
            return np.zeros(np.shape(action), dtype=bool)
        pid = self._pose_id(front, back)
        out = ~self._alone_ok[pid, action]
        if self._start_pid is not None:  # the move check of move_check="start"
            car = np.arange(self.n)
            out |= (pid == self._start_pid) & ~self._start_ok[car, action]
        return out

    def distance(self, front: np.ndarray, back: np.ndarray) -> np.ndarray:
        """[B, n] d(s, eta) of the reward's metric, for the cells (front, back) [B, n, 2] of every car."""
        if self.rewards.metric == "path":
            if self._path is None:
                self._path = self._path_table()
            h = heading_index(front, back)
            d = self._path[np.arange(self.n), back[..., 0], back[..., 1], h]
            return np.where(self.at_goal(front, back), 0.0, d)
        if self.rewards.metric == "frobenius":
            d2 = ((front - self.goal_front) ** 2).sum(-1) + ((back - self.goal_back) ** 2).sum(-1)
            return np.sqrt(d2)
        mid = (front + back) / 2.0
        gmid = (self.goal_front + self.goal_back) / 2.0
        return np.sqrt(((mid - gmid) ** 2).sum(-1))

    def _path_table(self) -> np.ndarray:
        """[n, W, H, 8] (back cell, heading) -> the car's fewest single-car moves to arrival (the planner's
        BFS through this core); a pose from which the car cannot arrive alone counts one more than the
        farthest pose that can."""
        from cr_torchrl.planner.heuristics import UNREACHABLE, car_moves, pose_table

        # the BFS steps a copy of this core; under its own metric that copy would build this table again
        core = GridCore(self.scenario, replace(self.rewards, metric="frobenius"), self.max_steps, self.rules)
        table = pose_table(core)
        out = np.zeros((self.n, self.W, self.H, 8), dtype=np.float64)
        for i in range(self.n):
            dist = car_moves(core, table, i).dist.astype(np.float64)
            reach = dist < UNREACHABLE
            dist[~reach] = (dist[reach].max() + 1.0) if reach.any() else 0.0
            h = heading_index(table.front, table.back)
            out[i, table.back[:, 0], table.back[:, 1], h] = dist
        return out

    def present(self, done: np.ndarray) -> np.ndarray:
        """[B, n]: the cars on the map, given which have arrived (the stay/leave rule of the scenario)."""
        return ~done | self.stay

    def at_goal(self, front: np.ndarray, back: np.ndarray) -> np.ndarray:
        return (front == self.goal_front).all(-1) & (back == self.goal_back).all(-1)

    # -- the step --------------------------------------------------------------------------------------
    def _moved(self, state: GridState, act: np.ndarray):
        """Step 1: the cells after every car applied its action, and which moves were refused."""
        front, back = state.front, state.back
        nf, nb = self.apply(front, back, act)
        moving = act != STOP
        blocked = moving & (self.wall(nf) | self.wall(nb))
        if self._alone_ok is not None:
            blocked |= moving & self.alone_refused(front, back, act)
        keep = blocked[..., None]
        return np.where(keep, front, nf), np.where(keep, back, nb), moving, blocked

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

        # 1. kinematics; moves into walls (and, under body rules, into or past obstacles) are not made
        nf, nb, moving, blocked = self._moved(state, act)

        # 2. stop / collision / goal, on the configuration after everyone moved
        check = active & moving
        hit = self.colliding(nf, nb, state.present)
        if self._close is not None:
            hit |= self.too_close(nf, nb, state.present).any(-1)
        if self.rules.no_handover:
            hit |= self.handover(front, back, nf, nb, state.present, check).any(-1)
        marked = check & hit
        reached = check & ~marked & self.at_goal(nf, nb)

        # 3. marked cars bounce back
        nf, nb = np.where(marked[..., None], front, nf), np.where(marked[..., None], back, nb)
        # 4. one more pass over the unmarked moving cars (only a bounce can create a new overlap)
        second = np.zeros_like(marked)
        if marked.any():
            hit = self.colliding(nf, nb, state.present)
            if self._close is not None:
                hit |= self.too_close(nf, nb, state.present).any(-1)
            second = check & ~marked & hit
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
        present = self.present(done)
        new = GridState(front=np.where(active[..., None], nf, front), back=np.where(active[..., None], nb, back),
                        done=done, present=present, t=t)
        return StepResult(state=new, reward=reward, terminated=reached, truncated=truncated,
                          collided=blocked | marked, bounced=marked | second, active=active)

    # -- diagnostics (not used by the step) ----------------------------------------------------------
    def car_label(self, j: int) -> str:
        return f"car {self.scenario.vehicles[j].id}"

    def pose_problem(self, front: np.ndarray, back: np.ndarray, present: np.ndarray) -> tuple[int, str] | None:
        """The first body rule that one configuration ([n, 2] cells, [n] on the map) breaks: (car index,
        reason), or None. Used for start states and for reports."""
        if self.tables is None:
            return None
        r, t = self.rules, self.tables
        near = self.too_near_obstacle(front, back) & present
        if near.any():
            i = int(np.argmax(near))
            d = t.obstacle[self._pose_id(front[i], back[i])]
            return i, f"body {_gap(d)} an obstacle, below the obstacle clearance {r.obstacle_clearance:g} m"
        if self._close is not None:
            close = self.too_close(front[None], back[None], present[None])[0]
            for i, j in zip(*np.nonzero(np.triu(close))):
                d = self.pair_distance(front[i], back[i], front[j], back[j])
                return int(i), (f"body {_gap(d)} the body of {self.car_label(j)}, below the body clearance "
                                f"{r.body_clearance:g} m")
        return None

    def pair_distance(self, front_i, back_i, front_j, back_j) -> float:
        """Exact body distance of two poses (+inf beyond the pair table's reach)."""
        t = self.tables
        return float(t.pair_distance(np.asarray(back_i), heading_index(np.asarray(front_i), np.asarray(back_i)),
                                     np.asarray(back_j), heading_index(np.asarray(front_j), np.asarray(back_j))))

    def explain(self, state: GridState, action: np.ndarray, car: int) -> str:
        """Why ``car`` of copy 0 was penalised or bounced by ``step(state, action)`` (for reports)."""
        s = state.index(slice(0, 1))
        act = np.where(~s.done & (s.t < self.max_steps)[:, None], np.asarray(action)[:1], STOP)
        front, back = s.front, s.back
        raw_f, raw_b = self.apply(front, back, act)
        k = car
        if act[0, k] != STOP and (self.wall(raw_f[0, k]) or self.wall(raw_b[0, k])):
            return "drives into a wall or off the map"
        r, t = self.rules, self.tables
        if act[0, k] != STOP and self.alone_refused(front, back, act)[0, k]:
            if self.too_near_obstacle(raw_f[0, k], raw_b[0, k]):
                d = t.obstacle[self._pose_id(raw_f[0, k], raw_b[0, k])]
                return (f"its body at the new pose would be {_gap(d)} an obstacle, below the obstacle "
                        f"clearance {r.obstacle_clearance:g} m")
            d = (self._start_swept[k, act[0, k]] if self._start_pid is not None
                 else t.swept[self._pose_id(front[0, k], back[0, k]), act[0, k]])
            return (f"its body swept along the move comes {_gap(d)} an obstacle, below the move "
                    f"clearance {r.move_clearance:g} m (the move check)")
        nf, nb, moving, _ = self._moved(s, act)
        p = s.present[0]
        mine = {tuple(nf[0, k]), tuple(nb[0, k])}
        for j in range(self.n):
            if j != k and p[j] and mine & {tuple(nf[0, j]), tuple(nb[0, j])}:
                return f"collides with {self.car_label(j)} (a shared cell)"
        f, b = nf[0, k], nb[0, k]
        if f[0] != b[0] and f[1] != b[1]:
            other = {(int(f[0]), int(b[1])), (int(b[0]), int(f[1]))}
            for j in range(self.n):
                if j != k and p[j] and {tuple(nf[0, j]), tuple(nb[0, j])} == other:
                    return f"crosses {self.car_label(j)} diagonally (X-crossing)"
            if all(self.wall(np.array(c)) for c in other):
                return "squeezes diagonally between two walls"
        check = moving & ~s.done
        if r.no_handover:
            ho = self.handover(front, back, nf, nb, s.present, check)[0, k]
            if ho.any():
                return f"enters a cell that {self.car_label(int(np.argmax(ho)))} held before the step (no handover)"
        if self._close is not None:
            close = self.too_close(nf, nb, s.present)[0, k]
            if close.any():
                j = int(np.argmax(close))
                d = self.pair_distance(nf[0, k], nb[0, k], nf[0, j], nb[0, j])
                return (f"its body comes {_gap(d)} the body of {self.car_label(j)}, below the body "
                        f"clearance {r.body_clearance:g} m")
        return "is bounced back (a collision of another car)"
