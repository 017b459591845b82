"""The PettingZoo env as a TorchRL env: ``PettingZooWrapper`` with this project's settings."""

from __future__ import annotations

from typing import Any

from torchrl.envs import EnvBase, PettingZooWrapper, SerialEnv

from cr_opt.scenario import Scenario
from cr_torchrl.envs.options import EnvOptions
from cr_torchrl.envs.pettingzoo_env import ParkingEnv

GROUP = "agents"


class ParkingWrapper(PettingZooWrapper):
    """``PettingZooWrapper`` with ``agents`` read directly from the env.

    The base class reaches ``self.agents`` through ``_EnvWrapper.__getattr__``, which builds ``dir(self)``
    on every lookup; it is called several times per step and was about a quarter of the wrapper's cost.
    """

    @property
    def agents(self) -> list[str]:
        return self._env.agents

    @property
    def possible_agents(self) -> list[str]:
        return self._env.possible_agents


def wrap(pz_env: ParkingEnv, device: str = "cpu") -> ParkingWrapper:
    """Wrap so that a car that finishes early drops out (masked) and the episode goes on."""
    return ParkingWrapper(pz_env, group_map={GROUP: list(pz_env.possible_agents)}, use_mask=True,
                          done_on_any=False, categorical_actions=True, device=device)


def make_pettingzoo_env(scenario: str | Scenario | dict = "parking_4v", num_copies: int = 1,
                        options: EnvOptions | None = None, **kwargs: Any) -> EnvBase:
    """The wrapped PettingZoo env; several copies run in a TorchRL ``SerialEnv``."""
    opts = options or EnvOptions.from_kwargs(**kwargs)

    def make() -> ParkingWrapper:
        return wrap(ParkingEnv(scenario, options=opts))

    if num_copies == 1:
        return make()
    return SerialEnv(num_copies, make)
