"""Replay check: does a strategies file hold up under the grid rules?

The file is replayed step by step through the PettingZoo env (``cr_torchrl.parallel_env``, i.e. the grid
core). At each step the action that turns every driving car's configuration into the next one in the file
is found with the core's kinematics; a transition no action produces is an illegal step. Then the env is
stepped with those actions and must report no collision (wall block, shared cell, X-crossing, bounce), must
land every car on the cells the file says, and must mark a car done exactly at the step where its list
ends, for every car. Optional extras (off against the plain rules): ``no_handover`` and the body
clearances, as in the planner. The first offending car and step are reported.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cr_opt.scenario import Pose2
from cr_opt.strategies import Strategies, StrategiesError, load_strategies, validate_strategies_dict
from cr_torchrl.envs.pettingzoo_env import parallel_env
from cr_torchrl.grid.rules import ACTION_NAMES, N_ACTIONS, STOP
from cr_torchrl.planner.heuristics import clearance_tables, pose_table
from cr_torchrl.planner.search import check_clearances, clearance_ok, handover


@dataclass
class CheckReport:
    """``ok`` or the first problem: the car (its id), the step (transition ``step - 1 -> step``; 0 is the
    start) and the reason. ``collisions``: cars the env penalised for a collision in the replay."""

    ok: bool
    car: int | None = None
    step: int | None = None
    reason: str = ""
    collisions: int = 0
    makespan: int = 0
    actions: dict[int, list[int]] = field(default_factory=dict)  # car id -> the action of each step replayed

    def __bool__(self) -> bool:
        return self.ok

    def __str__(self) -> str:
        if self.ok:
            return f"ok: every step is a legal action, no collision, every car arrives (makespan {self.makespan})"
        where = f"car {self.car}" if self.car is not None else "plan"
        return f"not ok: {where}, step {self.step}: {self.reason}"


def _cells(p: Pose2) -> str:
    return f"front {list(p.front)} back {list(p.back)}"


def check_strategies(strategies: Strategies | str | Path | dict[str, Any], *, no_handover: bool = False,
                     body_clearance: float = 0.0, obstacle_clearance: float | None = None) -> CheckReport:
    """Replay ``strategies`` (a Strategies, a file path or a cr-strategies/1 dict) through the env."""
    if isinstance(strategies, (str, Path, dict)):
        try:
            strategies = (load_strategies(strategies) if not isinstance(strategies, dict)
                          else validate_strategies_dict(strategies))
        except StrategiesError as e:
            report = illegal_step_report(e, strategies)
            if report is None:
                raise
            return report
    car_gap, obs_gap = check_clearances(body_clearance, obstacle_clearance)
    sc = strategies.scenario
    T = strategies.makespan
    env = parallel_env(sc, pixels_per_cell=2, max_steps=max(500, T + 1))
    core = env.core
    ids = [v.id for v in sc.vehicles]
    seqs = [strategies.states[i] for i in ids]
    arrived_flag = [bool(strategies.arrived[i]) for i in ids]
    n = len(ids)
    actions: dict[int, list[int]] = {i: [] for i in ids}
    report = CheckReport(ok=False, makespan=T, actions=actions)

    def fail(k: int, step: int, reason: str) -> CheckReport:
        report.car, report.step, report.reason = (ids[k] if k is not None else None), step, reason
        return report

    _, infos = env.reset()
    for k in range(n):
        got = Pose2(tuple(int(c) for c in infos[f"vehicle_{ids[k]}"]["front"]),
                    tuple(int(c) for c in infos[f"vehicle_{ids[k]}"]["back"]))
        if got != seqs[k][0]:
            return fail(k, 0, f"states[0] is {_cells(seqs[k][0])} but the car starts at {_cells(got)}")
    table = tables = None
    if car_gap > 0 or obs_gap > 0:
        table = pose_table(core)
        tables = clearance_tables(sc, table)
        pair = np.triu_indices(n, k=1)
        bad = _clearance_problem(table, tables, [s[0] for s in seqs], np.ones(n, bool), car_gap, obs_gap, pair, ids)
        if bad:
            return fail(bad[0], 0, bad[1])

    cur = [s[0] for s in seqs]
    live = np.ones(n, bool)  # still driving in the env
    for t in range(1, T + 1):
        act = np.full(n, STOP, dtype=np.int64)
        target = list(cur)
        for k in range(n):
            if not live[k] or t >= len(seqs[k]):
                continue  # done, or its list ended without arriving (it waits where it is)
            nxt = seqs[k][t]
            a = _action(core, cur[k], nxt)
            if a is None:
                return fail(k, t, f"{_cells(cur[k])} -> {_cells(nxt)} is not one grid action")
            act[k], target[k] = a, nxt
            actions[ids[k]].append(a)
        _, _, term, trunc, infos = env.step({f"vehicle_{ids[k]}": int(act[k]) for k in range(n) if live[k]})
        hit = [k for k in range(n) if live[k] and infos[f"vehicle_{ids[k]}"]["collision"]]
        report.collisions += len(hit)
        if hit:
            k = hit[0]
            return fail(k, t, f"{ACTION_NAMES[act[k]]} ({_cells(cur[k])} -> {_cells(target[k])}) "
                        f"{_collision_reason(core, target, live | core.stay, k, ids)}")
        new = list(cur)
        for k in range(n):
            if not live[k]:
                continue
            info = infos[f"vehicle_{ids[k]}"]
            got = Pose2(tuple(int(c) for c in info["front"]), tuple(int(c) for c in info["back"]))
            if got != target[k]:
                return fail(k, t, f"the env moved the car to {_cells(got)}, the file says {_cells(target[k])}")
            new[k] = got
        if no_handover or tables is not None:
            moving = np.array([live[k] and act[k] != STOP for k in range(n)])
            f0, b0 = _arr([p.front for p in cur]), _arr([p.back for p in cur])
            f1, b1 = _arr([p.front for p in new]), _arr([p.back for p in new])
            if no_handover and handover(f0, b0, f1, b1, moving[None])[0]:
                k = _handover_car(cur, new, moving)
                return fail(k, t, "enters a cell that another car leaves in the same step (no_handover)")
            if tables is not None:
                shown = live | core.stay  # cars on the map at this step (a leaving car is shown on arrival)
                bad = _clearance_problem(table, tables, new, shown, car_gap, obs_gap, pair, ids)
                if bad:
                    return fail(bad[0], t, bad[1])
        for k in range(n):
            if not live[k]:
                continue
            a = f"vehicle_{ids[k]}"
            ends = t == len(seqs[k]) - 1
            if term[a] and not ends:
                return fail(k, t, f"reaches its goal and is done at step {t}, but its states go on to step "
                            f"{len(seqs[k]) - 1}")
            if ends and arrived_flag[k] and not term[a]:
                return fail(k, t, f"its states end at step {t} marked arrived, but the env did not register "
                            "an arrival (a car arrives by moving onto its goal)")
            if trunc[a]:
                return fail(k, t, "truncated by the env's step limit")
            if term[a]:
                live[k] = False
        cur = new
    for k in range(n):
        if live[k]:
            return fail(k, len(seqs[k]) - 1, f"never arrives: its states end at {_cells(seqs[k][-1])}, its goal "
                        f"is {_cells(sc.vehicles[k].goal)}")
    report.ok = True
    return report


def illegal_step_report(error: StrategiesError, data: str | Path | dict) -> CheckReport | None:
    """The format check (cr_opt) refuses a file with a step that is no grid move; as a replay check that
    is an illegal step of a car, not a bad file. None for every other format error."""
    m = re.fullmatch(r"vehicles\[(\d+)\]\.states\[(\d+)\]", error.field)
    if m is None or not error.problem.endswith("is not a single grid move"):
        return None
    if not isinstance(data, dict):
        data = json.loads(Path(data).read_text())
    k, step = int(m.group(1)), int(m.group(2))
    reason = error.problem.replace("is not a single grid move", "is not one grid action")
    return CheckReport(ok=False, car=data["vehicles"][k]["id"], step=step, reason=reason)


def _arr(cells) -> np.ndarray:
    return np.array(cells, dtype=np.int64)[None]


def _action(core, prev: Pose2, nxt: Pose2) -> int | None:
    """The action whose kinematics turn ``prev`` into ``nxt`` (None if there is none)."""
    f = np.broadcast_to(np.array(prev.front), (N_ACTIONS, 2))
    b = np.broadcast_to(np.array(prev.back), (N_ACTIONS, 2))
    nf, nb = core.apply(f, b, np.arange(N_ACTIONS))
    ok = (nf == np.array(nxt.front)).all(-1) & (nb == np.array(nxt.back)).all(-1)
    hits = np.nonzero(ok)[0]
    return int(hits[0]) if len(hits) else None


def _collision_reason(core, target: list[Pose2], present: np.ndarray, k: int, ids: list[int]) -> str:
    p = target[k]
    if core.wall(np.array(p.front)) or core.wall(np.array(p.back)):
        return "drives into a wall or off the map"
    mine = {p.front, p.back}
    for j, q in enumerate(target):
        if j != k and present[j] and mine & {q.front, q.back}:
            return f"collides with car {ids[j]} (a shared cell)"
    if p.front[0] != p.back[0] and p.front[1] != p.back[1]:
        other = {(p.front[0], p.back[1]), (p.back[0], p.front[1])}
        for j, q in enumerate(target):
            if j != k and present[j] and {q.front, q.back} == other:
                return f"crosses car {ids[j]} diagonally (X-crossing)"
        if all(core.wall(np.array(c)) for c in other):
            return "squeezes diagonally between two walls"
    return "is bounced back (a collision of another car)"


def _handover_car(cur: list[Pose2], new: list[Pose2], moving: np.ndarray) -> int:
    for i in range(len(cur)):
        if not moving[i]:
            continue
        entered = {new[i].front, new[i].back} - {cur[i].front, cur[i].back}
        for j in range(len(cur)):
            if j != i and moving[j] and entered & ({cur[j].front, cur[j].back} - {new[j].front, new[j].back}):
                return i
    return 0


def _clearance_problem(table, tables, poses: list[Pose2], shown: np.ndarray, car_gap: float, obs_gap: float,
                       pair, ids: list[int]) -> tuple[int, str] | None:
    idx = np.array([table.index_of(p) for p in poses])
    if clearance_ok(tables, idx[None], shown[None], car_gap, obs_gap, pair)[0]:
        return None
    for i in range(len(poses)):
        if shown[i] and tables.obstacle[idx[i]] < obs_gap:
            return i, f"body {tables.obstacle[idx[i]]:.3f} m from an obstacle, below the clearance {obs_gap} m"
    for i, j in zip(*pair):
        if shown[i] and shown[j] and tables.pair[idx[i], idx[j]] < car_gap:
            return int(i), (f"body {tables.pair[idx[i], idx[j]]:.3f} m from the body of car {ids[j]}, below "
                            f"the clearance {car_gap} m")
    return None
