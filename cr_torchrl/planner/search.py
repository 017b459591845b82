"""Joint-state search over the grid rules: A* on (every car's pose, arrived flags), minimising the makespan,
then the total number of moves.

A node holds one code per car: its pose index while it drives, or ``P`` once it has arrived (a ``leave``
car is then gone, a ``stay`` car stands on its goal for good). Nodes are expanded in batches: every joint
action of every node in the batch (the product of each car's legal single-car actions, done cars Stop)
goes through ONE batched :meth:`GridCore.step` call, and the successors in which no car collided or
bounced are kept (``expansion="od"``: operator decomposition instead, one car's action per search level,
measured about as fast on parking_4v; see scripts/bench_plan.py).

The rules are the core's (:class:`~cr_torchrl.grid.rules.Rules`): ``rules="body"`` by default (no
handover, 0.3 m between the car bodies at their nominal poses, 0.05 m from the bodies to the obstacles,
and the move check on the moves from the start poses), ``rules="plain"`` for the paper's grid rules;
single checks can be set on their own (``plan(..., obstacle_clearance=0.3)``). A move the rules refuse is
a collision, so it is never part of a plan, and there is no second copy of any rule here.

On parking_4v the plain optimum is 7 steps, and so it stays under the body rules. 0.3 m to the obstacles
as well would cost 3 steps (makespan 10), because a car turning diagonally into or out of a slot stands
only 0.23 m from the parked cars beside it; the continuous stage moves the cars off their nominal poses
anyway.

Cost of a step: ``STEP_COST + (number of cars that moved)``, so that the makespan dominates and the total
moves break ties. The heuristic is ``STEP_COST * max_i d_i + sum_i d_i`` with ``d_i`` the BFS distance of
car ``i`` alone to its arrival: admissible and consistent, so the first goal popped is optimal. A quick
weighted-A* pass first gives an incumbent (or, where it finds none within its share of the budget,
prioritised planning, :mod:`cr_torchrl.planner.prioritized`); the incumbent prunes the A* and is returned,
marked not proven optimal, if the optimal search runs out of budget. With more than ``MAX_CARS`` cars the
joint expansion is too large, and prioritised planning alone plans them (valid, never proven optimal).
"""

from __future__ import annotations

import heapq
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cr_opt.scenario import Pose2, Scenario, load_scenario
from cr_opt.strategies import Strategies
from cr_torchrl.grid.rules import N_ACTIONS, STOP, GridCore, GridState, Rules, make_rules
from cr_torchrl.planner.heuristics import STEP_COST, UNREACHABLE, car_moves, pose_table
from cr_torchrl.planner.prioritized import prioritized

MAX_STORED = 5_000_000  # stored search nodes (~0.5 GB with the open list and the table): a memory budget
MAX_CARS = 6  # 7^6 joint actions per node is the most one batched expansion handles comfortably
MAX_ROWS = 60_000  # joint moves per core.step call: bounds the memory of an expansion and the time per batch

__all__ = ["MAX_CARS", "STEP_COST", "JointSearch", "PlanResult", "plan"]


@dataclass
class PlanResult:
    """``status``: ``optimal`` (proven), ``feasible`` (a plan, budget ran out before the proof),
    ``no_solution`` (proven: the whole reachable joint space was searched) or ``budget`` (no plan found
    within the budget, not proven impossible)."""

    status: str
    strategies: Strategies | None
    makespan: int | None
    total_moves: int | None
    expanded: int
    generated: int
    seconds: float
    options: dict[str, Any] = field(default_factory=dict)
    reason: str = ""

    @property
    def optimal(self) -> bool:
        return self.status == "optimal"

    @property
    def found(self) -> bool:
        return self.strategies is not None

    def summary(self) -> str:
        if self.found:
            s = (f"{self.status}: makespan {self.makespan}, {self.total_moves} moves, "
                 f"{self.expanded} nodes expanded in {self.seconds:.2f} s")
            steps = ", ".join(f"car {vid}: {self.strategies.horizon(vid)}" for vid in self.strategies.states)
            return f"{s} ({steps} steps)"
        return f"{self.status}: {self.reason} ({self.expanded} nodes expanded in {self.seconds:.2f} s)"


