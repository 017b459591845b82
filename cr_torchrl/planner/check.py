"""Replay check: does a strategies file hold up under the grid rules?

The file is replayed step by step through the PettingZoo env (``cr_torchrl.parallel_env``, i.e. the grid
core). At each step the action that turns every driving car's configuration into the next one in the file
is found with the core's kinematics; a transition no action produces is an illegal step. Then the env is
stepped with those actions and must report no collision (wall block, shared cell, X-crossing, bounce), must
land every car on the cells the file says, and must mark a car done exactly at the step where its list
ends, for every car. The rules are the env's core (:class:`~cr_torchrl.grid.rules.Rules`): ``plain`` (the
paper's grid rules) by default, ``rules="body"`` for the body rules (no handover, body and obstacle
clearances, the move check), and single checks set on their own as in the planner; a body rule a step
breaks is a collision of the env like any other. The first offending car and step are reported, with the
rule and the distance it measured.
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
from cr_torchrl.grid.rules import ACTION_NAMES, N_ACTIONS, STOP, Rules, make_rules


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


def check_strategies(strategies: Strategies | str | Path | dict[str, Any], *, rules: str | Rules = "plain",
                     **overrides: Any) -> CheckReport:
    """Replay ``strategies`` (a Strategies, a file path or a cr-strategies/1 dict) through the env under
    ``rules`` (``"plain"``, ``"body"`` or a Rules) with ``overrides`` of single checks (``no_handover``,
    ``body_clearance``, ``obstacle_clearance``, ``move_clearance``; see ``make_rules``)."""
    if isinstance(strategies, (str, Path, dict)):
        try:
            strategies = (load_strategies(strategies) if not isinstance(strategies, dict)
                          else validate_strategies_dict(strategies))
        except StrategiesError as e:
            report = illegal_step_report(e, strategies)
            if report is None:
                raise
            return report
    the_rules = make_rules(rules, **overrides)
    sc = strategies.scenario
    T = strategies.makespan
    env = parallel_env(sc, pixels_per_cell=2, max_steps=max(500, T + 1), rules=the_rules)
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
    bad = core.pose_problem(core.start_front, core.start_back, np.ones(n, bool))
    if bad is not None:
        return fail(bad[0], 0, f"starts with its {bad[1]}")

    cur = [s[0] for s in seqs]
    live = np.ones(n, bool)  # still driving in the env
    for t in range(1, T + 1):
        act = np.full(n, STOP, dtype=np.int64)
        target = list(cur)
        for k in range(n):
            if not live[k] or t >= len(seqs[k]):
                continue  # done, or its list ended without arriving (it waits where it is)
            nxt = seqs[k][t]
            a = action_between(core, cur[k], nxt)
            if a is None:
                return fail(k, t, f"{_cells(cur[k])} -> {_cells(nxt)} is not one grid action")
            act[k], target[k] = a, nxt
            actions[ids[k]].append(a)
        before = env.state_.copy()
        _, _, term, trunc, infos = env.step({f"vehicle_{ids[k]}": int(act[k]) for k in range(n) if live[k]})
        hit = [k for k in range(n) if live[k] and infos[f"vehicle_{ids[k]}"]["collision"]]
        report.collisions += len(hit)
        if hit:
            k = hit[0]
            return fail(k, t, f"{ACTION_NAMES[act[k]]} ({_cells(cur[k])} -> {_cells(target[k])}) "
                        f"{core.explain(before, act[None], k)}")
        new = list(cur)
        for k in range(n):
            if not live[k]:
                continue
            info = infos[f"vehicle_{ids[k]}"]
            got = Pose2(tuple(int(c) for c in info["front"]), tuple(int(c) for c in info["back"]))
            if got != target[k]:
                return fail(k, t, f"the env moved the car to {_cells(got)}, the file says {_cells(target[k])}: it "
                            f"{core.explain(before, act[None], k)}")
            new[k] = got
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


def action_between(core, prev: Pose2, nxt: Pose2) -> int | None:
    """The action whose kinematics turn ``prev`` into ``nxt`` (None if there is none)."""
    f = np.broadcast_to(np.array(prev.front), (N_ACTIONS, 2))
    b = np.broadcast_to(np.array(prev.back), (N_ACTIONS, 2))
    nf, nb = core.apply(f, b, np.arange(N_ACTIONS))
    ok = (nf == np.array(nxt.front)).all(-1) & (nb == np.array(nxt.back)).all(-1)
    hits = np.nonzero(ok)[0]
    return int(hits[0]) if len(hits) else None
