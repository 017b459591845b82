"""The strategies file, format ``cr-strategies/1``: written once here, shared by every producer.

A strategy is, per car, its grid configuration after each step, from the start to arrival. All cars share
one clock. ``cr-rollout`` (the DQN) and ``cr-plan`` (the search) write it; ``cr_opt`` reads it. This module
checks the format and that consecutive configurations are one grid move apart; replaying the full grid
rules (walls, collisions) is ``cr-plan --check``, which lives with the grid core.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cr_opt.atomic import atomic_write_json
from cr_opt.errors import InputError
from cr_opt.scenario import Pose2, Scenario, ScenarioError, scenario_from_dict

FORMAT = "cr-strategies/1"
SOURCE_KINDS = ("dqn", "planner", "manual")


class StrategiesError(InputError):
    """A strategies file is invalid. The message names the file, the field and the fix."""


@dataclass
class Strategies:
    scenario: Scenario
    states: dict[int, list[Pose2]]  # car id -> configurations, states[0] = start
    arrived: dict[int, bool]
    source: dict[str, Any] = field(default_factory=dict)
    collisions: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return all(self.arrived.values())

    @property
    def makespan(self) -> int:
        """Steps until the last car arrives (or the longest list, if some never arrive)."""
        return max(len(s) - 1 for s in self.states.values())

    def horizon(self, vid: int) -> int:
        """K_i: the number of grid steps car ``vid`` takes."""
        return len(self.states[vid]) - 1

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "scenario": self.scenario.to_dict(),
            "vehicles": [
                {"id": v.id,
                 "states": [{"front": list(s.front), "back": list(s.back)} for s in self.states[v.id]],
                 "arrived": bool(self.arrived[v.id])}
                for v in self.scenario.vehicles
            ],
            "complete": self.complete,
            "makespan": self.makespan,
            "collisions": int(self.collisions),
            "source": dict(self.source),
            **self.extra,
        }


def is_one_move(prev: Pose2, nxt: Pose2) -> bool:
    """Whether ``nxt`` can follow ``prev`` in one grid step (stop, forward or backward)."""
    if nxt == prev:
        return True
    if max(abs(nxt.front[0] - nxt.back[0]), abs(nxt.front[1] - nxt.back[1])) != 1:
        return False
    turn = (nxt.heading_index - prev.heading_index) % 8
    if turn not in (0, 1, 7):
        return False
    return nxt.back == prev.front or nxt.front == prev.back


def write_strategies(path: str | Path, strategies: Strategies) -> Path:
    """Validate, then write atomically."""
    d = strategies.to_dict()
    validate_strategies_dict(d, source=str(path))
    return atomic_write_json(path, d)


def load_strategies(path: str | Path) -> Strategies:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"strategies file {path} does not exist")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise StrategiesError(str(path), "<file>", f"not valid JSON: {e}") from e
    return validate_strategies_dict(data, source=str(path))


def validate_strategies_dict(data: Any, source: str = "<dict>") -> Strategies:
    """Check a ``cr-strategies/1`` dict and build a Strategies object."""
    if not isinstance(data, dict):
        raise StrategiesError(source, "<file>", "expected a JSON object")
    fmt = data.get("format")
    if fmt != FORMAT:
        raise StrategiesError(source, "format", f"expected {FORMAT!r}, got {fmt!r}",
                              "is this a strategies file from cr-rollout or cr-plan?")
    for key in ("scenario", "vehicles", "source"):
        if key not in data:
            raise StrategiesError(source, key, "missing")
    try:
        scenario = scenario_from_dict(data["scenario"], source=f"{source}#scenario")
    except ScenarioError as e:
        raise StrategiesError(source, f"scenario.{e.field}", e.problem, e.fix) from e
    src = data["source"]
    if not isinstance(src, dict) or src.get("kind") not in SOURCE_KINDS:
        raise StrategiesError(source, "source.kind", f"expected one of {SOURCE_KINDS}, got "
                              f"{src.get('kind') if isinstance(src, dict) else src!r}")
    vehicles = data["vehicles"]
    if not isinstance(vehicles, list):
        raise StrategiesError(source, "vehicles", "expected a list")
    ids = [v.id for v in scenario.vehicles]
    got = [v.get("id") if isinstance(v, dict) else None for v in vehicles]
    if sorted(map(repr, got)) != sorted(map(repr, ids)):  # repr: "1" is not the id 1
        raise StrategiesError(source, "vehicles", f"car ids {got} do not match the scenario's {ids}",
                              "give one entry per car of the scenario")
    by_id = {v.id: v for v in scenario.vehicles}
    states: dict[int, list[Pose2]] = {}
    arrived: dict[int, bool] = {}
    for k, v in enumerate(vehicles):
        fld = f"vehicles[{k}]"
        car = by_id[v["id"]]
        seq = v.get("states")
        if not isinstance(seq, list) or not seq:
            raise StrategiesError(source, f"{fld}.states", "expected a non-empty list of {front, back}")
        poses = []
        for j, s in enumerate(seq):
            try:
                poses.append(_pose(s))
            except (TypeError, ValueError, KeyError):
                raise StrategiesError(source, f"{fld}.states[{j}]", f"expected {{front: [x, y], back: [x, y]}}"
                                      f" of integers, got {s!r}") from None
            p = poses[-1]
            if max(abs(p.front[0] - p.back[0]), abs(p.front[1] - p.back[1])) != 1:
                raise StrategiesError(source, f"{fld}.states[{j}]", f"front {list(p.front)} and back "
                                      f"{list(p.back)} are not 8-neighbours")
            for part, c in (("front", p.front), ("back", p.back)):
                if scenario.is_wall(c):
                    raise StrategiesError(source, f"{fld}.states[{j}].{part}", f"cell {list(c)} is a wall "
                                          "or off the map")
        if poses[0] != car.start:
            raise StrategiesError(source, f"{fld}.states[0]", f"{_fmt(poses[0])} is not the car's start "
                                  f"{_fmt(car.start)}", "states[0] must be the start configuration")
        for j in range(1, len(poses)):
            if not is_one_move(poses[j - 1], poses[j]):
                raise StrategiesError(source, f"{fld}.states[{j}]", f"{_fmt(poses[j - 1])} -> "
                                      f"{_fmt(poses[j])} is not a single grid move")
        arr = v.get("arrived")
        if not isinstance(arr, bool):
            raise StrategiesError(source, f"{fld}.arrived", f"expected true or false, got {arr!r}")
        if arr and poses[-1] != car.goal:
            raise StrategiesError(source, f"{fld}.states[-1]", f"car is marked arrived but ends at "
                                  f"{_fmt(poses[-1])}, not its goal {_fmt(car.goal)}")
        states[car.id], arrived[car.id] = poses, arr
    complete = data.get("complete")
    if complete is not None and not isinstance(complete, bool):
        raise StrategiesError(source, "complete", f"expected true or false, got {complete!r}")
    if complete is not None and complete != all(arrived.values()):
        raise StrategiesError(source, "complete", f"says {complete} but arrived flags are {arrived}",
                              "complete is true exactly when every car arrived")
    makespan = max(len(seq) - 1 for seq in states.values())
    collisions = _count(source, "collisions", data.get("collisions", 0), "the number of collisions on the "
                        "way (0 if none)")
    _check_makespan(source, "makespan", data.get("makespan"), makespan)
    for key in ("steps",):  # cr-rollout's env steps
        if key in data:
            _count(source, key, data[key], "a whole number of grid steps")
    if "looped" in data and not isinstance(data["looped"], bool):
        raise StrategiesError(source, "looped", f"expected true or false, got {data['looped']!r}")
    _check_source_numbers(source, src, makespan)
    known = {"format", "scenario", "vehicles", "complete", "source", "collisions", "makespan"}
    extra = {k: val for k, val in data.items() if k not in known}
    return Strategies(scenario=scenario, states=states, arrived=arrived, source=dict(src),
                      collisions=collisions, extra=extra)


def _count(source: str, fld: str, value: Any, fix: str, allow_none: bool = False) -> int | None:
    """A non-negative integer (not a bool, not a float such as 3.0)."""
    if value is None and allow_none:
        return None
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise StrategiesError(source, fld, f"expected a non-negative integer, got {value!r}", fix)
    return value


def _check_makespan(source: str, fld: str, value: Any, makespan: int) -> None:
    if value is None:
        return
    _count(source, fld, value, "the number of grid steps until the longest states list ends")
    if value != makespan:
        raise StrategiesError(source, fld, f"says {value} but the longest states list has {makespan} steps",
                              f"set it to {makespan} (the number of grid steps until the longest list ends)")


# numbers the producers put into ``source``: (field, allow null)
_SOURCE_COUNTS = (("total_moves", False), ("expanded", False), ("generated", False), ("seed", True),
                  ("train_seed", True), ("frames", True), ("agent_steps", True))


def _check_source_numbers(source: str, src: dict[str, Any], makespan: int) -> None:
    """The numbers of ``source`` (planner: makespan, total_moves, expanded, generated, seconds, optimal;
    dqn: makespan, seed, train_seed, frames, agent_steps), where present."""
    _check_makespan(source, "source.makespan", src.get("makespan"), makespan)
    for key, nullable in _SOURCE_COUNTS:
        if key in src:
            _count(source, f"source.{key}", src[key], "a whole number, at least 0", allow_none=nullable)
    if "seconds" in src:
        sec = src["seconds"]
        if (not isinstance(sec, (int, float)) or isinstance(sec, bool) or not math.isfinite(sec) or sec < 0):
            raise StrategiesError(source, "source.seconds", f"expected a non-negative number, got {sec!r}")
    if "optimal" in src and not isinstance(src["optimal"], bool):
        raise StrategiesError(source, "source.optimal", f"expected true or false, got {src['optimal']!r}")


def _pose(s: dict) -> Pose2:
    f, b = s["front"], s["back"]
    for c in (f, b):
        if len(c) != 2 or not all(isinstance(q, int) and not isinstance(q, bool) for q in c):
            raise ValueError
    return Pose2(front=(f[0], f[1]), back=(b[0], b[1]))


def _fmt(p: Pose2) -> str:
    return f"front {list(p.front)} back {list(p.back)}"
