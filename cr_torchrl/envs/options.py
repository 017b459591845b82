"""The options of a grid-world env, shared by the PettingZoo env and the batched TorchRL env."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from cr_opt.scenario import Scenario, load_scenario
from cr_torchrl.grid.render import Renderer
from cr_torchrl.grid.rules import BODY, DISTANCES, RULES, GridCore, Rewards, Rules, make_rules


@dataclass(frozen=True)
class EnvOptions:
    """Everything that defines a grid world apart from the scenario."""

    rewards: Rewards = field(default_factory=Rewards)
    max_steps: int = 500  # truncation
    arrival: str | tuple[str, ...] | None = None  # None: each car's on_arrival from the scenario
    pixels_per_cell: int = 10  # 10 gives the paper's 140 x 140 observations
    channels_first: bool = True  # observations [3, H, W]; False gives [H, W, 3]
    rules: str | Rules = "plain"  # "plain": the paper's grid rules; "body": BODY with the clearances below;
    # or a cr_torchrl.grid.rules.Rules, which sets every check itself (the replay check uses this)
    body_clearance: float | None = BODY.body_clearance  # m, car to car (rules="body" only; None: off)
    obstacle_clearance: float | None = BODY.obstacle_clearance  # m, car to obstacle at the nominal poses
    move_clearance: float | None = BODY.move_clearance  # m, car swept along a move to obstacle (move check)
    move_check: str = BODY.move_check  # the moves the move check covers: all, or reverse
    random_start: float = 0.0  # each car's chance to start an episode at a random pose (envs/starts.py)

    def __post_init__(self):
        if not isinstance(self.rules, Rules) and self.rules not in RULES:
            raise ValueError(f"rules: unknown value {self.rules!r}; use one of {RULES}")
        self.grid_rules()  # validates the clearances
        if not 0.0 <= self.random_start <= 1.0:
            raise ValueError(f"random_start must lie in [0, 1], got {self.random_start!r}")

    def grid_rules(self) -> Rules:
        """The core's rules: plain, or the body rules with these clearances."""
        if isinstance(self.rules, Rules):
            return self.rules
        if self.rules == "plain":
            return make_rules("plain")
        return make_rules("body", body_clearance=self.body_clearance, obstacle_clearance=self.obstacle_clearance,
                          move_clearance=self.move_clearance, move_check=self.move_check)

    @classmethod
    def from_kwargs(cls, **kw: Any) -> EnvOptions:
        """Accept the flat keyword options of ``parallel_env``: reward weights may be given as
        ``rewards=Rewards(...)``, ``rewards={...}``, or one by one (``collision=-100``); the distance
        term's kind as ``distance="center"`` (a number for ``distance`` is its weight r_d)."""
        names = {f.name for f in fields(cls)}
        reward_names = {f.name for f in fields(Rewards)}
        rewards = kw.pop("rewards", None) or Rewards()
        if isinstance(rewards, dict):
            rewards = Rewards(**rewards)
        if isinstance(kw.get("distance"), str):  # the distance term's kind, not its weight
            d = kw.pop("distance")
            if d not in DISTANCES:
                raise ValueError(f"distance: unknown distance {d!r}; use one of {DISTANCES}")
            kw["metric"] = d
        loose = {k: kw.pop(k) for k in list(kw) if k in reward_names}
        if loose:
            rewards = replace(rewards, **loose)
        unknown = set(kw) - names
        if unknown:
            raise TypeError(f"unknown env option(s) {sorted(unknown)}; known: {sorted(names | reward_names)}"
                            " and distance")
        arrival = kw.pop("arrival", None)
        if isinstance(arrival, list):
            arrival = tuple(arrival)
        return cls(rewards=rewards, arrival=arrival, **kw)


def build_core(scenario: str | Scenario | dict, options: EnvOptions) -> tuple[GridCore, Renderer]:
    """The rules and the renderer for a scenario under the given options."""
    sc = load_scenario(scenario).with_arrival(
        list(options.arrival) if isinstance(options.arrival, tuple) else options.arrival)
    core = GridCore(sc, rewards=options.rewards, max_steps=options.max_steps, rules=options.grid_rules())
    problem = core.pose_problem(core.start_front, core.start_back, np.ones(core.n, bool))
    if problem is not None:  # every move of that car would be refused: the env could never be solved
        warnings.warn(f"{sc.source}: under rules={core.rules.name!r} {core.car_label(problem[0])} starts with its "
                      f"{problem[1]}; its moves may all be refused (fix: move the start, lower the clearance, "
                      "or use rules='plain')", stacklevel=2)
    return core, Renderer(core, options.pixels_per_cell, options.channels_first)
