# @package _global_
# The paper's setup as far as it is specified (section 5.1; reference section 5): 140x140 observations,
# NatureCNN, buffer 1e5, lr 5e-3 -> 2.5e-4 and epsilon 1 -> 0.2 over the first 70 %, the paper's rewards,
# batch 32, gamma 0.99, one gradient step per 4 vector steps, hard target update every ~1e4 transitions.
defaults:
  - override /model: nature
  - override /reward: paper
preset: paper
env:
  pixels_per_cell: 10
  num_envs: 24
reward:
  scale: 1.0
buffer:
  size: 100000
  batch_size: 32
loss:
  gamma: 0.99
  double_dqn: false
  n_steps: 1
  loss_function: smooth_l1
  target_update: hard
  hard_update_interval: 1000
optim:
  lr: 5.0e-3
  lr_end: 2.5e-4
  lr_decay_frac: 0.7
  replay_ratio: 0.08
collector:
  frames_per_batch: 96
  total_frames: 12500000
exploration:
  eps_start: 1.0
  eps_end: 0.2
  decay_frac: 0.7
  decay_frames: null
