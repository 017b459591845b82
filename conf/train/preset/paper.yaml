# @package _global_
# The paper's setup as far as it is specified (section 5.1; reference section 5): 140x140 observations,
# NatureCNN, buffer 1e5, lr 5e-3 -> 2.5e-4 and epsilon 1 -> 0.2 over the first 70 %, the paper's rewards
# (unscaled), batch 32, gamma 0.99, one gradient step per 4 vector steps, hard target update every ~1e4
# transitions, uniform replay, no legal-move mask and no cell decoder, the paper's grid rules (plain). Everything not listed here is the
# default of cr_torchrl/config.py.
defaults:
  - override /model: nature
  - override /reward: paper
preset: paper
env:
  rules: plain            # the paper's grid rules
  pixels_per_cell: 10
  num_envs: 24
  max_steps: 500
  random_start: 0.0       # every episode at the scenario's start
  eval_escape: 0.0        # greedy evaluation and rollout stop at the first repeated configuration
reward:
  scale: 1.0
model:
  legal_actions: false
  decode_cells: false
buffer:
  batch_size: 32
  prioritized: false
loss:
  double_dqn: false
  n_steps: 1
  loss_function: smooth_l1
  hard_update_interval: 1000
optim:
  lr: 5.0e-3
  lr_end: 2.5e-4
  replay_ratio: 0.08
collector:
  frames_per_batch: 96
  total_frames: 12500000
  max_agent_steps: null
exploration:
  eps_end: 0.2
  decay_frac: 0.7
  decay_frames: null
train:
  eval_interval: 20000
  stop: first_solve
