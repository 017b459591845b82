# N copies of the grid world in one batched TorchRL EnvBase (cr_torchrl.envs.batched): the default
# backend; every env option's default is in cr_torchrl/config.py (EnvConfig)
