"""Retiming: a shorter schedule of what a strategy decided, under the same grid rules.

A learned strategy often keeps a car waiting longer than it must, has it wiggle back and forth or drive a
loop while another car passes. Retiming keeps each car's path (the poses it drives through, in order) and
searches for the fewest grid steps in which all cars can drive their paths: at each step every car takes
its next move or stops, and the joint step must be one the grid core accepts with no collision (walls,
shared cells, X-crossings, bounces and, under ``body``, handovers and clearances). It is A* over the cars'
progress along their paths (heuristic: the most moves any car has left), bounded by the input's makespan,
so its answer is never longer than the input, and every step of it is a step of the core.

1. Two path sets are searched: the paths with their round trips cut (a car that comes back to a pose it held
   skips the trip), and the paths as driven (a loop can be how a car makes way); the shorter schedule wins.
2. Shortcuts: one car at a time, the longest paths first, a stretch of a car's path between two of its poses
   is replaced by a shortest route of that car alone where the retimed plan stays within its makespan.
3. Every move is pulled as early as the rules allow, so a car waits only where it must.

The input comes back unchanged where nothing shorter is found. Deterministic under the node budget; the
time budget is a safety net.
"""

from __future__ import annotations

import heapq
import itertools
import time
from dataclasses import dataclass, field, replace

import numpy as np

from cr_opt.scenario import Pose2
from cr_opt.strategies import Strategies
from cr_torchrl.grid.rules import STOP, GridCore, GridState, Rules, make_rules

RETIME_NODES = 20_000  # search nodes per A* (deterministic; the time budget is the safety net)
RETIME_SECONDS = 30.0


@dataclass
class RetimeResult:
    strategies: Strategies  # the retimed strategies (the input itself when nothing shorter was found)
    makespan_before: int
    makespan: int
    loops_cut: int = 0  # loops the winning path set cut out (0: the paths as driven)
    shortcuts: int = 0  # car routes replaced by a shorter single-car route
    expanded: int = 0  # search nodes expanded, both searches
    seconds: float = 0.0
    complete: bool = True  # False: a search ran out of its node or time budget (the answer may not be the shortest)
    notes: list[str] = field(default_factory=list)

    @property
    def improved(self) -> bool:
        return self.makespan < self.makespan_before

    def summary(self) -> str:
        if self.notes:
            return "; ".join(self.notes)
        what = (f"makespan {self.makespan_before} -> {self.makespan}" if self.improved else
                f"makespan {self.makespan} kept (no shorter schedule found)")
        cuts = f"{self.loops_cut} loop(s) cut, {self.shortcuts} shortcut(s), " if self.strategies is not None else ""
        budget = "" if self.complete else ", search budget spent (may not be the shortest)"
        return f"{what}; {cuts}{self.expanded} nodes, {self.seconds:.1f} s{budget}"


def car_path(states: list[Pose2]) -> list[Pose2]:
    """The poses a car drives through, in order: its states without the steps it stood still."""
    path = [states[0]]
    for s in states[1:]:
        if s != path[-1]:
            path.append(s)
    return path


def cut_loops(path: list[Pose2]) -> tuple[list[Pose2], int]:
    """``path`` without its round trips (a return to an earlier pose drops the poses between), and how many
    were cut. Consecutive poses stay one move apart: the pose after a cut followed the same pose before."""
    out: list[Pose2] = []
    seen: dict[Pose2, int] = {}
    cuts = 0
    for p in path:
        if p in seen:
            k = seen[p]
            for q in out[k + 1:]:
                del seen[q]
            del out[k + 1:]
            cuts += 1
        else:
            seen[p] = len(out)
            out.append(p)
    return out, cuts


def _actions(core: GridCore, path: list[Pose2]) -> np.ndarray:
    """The grid action of each move of ``path``."""
    from cr_torchrl.planner.check import action_between

    acts = [action_between(core, a, b) for a, b in zip(path[:-1], path[1:])]
    if None in acts:
        k = acts.index(None)
        raise ValueError(f"{path[k]} -> {path[k + 1]} is not one grid move")
    return np.array(acts, dtype=np.int64)


class _PathSet:
    """The cars' paths as arrays ``[car, progress]`` (past a path's end: its end), and the grid core's
    verdict on joint steps along them."""

    def __init__(self, core: GridCore, paths: list[list[Pose2]]):
        self.core, n = core, len(paths)
        self.L = np.array([len(p) - 1 for p in paths], dtype=np.int64)
        width = int(self.L.max()) + 2
        self.F = np.zeros((n, width, 2), dtype=np.int64)
        self.B = np.zeros((n, width, 2), dtype=np.int64)
        self.A = np.full((n, width), STOP, dtype=np.int64)
        for i, p in enumerate(paths):
            self.F[i, :len(p)] = [q.front for q in p]
            self.B[i, :len(p)] = [q.back for q in p]
            self.F[i, len(p):], self.B[i, len(p):] = self.F[i, len(p) - 1], self.B[i, len(p) - 1]
            self.A[i, :len(p) - 1] = _actions(core, p)
        self.car = np.arange(n)

    def step_ok(self, k: np.ndarray, adv: np.ndarray) -> np.ndarray:
        """[m] bool: from progress ``k`` [m, n], the cars of ``adv`` [m, n] take their next move and the
        others stop, and the core takes that step as it is: no collision, no bounce, and a car is done
        exactly when its path ends."""
        car, L = self.car, self.L
        ok = ~(adv & (k >= L)).any(-1)  # no move for a car that has arrived
        done = k >= L
        state = GridState(front=self.F[car, k], back=self.B[car, k], done=done, present=self.core.present(done),
                          t=np.zeros(len(k), dtype=np.int64))
        res = self.core.step(state, np.where(adv, self.A[car, k], STOP))
        nk = np.minimum(k + adv, L)
        ok &= ~(res.collided | res.bounced).any(-1)
        ok &= (res.state.done == (nk >= L)).all(-1)
        ok &= (res.state.front == self.F[car, nk]).all((-1, -2)) & (res.state.back == self.B[car, nk]).all((-1, -2))
        return ok