def git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


class JointSearch:
    """The joint state space of a scenario and its batched expansion through the grid core."""

    def __init__(self, scenario: Scenario, rules: str | Rules = "body"):
        self.scenario = scenario
        self.rules = make_rules(rules)
        self.core = GridCore(scenario, max_steps=np.iinfo(np.int32).max, rules=self.rules)
        self.n = n = self.core.n
        self.table = pose_table(self.core)
        self.P = P = self.table.size
        self.moves = [car_moves(self.core, self.table, i) for i in range(n)]
        # legal[i]: [P + 1, 7]; the last row is an arrived car, which only "stops"
        self.legal = [np.vstack([m.legal, np.eye(1, N_ACTIONS, STOP, dtype=bool)]) for m in self.moves]
        self.dist = np.stack([np.append(m.dist, 0) for m in self.moves])  # [n, P + 1]
        self.start = np.array([self.table.index_of(v.start) for v in scenario.vehicles], dtype=np.int64)
        self.goal_pose = np.array([self.table.index_of(v.goal) for v in scenario.vehicles], dtype=np.int64)
        self._car = np.arange(n)
        # the joint search: 7^n joint actions per node, and int64 state keys
        bits = n * np.log2(P + 1)
        self.joint_ok = n <= MAX_CARS and bits <= 62
        self.why_not_joint = ("" if self.joint_ok else
                              f"joint A* handles at most {MAX_CARS} cars" if n > MAX_CARS else
                              f"{n} cars on {P} poses each is too large a joint state for int64 keys")
        # operator decomposition keys also hold the actions assigned so far
        self.od_ok = self.joint_ok and bits + np.log2(n + 1) + n * np.log2(N_ACTIONS) <= 62
        if self.joint_ok:
            self.joint = np.stack(np.meshgrid(*[np.arange(N_ACTIONS)] * n, indexing="ij"), -1).reshape(-1, n)
            self.radix = (P + 1) ** np.arange(n, dtype=np.int64)
            self.goal_key = int(P * self.radix.sum())

    # -- codes ---------------------------------------------------------------------------------------
    def key(self, codes: np.ndarray) -> np.ndarray:
        return codes @ self.radix

    def decode(self, key: int) -> np.ndarray:
        return (key // self.radix) % (self.P + 1)

    def heuristic(self, codes: np.ndarray) -> np.ndarray:
        d = self.dist[self._car, codes]  # [K, n]
        return STEP_COST * d.max(-1) + d.sum(-1)

    def grid_state(self, codes: np.ndarray) -> GridState:
        """GridState [K, n] of a batch of codes (arrived cars on their goal, present only under stay)."""
        done = codes == self.P
        pose = np.where(done, self.goal_pose, codes)
        return GridState(front=self.table.front[pose], back=self.table.back[pose], done=done,
                         present=self.core.present(done), t=np.zeros(len(codes), np.int64))

    def start_problem(self) -> str:
        """Why the start itself breaks the rules ('' if it does not)."""
        got = self.core.pose_problem(self.core.start_front, self.core.start_back, np.ones(self.n, bool))
        if got is None:
            return ""
        return f"{self.core.car_label(got[0])} at its start: {got[1]} (lower that clearance)"

    # -- expansion -----------------------------------------------------------------------------------
    def expand(self, codes: np.ndarray):
        """All legal successors of a batch of nodes [K, n] -> (parent row, child codes, moves) arrays."""
        mask = np.ones((len(codes), len(self.joint)), dtype=bool)
        for i in range(self.n):
            mask &= self.legal[i][codes[:, i]][:, self.joint[:, i]]
        rows, cols = np.nonzero(mask)
        out = [self._step_rows(codes, rows[c:c + MAX_ROWS], cols[c:c + MAX_ROWS])
               for c in range(0, len(rows), MAX_ROWS)]
        if not out:
            return rows, np.zeros((0, self.n), np.int64), rows
        return tuple(np.concatenate(parts) for parts in zip(*out))

    def _step_rows(self, codes: np.ndarray, rows: np.ndarray, cols: np.ndarray):
        acts = self.joint[cols]
        res = self.core.step(self.grid_state(codes[rows]), acts)
        ok = np.nonzero(~(res.collided | res.bounced).any(-1))[0]  # the joint moves the rules allow
        moving = (res.active & (acts != STOP))[ok]
        new_pose = self.table.index(res.state.front[ok], res.state.back[ok])
        child = np.where(res.state.done[ok], self.P, new_pose)
        return rows[ok], child, moving.sum(-1)

    def legal_rows(self, codes: np.ndarray) -> np.ndarray:
        """[K]: the number of joint moves an expansion of each node steps through the core."""
        count = np.ones(len(codes), np.int64)
        for i in range(self.n):
            count *= self.legal[i][codes[:, i]].sum(-1)
        return count

    # -- operator decomposition ----------------------------------------------------------------------
    # A node (codes, acts, k): the joint state at time t, and the actions chosen in step t -> t+1 for
    # cars 0..k-1. A full joint state has k = 0. Each level assigns one more car; a partial assignment is
    # checked in the core with the cars still to move taken off the map (they may yet move away, so only
    # the assigned cars can rule it out, which keeps the check a relaxation of the full one); the last
    # car's assignment steps everyone through the core exactly as ``expand`` does.
    def od_key(self, codes: np.ndarray, acts: np.ndarray, k: np.ndarray) -> np.ndarray:
        assigned = self._car[None, :] < k[:, None]
        acode = (np.where(assigned, acts, 0) * N_ACTIONS ** self._car).sum(-1)
        return self.key(codes) + (self.P + 1) ** self.n * (k + (self.n + 1) * acode)

    def od_heuristic(self, codes: np.ndarray, acts: np.ndarray, k: np.ndarray) -> np.ndarray:
        """Full nodes: ``heuristic``. Partial ones: assigned cars from where their action takes them,
        the others from where they are, one step less for the makespan (this step is paid already)."""
        assigned = self._car[None, :] < k[:, None]
        d_now = self.dist[self._car, codes]
        tgt = np.stack([np.where(codes[:, i] == self.P, self.P,
                                 np.where(self.moves[i].arrives[np.minimum(codes[:, i], self.P - 1), acts[:, i]],
                                          self.P, self.moves[i].target[np.minimum(codes[:, i], self.P - 1),
                                                                       acts[:, i]]))
                        for i in range(self.n)], -1)
        d_next = self.dist[self._car, tgt]
        span = np.where(assigned, d_next, np.maximum(d_now - 1, 0)).max(-1)
        moves = np.where(assigned, d_next, d_now).sum(-1)
        partial = STEP_COST * span + moves
        return np.where(k == 0, self.heuristic(codes), partial)

    def od_expand(self, codes: np.ndarray, acts: np.ndarray, k: np.ndarray):
        """Assign car k its next action in every node of the batch (one core.step for all rows)."""
        n = self.n
        legal_k = np.stack([self.legal[int(kk)][c] for kk, c in zip(k, codes[np.arange(len(k)), k])])  # [K, 7]
        rows, a = np.nonzero(legal_k)
        c, kk = codes[rows], k[rows]
        new_acts = acts[rows].copy()
        new_acts[np.arange(len(rows)), kk] = a
        assigned = self._car[None, :] <= kk[:, None]
        act = np.where(assigned, new_acts, STOP)
        state = self.grid_state(c)
        last = kk == n - 1
        state.present &= assigned | state.done | last[:, None]  # cars still to move are off the map
        res = self.core.step(state, act)
        ok = ~((res.collided | res.bounced) & assigned).any(-1)
        moving = res.active & (act != STOP)
        cost = np.where(kk == 0, STEP_COST, 0) + moving[np.arange(len(rows)), kk]
        child, cacts, ck = c.copy(), np.where(assigned, new_acts, 0), kk + 1
        full = np.nonzero(ok & last)[0]
        if len(full):
            new_pose = self.table.index(res.state.front[full], res.state.back[full])
            child[full] = np.where(res.state.done[full], self.P, new_pose)
            cacts[full], ck[full] = 0, 0
        return rows[ok], child[ok], cacts[ok], ck[ok], cost[ok]


class _Nodes:
    """Growing arrays of search nodes: the cars' codes, and (operator decomposition only) the actions
    assigned so far in the current step and how many cars have one (``k``; 0 for a full joint state)."""

    def __init__(self, n: int, cap: int = 1 << 14):
        self.codes = np.zeros((cap, n), np.int64)
        self.acts = np.zeros((cap, n), np.int64)
        self.k = np.zeros(cap, np.int64)
        self.g = np.zeros(cap, np.int64)
        self.parent = np.zeros(cap, np.int64)
        self.size = 0

    def add(self, codes, acts, k, g, parent) -> np.ndarray:
        m = len(codes)
        while self.size + m > len(self.g):
            for name in ("codes", "acts", "k", "g", "parent"):
                a = getattr(self, name)
                setattr(self, name, np.concatenate([a, np.zeros_like(a)]))
        ids = np.arange(self.size, self.size + m)
        self.codes[ids], self.acts[ids], self.k[ids], self.g[ids], self.parent[ids] = codes, acts, k, g, parent
        self.size += m
        return ids

    def path(self, node: int) -> list[np.ndarray]:
        """The full joint states (k = 0) from the root to ``node``."""
        out = []
        while node >= 0:
            if self.k[node] == 0:
                out.append(self.codes[node].copy())
            node = int(self.parent[node])
        return out[::-1]


@dataclass
class _Outcome:
    path: list[np.ndarray] | None  # codes per step
    cost: int | None
    exhausted: bool  # the open list ran empty: everything below the bound was searched
    expanded: int
    generated: int


def _astar(js: JointSearch, weight: float, deadline: float, node_budget: int, bound: int | None,
           batch: int, first_goal: bool, progress: Callable[[dict], None] | None, od: bool = False) -> _Outcome:
    """(Weighted) A*. ``bound``: prune nodes whose f is not below it. ``first_goal``: stop at the first
    goal generated (greedy), instead of the first goal popped (optimal with weight 1). ``od``: operator
    decomposition (one car's action per search level) instead of the full joint expansion."""
    n = js.n
    nodes = _Nodes(n)
    zero = np.zeros((1, n), np.int64)
    k0 = np.zeros(1, np.int64)
    (root,) = nodes.add(js.start[None], zero, k0, k0, np.full(1, -1))
    best_g: dict[int, int] = {int(js.od_key(js.start[None], zero, k0)[0]): 0}
    h0 = int(js.heuristic(js.start[None])[0])
    heap: list[tuple[float, int, int]] = [(weight * h0, h0, int(root))]
    expanded = generated = 0
    last_report = time.monotonic()
    while heap:
        if expanded >= node_budget or time.monotonic() > deadline or nodes.size > MAX_STORED:
            return _Outcome(None, None, False, expanded, generated)
        f0, h0 = heap[0][0], heap[0][1]
        take = []
        rows = 0  # joint moves in this batch so far: with many cars a node has thousands
        while heap and heap[0][0] == f0 and heap[0][1] == h0 and len(take) < batch and rows < MAX_ROWS:
            _, _, nid = heapq.heappop(heap)
            key = int(js.od_key(nodes.codes[nid][None], nodes.acts[nid][None], nodes.k[nid][None])[0])
            if nodes.g[nid] > best_g.get(key, nodes.g[nid]):
                continue  # a better path to this state was found after this entry was pushed
            if key == js.goal_key:
                return _Outcome(nodes.path(nid), int(nodes.g[nid]), False, expanded, generated)
            take.append(nid)
            if not od:
                rows += int(js.legal_rows(nodes.codes[nid][None])[0])
        if not take:
            continue
        ids = np.array(take)
        expanded += len(ids)
        if od:
            rows, child, cacts, ck, cost = js.od_expand(nodes.codes[ids], nodes.acts[ids], nodes.k[ids])
        else:
            rows, child, nmov = js.expand(nodes.codes[ids])
            cacts, ck, cost = np.zeros_like(child), np.zeros(len(child), np.int64), STEP_COST + nmov
        generated += len(rows)
        if not len(rows):
            continue
        g = nodes.g[ids][rows] + cost
        keys = js.od_key(child, cacts, ck)
        order = np.lexsort((g, keys))  # per key, the cheapest first
        first = np.ones(len(keys), bool)
        first[1:] = keys[order][1:] != keys[order][:-1]
        sel = order[first]
        keys, g, child, cacts, ck, par = keys[sel], g[sel], child[sel], cacts[sel], ck[sel], ids[rows][sel]
        h = js.od_heuristic(child, cacts, ck) if od else js.heuristic(child)
        f = g + weight * h
        keep = f < bound if bound is not None else np.ones(len(f), bool)
        kl, gl = keys.tolist(), g.tolist()
        for m in np.nonzero(keep)[0].tolist():
            old = best_g.get(kl[m])
            if old is None or gl[m] < old:
                best_g[kl[m]] = gl[m]
            else:
                keep[m] = False
        if not keep.any():
            continue
        new_ids = nodes.add(child[keep], cacts[keep], ck[keep], g[keep], par[keep])
        if first_goal:
            at_goal = np.nonzero(keys[keep] == js.goal_key)[0]
            if len(at_goal):
                nid = int(new_ids[at_goal[0]])
                return _Outcome(nodes.path(nid), int(nodes.g[nid]), False, expanded, generated)
        for fv, hv, nid in zip(f[keep].tolist(), h[keep].tolist(), new_ids.tolist()):
            heapq.heappush(heap, (fv, hv, nid))
        if progress is not None and time.monotonic() - last_report > 1.0:
            last_report = time.monotonic()
            progress({"expanded": expanded, "generated": generated, "open": len(heap),
                      "f_makespan": int(f0 // STEP_COST), "weight": weight})
    return _Outcome(None, None, True, expanded, generated)


def _strategies(js: JointSearch, path: list[np.ndarray], source: dict) -> Strategies:
    sc = js.scenario
    states: dict[int, list[Pose2]] = {}
    for i, v in enumerate(sc.vehicles):
        seq = []
        for codes in path:
            if codes[i] == js.P:
                seq.append(v.goal)
                break
            seq.append(js.table.pose(int(codes[i])))
        states[v.id] = seq
    arrived = {v.id: bool(path[-1][i] == js.P) for i, v in enumerate(sc.vehicles)}
    return Strategies(scenario=sc, states=states, arrived=arrived, source=source)


def plan(scenario: str | Path | dict | Scenario, *, rules: str | Rules = "body", time_budget_s: float = 60.0,
         node_budget: int = 2_000_000, batch: int = 64, greedy_share: float = 0.2, expansion: str = "joint",
         progress: Callable[[dict], None] | None = None, **overrides: Any) -> PlanResult:
    """Plan every car of ``scenario`` to its goal, minimising the makespan, then the total moves.

    ``rules``: ``"body"`` (default), ``"plain"`` or a :class:`~cr_torchrl.grid.rules.Rules`; ``overrides``
    set single checks on top (``no_handover``, ``body_clearance``, ``obstacle_clearance``,
    ``move_clearance``; a clearance of None is off), as :func:`~cr_torchrl.grid.rules.make_rules` does.
    ``time_budget_s`` / ``node_budget`` (nodes expanded) bound the whole search. A weighted-A* pass with
    at most ``greedy_share`` of the budget first finds some plan; A* then proves (or improves) it. Returns
    the best plan found, with ``status`` telling whether it is proven optimal. ``progress`` gets a dict
    about once a second (and one per car planned by the prioritised fallback, with a ``message``).
    """
    t0 = time.monotonic()
    sc = load_scenario(scenario)
    the_rules = make_rules(rules, **overrides)
    if expansion not in ("joint", "od"):
        raise ValueError(f"expansion must be 'joint' or 'od', got {expansion!r}")
    od = expansion == "od"
    options = {**the_rules.to_dict(), "time_budget_s": float(time_budget_s), "node_budget": int(node_budget)}
    js = JointSearch(sc, rules=the_rules)
    if od and not js.od_ok:
        why = js.why_not_joint or "its keys overflow"
        raise ValueError(f"{sc.name}: expansion='od' is not possible here ({why}); use 'joint'")
    deadline = t0 + time_budget_s

    def result(status, path=None, cost=None, expanded=0, generated=0, reason=""):
        seconds = time.monotonic() - t0
        strat = None
        makespan = moves = None
        if path is not None:
            makespan, moves = cost // STEP_COST, cost % STEP_COST
            source = {"kind": "planner", "optimal": status == "optimal", "status": status,
                      "makespan": int(makespan), "total_moves": int(moves), "expanded": int(expanded),
                      "generated": int(generated), "seconds": round(seconds, 3), "options": options,
                      "commit": git_commit()}
            if reason:
                source["reason"] = reason
            strat = _strategies(js, path, source)
        return PlanResult(status=status, strategies=strat, makespan=None if makespan is None else int(makespan),
                          total_moves=None if moves is None else int(moves), expanded=int(expanded),
                          generated=int(generated), seconds=seconds, options=options, reason=reason)

    for i, v in enumerate(sc.vehicles):
        if js.dist[i, js.start[i]] >= UNREACHABLE:
            extra = "" if not the_rules.bodies else " under the body rules (its obstacle or move checks)"
            return result("no_solution", reason=f"car {v.id} cannot reach its goal even alone{extra}")
    why = js.start_problem()
    if why:
        return result("no_solution", reason=why)

    if not js.joint_ok:  # prioritised planning alone
        got = prioritized(js, deadline=deadline, progress=progress)
        if got is not None:
            return result("feasible", *got, reason=f"{js.why_not_joint}: prioritised planning, valid but not "
                          "proven optimal")
        return result("budget", reason=f"{js.why_not_joint}, and prioritised planning found no plan within "
                      f"{time_budget_s:g} s (it is incomplete: a plan may still exist)")

    # 1. a quick plan (weighted A*, first goal generated) as incumbent and fallback
    g_out = _astar(js, weight=4.0, deadline=t0 + greedy_share * time_budget_s,
                   node_budget=max(1, int(greedy_share * node_budget)), bound=None, batch=batch,
                   first_goal=True, progress=progress, od=od)
    if g_out.exhausted:  # the whole reachable joint space was searched without reaching the goal
        return result("no_solution", expanded=g_out.expanded, generated=g_out.generated,
                      reason="no joint plan exists: every reachable joint state was searched")
    incumbent = (g_out.path, g_out.cost) if g_out.path is not None else None
    if incumbent is None:  # 1b. prioritised planning: incomplete, but cheap where the joint space is huge
        incumbent = prioritized(js, deadline=min(deadline, time.monotonic() + greedy_share * time_budget_s),
                                progress=progress)
    # 2. A*, pruned by the incumbent
    a_out = _astar(js, weight=1.0, deadline=deadline, node_budget=node_budget - g_out.expanded,
                   bound=incumbent[1] if incumbent else None, batch=batch, first_goal=False, progress=progress,
                   od=od)
    expanded, generated = g_out.expanded + a_out.expanded, g_out.generated + a_out.generated
    if a_out.path is not None:
        return result("optimal", a_out.path, a_out.cost, expanded, generated)
    if a_out.exhausted:
        if incumbent is not None:  # nothing cheaper than the incumbent exists
            return result("optimal", *incumbent, expanded, generated)
        return result("no_solution", expanded=expanded, generated=generated,
                      reason="no joint plan exists: every reachable joint state was searched")
    if incumbent is not None:
        return result("feasible", *incumbent, expanded, generated,
                      reason="budget ran out before optimality was proven")
    return result("budget", expanded=expanded, generated=generated,
                  reason=f"no plan found within the budget ({time_budget_s:g} s, {node_budget} nodes); "
                         "not proven impossible (raise --budget or --nodes)")
