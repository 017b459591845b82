# N copies of the grid world in one batched TorchRL EnvBase (cr_torchrl.envs.batched)
backend: batched
num_envs: 128
parallel: false
pixels_per_cell: 2
max_steps: 500
eval_max_steps: 500
arrival: null
