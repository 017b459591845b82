"""Prioritised planning: a fast, incomplete fallback for when the joint search runs out of budget.

Cars are planned one at a time, in a priority order. Each car gets a space-time BFS (fewest steps) over its
own poses while the cars planned before it follow their plans; every candidate move is stepped through the
grid core together with those cars (the cars not planned yet are off the map), and kept only if nobody
collides or bounces under the core's rules (the body rules included). A ``stay`` car's arrival is
accepted only if the earlier cars' remaining plans still run with it parked. The joint plan is finally
replayed step by step through the core, so what this returns is always valid; it is not optimal, and it
can fail where a joint plan exists. Its cost grows with the number of cars, not with 7^n, so it plans any
number of cars.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from cr_torchrl.grid.rules import STOP, GridState
from cr_torchrl.planner.heuristics import STEP_COST, UNREACHABLE


def _joint_rows(js, plans, t, car, poses, acts, others_done):
    """GridState rows at time t: planned cars where their plans have them, ``car`` at ``poses``."""
    n, P = js.n, js.P
    B = len(poses)
    codes = np.full((B, n), P, np.int64)
    act = np.full((B, n), STOP, np.int64)
    for j, (seq, aseq) in plans.items():
        codes[:, j] = seq[min(t, len(seq) - 1)]
        if t < len(aseq):
            act[:, j] = aseq[t]
    codes[:, car], act[:, car] = poses, acts
    done = codes == P
    present = js.core.present(done)
    pose = np.where(done, js.goal_pose, codes)
    # cars not planned yet are off the map: done (so inactive) and not present
    for j in others_done:
        done[:, j], present[:, j] = True, False
    st = GridState(front=js.table.front[pose], back=js.table.back[pose], done=done, present=present,
                   t=np.zeros(B, np.int64))
    return st, act


def _ok(res) -> np.ndarray:
    """Rows where nobody collided or bounced (the cars not planned yet are off the map and never do)."""
    return ~(res.collided | res.bounced).any(-1)


def _plan_car(js, car, plans, horizon, deadline):
    """Fewest-steps plan of ``car`` among the planned cars: (codes per step, actions per step) or None."""
    P, n = js.P, js.n
    planned = set(plans)
    others = [j for j in range(n) if j != car and j not in planned]
    legal = js.moves[car].legal
    frontier = np.array([js.start[car]])
    parents: list[dict[int, tuple[int, int]]] = []  # per step t: pose at t + 1 -> (pose at t, action)
    for t in range(horizon):
        if time.monotonic() > deadline or not len(frontier):
            return None
        rows, acts = np.nonzero(legal[frontier])
        poses = frontier[rows]
        st, act = _joint_rows(js, plans, t, car, poses, acts, others)
        res = js.core.step(st, act)
        ok = _ok(res)
        layer: dict[int, tuple[int, int]] = {}
        arrivals = []
        new_pose = js.table.index(res.state.front[:, car], res.state.back[:, car])
        for r in np.nonzero(ok)[0].tolist():
            if res.terminated[r, car]:
                arrivals.append(r)
                continue
            layer.setdefault(int(new_pose[r]), (int(poses[r]), int(acts[r])))
        parents.append(layer)
        for r in arrivals:
            seq, aseq = _backtrack(parents, t, int(poses[r]), int(acts[r]), js.start[car])
            seq.append(P)
            if _still_runs(js, plans, car, seq, aseq, others):
                return seq, aseq
        frontier = np.array(sorted(layer), dtype=np.int64)
    return None


def _backtrack(parents, t, pose, action, start):
    seq, aseq = [pose], [action]
    for k in range(t - 1, -1, -1):
        pose, action = parents[k][pose]
        seq.append(pose)
        aseq.append(action)
    seq.reverse()
    aseq.reverse()
    assert seq[0] == start
    return seq, aseq


def _still_runs(js, plans, car, seq, aseq, others):
    """After ``car`` arrives, do the planned cars' remaining steps still go through?"""
    T = len(seq) - 1
    end = max((len(s) - 1 for s, _ in plans.values()), default=0)
    for t in range(T, end):
        st, act = _joint_rows(js, plans, t, car, np.array([js.P]), np.array([STOP]), others)
        res = js.core.step(st, act)
        if not _ok(res)[0]:
            return False
    return True


def prioritized(js, deadline: float, orders: int = 4, progress: Callable[[dict], None] | None = None):
    """A valid joint plan (codes per step, cost) from prioritised planning, trying a few orders, or None."""
    n = js.n
    d = js.dist[np.arange(n), js.start]
    if (d >= UNREACHABLE).any():
        return None
    cands = [tuple(np.argsort(-d, kind="stable")), tuple(range(n)), tuple(np.argsort(d, kind="stable")),
             tuple(reversed(range(n)))]
    ids = [v.id for v in js.scenario.vehicles]
    best = None
    tried = set()
    for order in cands[:orders]:
        order = tuple(int(i) for i in order)
        if order in tried:
            continue
        tried.add(order)
        plans: dict[int, tuple[list[int], list[int]]] = {}
        horizon = int(4 * d.max() + 10 * n + 20)
        for car in order:
            got = _plan_car(js, car, plans, horizon, deadline)
            if progress is not None:
                what = f"{len(got[1])} steps" if got is not None else "no plan among the cars before it"
                progress({"message": f"prioritised, order {[ids[i] for i in order]}: car {ids[car]}: {what}"})
            if got is None:
                plans = None
                break
            plans[car] = got
        if plans is None:
            if time.monotonic() > deadline:
                break
            continue
        T = max(len(s) - 1 for s, _ in plans.values())
        path = [np.array([plans[i][0][min(t, len(plans[i][0]) - 1)] for i in range(n)]) for t in range(T + 1)]
        cost = _verify(js, path, plans)
        if cost is not None and (best is None or cost < best[1]):
            best = (path, cost)
            if progress is not None:
                progress({"message": f"prioritised, order {[ids[i] for i in order]}: a valid plan, makespan {T}"})
    return best


def _verify(js, path, plans):
    """Replay the joint plan through the core; its cost, or None if any step is refused or lands elsewhere."""
    n = js.n
    st = js.grid_state(path[0][None])
    cost = 0
    for t in range(len(path) - 1):
        act = np.array([[plans[i][1][t] if t < len(plans[i][1]) else STOP for i in range(n)]])
        res = js.core.step(st, act)
        if not _ok(res)[0]:
            return None
        st = res.state
        pose = js.table.index(st.front[0], st.back[0])
        if not (np.where(st.done[0], js.P, pose) == path[t + 1]).all():
            return None
        cost += STEP_COST + int((res.active & (act != STOP)).sum())
    return cost
