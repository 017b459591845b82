"""cr_torchrl: the grid world (PettingZoo + batched TorchRL env), DQN training, rollout and the planner."""

from cr_torchrl.envs.pettingzoo_env import ParkingEnv, parallel_env

__all__ = ["ParkingEnv", "parallel_env"]
