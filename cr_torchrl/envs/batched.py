"""N copies of the grid world in one batched TorchRL env.

It steps the same :class:`~cr_torchrl.grid.rules.GridCore` as the PettingZoo env, over ``N`` copies at
once, and produces the same tensordict keys, specs and values as that env wrapped in
``PettingZooWrapper(group_map={"agents": ...}, use_mask=True, done_on_any=False, categorical_actions=True)``
(with a leading batch dimension). The wrapper's conventions are kept exactly: a car that finished in an
earlier step has zero observation, info and reward, ``done = terminated = truncated = True`` and
``mask = False``; the root done flags are the all-reduction of the cars' flags.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded, UnboundedDiscrete
from torchrl.envs import EnvBase

from cr_opt.scenario import Scenario
from cr_torchrl.envs.options import EnvOptions, build_core
from cr_torchrl.envs.starts import StartSampler
from cr_torchrl.grid.rules import N_ACTIONS

GROUP = "agents"


class BatchedParkingEnv(EnvBase):
    """``batch_size=[N]`` copies of one scenario; same keys and specs as the wrapped PettingZoo env."""

    batch_locked = True

    def __init__(self, scenario: str | Scenario | dict = "parking_4v", num_envs: int = 64,
                 options: EnvOptions | None = None, device: str | torch.device = "cpu", **kwargs: Any):
        if options is not None and kwargs:
            raise TypeError("give either options= or keyword options, not both")
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        self.options = options or EnvOptions.from_kwargs(**kwargs)
        self.core, self.renderer = build_core(scenario, self.options)
        self.scenario = self.core.scenario
        self.num_envs, self.n_agents = num_envs, self.core.n
        self.agent_names = [f"vehicle_{v.id}" for v in self.scenario.vehicles]
        self._make_specs()
        self.starts = StartSampler(self.core, self.options.random_start)
        self.gstate = self.starts.reset(num_envs)

    @classmethod
    def like(cls, pz_env, num_envs: int, device: str | torch.device = "cpu") -> BatchedParkingEnv:
        """N copies of the core of an existing PettingZoo ``ParkingEnv``, with the same options."""
        return cls(pz_env.scenario, num_envs=num_envs, options=pz_env.options, device=device)

    def _make_specs(self) -> None:
        N, n = self.num_envs, self.n_agents
        obs_shape = (N, n, *self.renderer.shape)
        d = self.device
        self.observation_spec = Composite(
            {GROUP: Composite(
                observation=UnboundedDiscrete(shape=obs_shape, dtype=torch.uint8, device=d),
                mask=Categorical(n=2, shape=(N, n), dtype=torch.bool, device=d),
                info=Composite(front=Unbounded(shape=(N, n, 2), device=d),
                               back=Unbounded(shape=(N, n, 2), device=d),
                               collision=Unbounded(shape=(N, n), device=d), shape=(N, n)),
                shape=(N, n))}, shape=(N,))
        self.action_spec = Composite(
            {GROUP: Composite(action=Categorical(n=N_ACTIONS, shape=(N, n), dtype=torch.int64, device=d),
                              shape=(N, n))}, shape=(N,))
        self.reward_spec = Composite(
            {GROUP: Composite(reward=Unbounded(shape=(N, n, 1), device=d), shape=(N, n))}, shape=(N,))
        flag = {k: Categorical(n=2, shape=(N, n, 1), dtype=torch.bool, device=d)
                for k in ("done", "terminated", "truncated")}
        root = {k: Categorical(n=2, shape=(N, 1), dtype=torch.bool, device=d)
                for k in ("done", "terminated", "truncated")}
        self.done_spec = Composite({**root, GROUP: Composite(flag, shape=(N, n))}, shape=(N,))

    # -- helpers ---------------------------------------------------------------------------------------
    def _t(self, a: np.ndarray) -> torch.Tensor:
        t = torch.from_numpy(np.ascontiguousarray(a))
        return t if self.device == torch.device("cpu") else t.to(self.device)

    def _obs_td(self, obs: np.ndarray, mask: np.ndarray, info_live: np.ndarray, collided: np.ndarray) -> dict:
        st = self.gstate
        live = info_live[..., None]
        return {
            "observation": self._t(obs),
            "mask": self._t(mask),
            "info": {"front": self._t(np.where(live, st.front, 0).astype(np.float32)),
                     "back": self._t(np.where(live, st.back, 0).astype(np.float32)),
                     "collision": self._t((collided & info_live).astype(np.float32))},
        }

    # -- EnvBase API -----------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        N, n = self.num_envs, self.n_agents
        which = np.ones(N, dtype=bool)
        if tensordict is not None:
            r = tensordict.get("_reset", None)
            if r is None:
                r = tensordict.get((GROUP, "_reset"), None)
                r = None if r is None else r.reshape(N, -1).any(-1)
            if r is not None:
                which = r.reshape(N).cpu().numpy().astype(bool)
        if which.all():
            self.gstate = self.starts.reset(N)
        else:
            self.gstate.assign(which, self.starts.reset(N))
        st = self.gstate
        obs = self.renderer.render(st)
        obs[st.done] = 0
        alive = ~st.done
        group = self._obs_td(obs, alive, alive, np.zeros((N, n), dtype=bool))
        false_car = torch.zeros(N, n, 1, dtype=torch.bool, device=self.device)
        group.update(done=false_car, terminated=false_car.clone(), truncated=false_car.clone())
        false = torch.zeros(N, 1, dtype=torch.bool, device=self.device)
        return TensorDict({GROUP: TensorDict(group, batch_size=(N, n)), "done": false,
                           "terminated": false.clone(), "truncated": false.clone()},
                          batch_size=(N,), device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        N, n = self.num_envs, self.n_agents
        action = tensordict.get((GROUP, "action")).reshape(N, n).cpu().numpy()
        before = self.gstate.done  # finished in an earlier step: "dead" to the wrapper
        res = self.core.step(self.gstate, action)
        self.gstate = res.state
        obs = self.renderer.render(res.state)
        obs[before] = 0
        term = res.terminated | before
        trunc = res.truncated | before
        done = term | trunc
        group = self._obs_td(obs, ~done, ~before, res.collided)
        group.update(reward=self._t(res.reward[..., None]), done=self._t(done[..., None]),
                     terminated=self._t(term[..., None]), truncated=self._t(trunc[..., None]))
        return TensorDict({GROUP: TensorDict(group, batch_size=(N, n)),
                           "done": self._t(done.all(1, keepdims=True)),
                           "terminated": self._t(term.all(1, keepdims=True)),
                           "truncated": self._t(trunc.all(1, keepdims=True))},
                          batch_size=(N,), device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        # The dynamics are deterministic; exploration noise is seeded by the policy, exploring starts here.
        if seed is not None:
            self.starts.seed(seed)

    # -- views ---------------------------------------------------------------------------------------
    def cells(self) -> tuple[np.ndarray, np.ndarray]:
        """Current (front, back) cells, each [N, n, 2]."""
        return self.gstate.front.copy(), self.gstate.back.copy()
