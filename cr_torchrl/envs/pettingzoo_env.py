"""The PettingZoo ParallelEnv over the grid core: one episode at a time."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from cr_opt.scenario import Scenario
from cr_torchrl.envs.options import EnvOptions, build_core
from cr_torchrl.envs.starts import StartSampler
from cr_torchrl.grid.rules import N_ACTIONS, STOP, GridState


class ParkingEnv(ParallelEnv):
    """Cars with a front and a back cell, 7 actions, simultaneous moves and bounce-back.

    Agents are ``vehicle_<id>``. ``infos[agent]`` holds ``front`` and ``back`` as ``[x, y]`` and
    ``collision`` (whether the car was penalised for a collision in the step). A car that finishes leaves
    ``agents``; actions sent for it afterwards are ignored. ``rules="plain"`` (default, the paper's grid
    rules) or ``rules="body"`` (no handover, car bodies kept apart and clear of the obstacles, the move
    check; ``body_clearance``, ``obstacle_clearance``, ``move_clearance``, ``move_check`` set them), see
    :mod:`cr_torchrl.grid.rules`; up to 8 cars.
    """

    metadata = {"name": "cr_parking_v0", "render_modes": ["rgb_array", "human"], "render_fps": 4,
                "is_parallelizable": True}

    def __init__(self, scenario: str | Scenario | dict = "parking_4v", render_mode: str | None = None,
                 options: EnvOptions | None = None, **kwargs: Any):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.options = options or EnvOptions.from_kwargs(**kwargs)
        if options is not None and kwargs:
            raise TypeError("give either options= or keyword options, not both")
        self.core, self.renderer = build_core(scenario, self.options)
        self.scenario = self.core.scenario
        self.starts = StartSampler(self.core, self.options.random_start)
        self.render_mode = render_mode
        self.possible_agents = [f"vehicle_{v.id}" for v in self.scenario.vehicles]
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self._obs_space = spaces.Box(0, 255, shape=self.renderer.shape, dtype=np.uint8)
        self._act_space = spaces.Discrete(N_ACTIONS)
        self._action_spaces = {a: spaces.Discrete(N_ACTIONS) for a in self.possible_agents}
        self.agents: list[str] = []
        self.state_: GridState | None = None
        self._fig = None

    @functools.cache  # noqa: B019 - one space object per agent, as PettingZoo expects
    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._action_spaces[agent]

    # -- episode ---------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            for i, a in enumerate(self.possible_agents):
                self._action_spaces[a].seed(seed + i)
            self.starts.seed(seed)
        self.state_ = self.starts.reset(1)
        self.agents = list(self.possible_agents)
        obs = self.renderer.render(self.state_)[0]
        collided = np.zeros(self.core.n, dtype=bool)
        return ({a: obs[i] for i, a in enumerate(self.agents)},
                {a: self._info(i, collided) for i, a in enumerate(self.agents)})

    def step(self, actions: dict[str, Any]):
        if self.state_ is None:
            raise RuntimeError("call reset() before step()")
        live = self.agents
        act = np.full((1, self.core.n), STOP, dtype=np.int64)
        for a in live:
            if a in actions:
                act[0, self._index[a]] = int(actions[a])
        res = self.core.step(self.state_, act)
        self.state_ = res.state
        obs = self.renderer.render(res.state)[0]
        idx = [self._index[a] for a in live]
        collided = res.collided[0]
        out = ({a: obs[i] for a, i in zip(live, idx)},
               {a: float(res.reward[0, i]) for a, i in zip(live, idx)},
               {a: bool(res.terminated[0, i]) for a, i in zip(live, idx)},
               {a: bool(res.truncated[0, i]) for a, i in zip(live, idx)},
               {a: self._info(i, collided) for a, i in zip(live, idx)})
        self.agents = [a for a, i in zip(live, idx) if not (res.terminated[0, i] or res.truncated[0, i])]
        if self.render_mode == "human":
            self.render()
        return out

    def _info(self, i: int, collided: np.ndarray) -> dict[str, Any]:
        return {"front": self.state_.front[0, i].copy(), "back": self.state_.back[0, i].copy(),
                "collision": bool(collided[i])}

    # -- rendering -------------------------------------------------------------------------------------
    def render(self):
        if self.render_mode is None or self.state_ is None:
            return None
        img = self.renderer.overview(self.state_)
        if self.renderer.ppc < 10:  # compact observations: enlarge the overview for people
            k = -(-10 // self.renderer.ppc)
            img = img.repeat(k, 0).repeat(k, 1)
        if self.render_mode == "rgb_array":
            return img
        import matplotlib.pyplot as plt

        if self._fig is None:
            self._fig, ax = plt.subplots(figsize=(5, 5))
            self._im = ax.imshow(img)
            ax.set_axis_off()
            plt.ion()
            plt.show(block=False)
        self._im.set_data(img)
        self._fig.canvas.draw_idle()
        plt.pause(1.0 / self.metadata["render_fps"])
        return None

    def close(self):
        if self._fig is not None:
            import matplotlib.pyplot as plt

            plt.close(self._fig)
            self._fig = None

    def state(self) -> np.ndarray:
        """Global state: every car's [front, back] cells, [n, 2, 2]."""
        return np.stack([self.state_.front[0], self.state_.back[0]], axis=1)


def parallel_env(scenario: str | Scenario | dict = "parking_4v", **options: Any) -> ParkingEnv:
    """The PettingZoo ParallelEnv for a scenario (a name under conf/scenario/, a YAML path, or a dict)."""
    return ParkingEnv(scenario=scenario, **options)
