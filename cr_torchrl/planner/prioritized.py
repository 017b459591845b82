"""Prioritised planning: a fast, incomplete fallback for when the joint search runs out of budget.

Cars are planned one at a time, in a priority order. Each car gets a space-time BFS (fewest steps) over its
own poses while the cars planned before it follow their plans; every candidate move is stepped through the
grid core together with those cars (the cars not planned yet are off the map), and kept only if nobody
collides or bounces and the extra constraints (no handover, body clearance) hold. A ``stay`` car's arrival
is accepted only if the earlier cars' remaining plans still run with it parked. The joint plan is finally
replayed through the same expansion as the joint search, so what this returns is always valid; it is not
optimal, and it can fail where a joint plan exists.
"""

from __future__ import annotations

import time

import numpy as np

from cr_torchrl.grid.rules import STOP, GridState
from cr_torchrl.planner.heuristics import UNREACHABLE


def _joint_rows(js, plans, t, car, poses, acts, others_done):
    """GridState rows at time t: planned cars where their plans have them, ``car`` at ``poses``."""
    n, P = js.n, js.P
    B = len(poses)
    codes = np.full((B, n), P, np.int64)
    act = np.full((B, n), STOP, np.int64)
    present = np.zeros((B, n), bool)
    for j, (seq, aseq) in plans.items():
        c = seq[min(t, len(seq) - 1)]
        codes[:, j] = c
        present[:, j] = c != P or js.core.stay[j]
        if t < len(aseq):
            act[:, j] = aseq[t]
    codes[:, car], act[:, car] = poses, acts
    present[:, car] = (poses != P) | js.core.stay[car]
    done = codes == P
    pose = np.where(done, js.goal_pose, codes)
    # cars not planned yet are off the map: done (so inactive) and not present
    for j in others_done:
        done[:, j], present[:, j] = True, False
    st = GridState(front=js.table.front[pose], back=js.table.back[pose], done=done, present=present,
                   t=np.zeros(B, np.int64))
    return st, act


def _filter(js, st, res, act, mask):
    """Rows where nobody collided or bounced and the options hold (cars in ``mask`` [n] count)."""
    from cr_torchrl.planner.search import clearance_ok, handover

    ok = ~(res.collided | res.bounced).any(-1)
    moving = res.active & (act != STOP)
    if js.no_handover:
        ok &= ~handover(st.front, st.back, res.state.front, res.state.back, moving)
    if js.tables is not None:
        shown = (res.state.present | res.terminated) & mask[None]
        pose = js.table.index(res.state.front, res.state.back)
        ok &= clearance_ok(js.tables, pose, shown, js.clearance, js.obstacle_clearance, js._pair)
    return ok


def _plan_car(js, car, plans, horizon, deadline):
    """Fewest-steps plan of ``car`` among the planned cars: (codes per step, actions per step) or None."""
    P, n = js.P, js.n
    planned = set(plans)
    others = [j for j in range(n) if j != car and j not in planned]
    mask = np.zeros(n, bool)
    mask[list(planned) + [car]] = True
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
        ok = _filter(js, st, res, act, mask)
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
            if _still_runs(js, plans, car, seq, aseq, others, mask):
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


def _still_runs(js, plans, car, seq, aseq, others, mask):
    """After ``car`` arrives, do the planned cars' remaining steps still go through?"""
    T = len(seq) - 1
    end = max((len(s) - 1 for s, _ in plans.values()), default=0)
    for t in range(T, end):
        st, act = _joint_rows(js, plans, t, car, np.array([js.P]), np.array([STOP]), others)
        res = js.core.step(st, act)
        if not _filter(js, st, res, act, mask)[0]:
            return False
    return True


def prioritized(js, deadline: float, orders: int = 4):
    """A valid joint plan (codes per step, cost) from prioritised planning, trying a few orders, or None."""
    n = js.n
    d = js.dist[np.arange(n), js.start]
    if (d >= UNREACHABLE).any():
        return None
    cands = [tuple(np.argsort(-d, kind="stable")), tuple(range(n)), tuple(np.argsort(d, kind="stable")),
             tuple(reversed(range(n)))]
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
        cost = _verify(js, path)
        if cost is not None and (best is None or cost < best[1]):
            best = (path, cost)
    return best


def _verify(js, path):
    """Replay a joint path through the joint search's expansion; its cost, or None if a step is illegal."""
    from cr_torchrl.planner.search import STEP_COST

    cost = 0
    for a, b in zip(path[:-1], path[1:]):
        rows, child, nmov = js.expand(a[None])
        hit = np.nonzero((child == b).all(-1))[0]
        if not len(hit):
            return None
        cost += STEP_COST + int(nmov[hit].min())
    return cost