def _schedule(core: GridCore, paths: list[list[Pose2]], bound: int, node_budget: int,
              deadline: float, batch: int = 128) -> tuple[list[np.ndarray] | None, int, bool]:
    """A* over progress vectors: the shortest schedule (one progress vector per step) in fewer than
    ``bound`` steps, or None; and the nodes expanded and whether the search finished. The nodes of the
    lowest f are expanded together, up to ``batch`` of them in one batched step of the core."""
    ps = _PathSet(core, paths)
    n, L = len(paths), ps.L
    subsets = np.array(list(itertools.product([False, True], repeat=n))[1:], dtype=bool)  # [S, n], no all-stop
    batch = max(1, min(batch, (1 << 16) // len(subsets)))  # at most ~65k joint steps per core call

    start = np.zeros(n, dtype=np.int64)
    parent: dict[bytes, bytes | None] = {start.tobytes(): None}
    g_of = {start.tobytes(): 0}
    heap = [(int(L.max()), 0, 0, start)]
    tie = itertools.count(1)
    expanded = 0
    while heap:
        f0 = heap[0][0]
        if f0 >= bound:
            return None, expanded, True
        nodes, gs = [], []
        while heap and heap[0][0] == f0 and len(nodes) < batch:
            f, _, _, k = heapq.heappop(heap)
            g = g_of[k.tobytes()]
            if g + int((L - k).max()) > f:  # a stale entry
                continue
            if (k == L).all():
                out, kk = [], k.tobytes()
                while kk is not None:
                    out.append(np.frombuffer(kk, dtype=np.int64))
                    kk = parent[kk]
                return out[::-1], expanded, True
            nodes.append(k)
            gs.append(g)
        if not nodes:
            continue
        expanded += len(nodes)
        if expanded > node_budget or time.monotonic() > deadline:
            return None, expanded, False
        K = np.stack(nodes)  # [m, n]
        m, S = len(K), len(subsets)
        k = np.repeat(K, S, axis=0)  # [m * S, n]
        adv = np.tile(subsets, (m, 1))
        keep = ~(adv & (k >= L)).any(-1)
        k, adv, src = k[keep], adv[keep], np.repeat(np.arange(m), S)[keep]
        ok = ps.step_ok(k, adv)
        nk = k + adv
        for row in np.nonzero(ok)[0]:
            c, g = nk[row], gs[src[row]] + 1
            ck = c.tobytes()
            if g < g_of.get(ck, 1 << 30):
                g_of[ck] = g
                parent[ck] = K[src[row]].tobytes()
                heapq.heappush(heap, (g + int((L - c).max()), -g, next(tie), c))
    return None, expanded, True


def _compact(core: GridCore, paths: list[list[Pose2]], sched: list[np.ndarray]) -> list[np.ndarray]:
    """The same schedule with every move as early as the rules allow (a car waits only where it must):
    a move is pulled one step earlier while both joint steps around it stay valid."""
    ps = _PathSet(core, paths)
    K = np.stack(sched).copy()  # [T + 1, n]
    T = len(K) - 1
    changed = True
    while changed:
        changed = False
        for t in range(1, T):
            for i in range(K.shape[1]):
                if not (K[t, i] == K[t - 1, i] and K[t + 1, i] == K[t, i] + 1):
                    continue
                trial = K[t].copy()
                trial[i] += 1
                a = ps.step_ok(K[t - 1][None], (trial - K[t - 1])[None].astype(bool))[0]
                b = a and ps.step_ok(trial[None], (K[t + 1] - trial)[None].astype(bool))[0]
                if b:
                    K[t] = trial
                    changed = True
    # the search's schedule never stops every car at once, and pulling moves earlier keeps that
    return list(K)


def _routes_from(moves, table, start: int, goal: int, depth: int) -> tuple[np.ndarray, np.ndarray]:
    """Single-car BFS from pose ``start`` up to ``depth`` moves, never through the goal pose ``goal`` (a car
    that reaches it is done): the fewest moves to every pose and each pose's predecessor."""
    P = table.size
    dist = np.full(P, -1, dtype=np.int64)
    pred = np.full(P, -1, dtype=np.int64)
    dist[start] = 0
    frontier = [start]
    for d in range(1, depth + 1):
        nxt = []
        for p in frontier:
            if p == goal and p != start:
                continue
            for a in range(1, 7):
                if moves.legal[p, a]:
                    q = int(moves.target[p, a])
                    if dist[q] < 0:
                        dist[q], pred[q] = d, p
                        nxt.append(q)
        frontier = nxt
        if not frontier:
            break
    return dist, pred


def _shortcuts(core: GridCore, paths: list[list[Pose2]], T: int, node_budget: int, deadline: float,
               result: RetimeResult) -> tuple[list[list[Pose2]], list[np.ndarray] | None]:
    """Shorten cars' routes: replace a stretch of a car's path between two of its poses by a shortest
    single-car route when the retimed plan stays within ``T`` steps; the longest paths first, for each car
    the earliest stretch first, the largest saving first."""
    from cr_torchrl.planner.heuristics import car_moves, pose_table

    table = pose_table(core)
    moves = [car_moves(core, table, i) for i in range(len(paths))]
    paths = [list(p) for p in paths]
    best = None
    for _ in range(4):
        changed = False
        for i in sorted(range(len(paths)), key=lambda j: -len(paths[j])):
            if changed:
                break
            idx = [table.index_of(q) for q in paths[i]]
            L = len(idx) - 1
            for a in range(L - 1):
                dist, pred = _routes_from(moves[i], table, idx[a], idx[L], L - a)
                gains = sorted(((b - a - int(dist[idx[b]]), -b) for b in range(a + 2, L + 1) if dist[idx[b]] >= 0
                                and b - a - dist[idx[b]] > 0), reverse=True)
                for _, nb in gains:
                    b = -nb
                    route, q = [], idx[b]
                    while q != idx[a]:
                        route.append(table.pose(int(q)))
                        q = pred[q]
                    new = paths[i][:a + 1] + route[::-1] + paths[i][b + 1:]
                    trial = paths[:i] + [new] + paths[i + 1:]
                    sched, nodes, finished = _schedule(core, trial, T + 1, node_budget, deadline)
                    result.expanded += nodes
                    result.complete &= finished
                    if sched is not None:
                        paths, best, T, changed = trial, sched, len(sched) - 1, True
                        result.shortcuts += 1
                        break
                    if time.monotonic() > deadline:
                        return paths, best
                if changed:
                    break
        if not changed:
            break
    return paths, best


def retime(strategies: Strategies, rules: str | Rules = "body", *, shortcuts: bool = True,
           node_budget: int = RETIME_NODES, time_budget_s: float = RETIME_SECONDS) -> RetimeResult:
    """The shortest schedule of ``strategies``' paths under ``rules`` (see the module docstring), then, with
    ``shortcuts``, shorter routes for single cars. Only complete strategies can be retimed; others come back
    unchanged."""
    t0 = time.monotonic()
    T = strategies.makespan
    result = RetimeResult(strategies, T, T)
    if not strategies.complete:
        result.notes.append("not every car arrives: left as it is")
        return result
    sc = strategies.scenario
    core = GridCore(sc, max_steps=1 << 30, rules=make_rules(rules))
    ids = [v.id for v in sc.vehicles]
    driven = [car_path(strategies.states[i]) for i in ids]
    # a car must end with a move onto its goal: a cut that leaves it standing at its start keeps the path
    cut = [(c, k) if len(c) > 1 else (p, 0) for p, (c, k) in zip(driven, map(cut_loops, driven))]
    n_cut = sum(c for _, c in cut)
    candidates = ([([p for p, _ in cut], n_cut)] if n_cut else []) + [(driven, 0)]
    deadline = t0 + float(time_budget_s)
    best = None
    for paths, loops in candidates:
        bound = T + 1 if best is None else len(best[0]) - 1
        sched, nodes, finished = _schedule(core, paths, bound, node_budget, deadline)
        result.expanded += nodes
        result.complete &= finished
        if sched is not None:
            best = (sched, paths, loops)
    if best is not None and shortcuts:
        paths, sched = _shortcuts(core, best[1], len(best[0]) - 1, node_budget, deadline, result)
        if sched is not None:
            best = (sched, paths, best[2])
    if best is None:
        result.seconds = time.monotonic() - t0
        return result
    sched, paths, loops = best
    sched = _compact(core, paths, sched)
    result.seconds = time.monotonic() - t0
    states = {}
    for j, i in enumerate(ids):
        L = len(paths[j]) - 1
        end = next(t for t, k in enumerate(sched) if k[j] == L)  # the step the car arrives
        states[i] = [paths[j][int(k[j])] for k in sched[:end + 1]]
    source = {**strategies.source, "makespan": len(sched) - 1,
              "retimed": {"makespan_before": T, "loops_cut": loops, "shortcuts": result.shortcuts,
                          "rules": make_rules(rules).to_dict()}}
    if "steps" in source:
        source["steps"] = len(sched) - 1
    result.strategies = replace(strategies, states=states, source=source, collisions=0)
    result.makespan = len(sched) - 1
    result.loops_cut = loops
    return result
