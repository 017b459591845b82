# @package _global_
# The default preset: chosen and measured to learn fast on a 2-core CPU (scripts/bench_train.py).
# What the policy optimises is the paper's reward (reward=paper) times a positive scale; everything else
# here is how it learns:
#   - compact observations (2 px per cell: 28 x 28) read by a fixed cell decoder (one-hot object class per
#     cell) and a small CNN;
#   - only moves that a wall does not refuse (those are never better than Stop);
#   - reward scale 1e-3 (TD targets O(1-10)), n-step returns, double DQN, prioritized replay;
#   - 128 copies in the batched env, a replay ratio of 3 car-samples per car transition;
#   - training episodes truncate at 100 steps (and bootstrap: the step limit is not part of the MDP); the
#     greedy evaluation and cr-rollout keep the 500-step limit.
preset: fast
env:
  num_envs: 128
  pixels_per_cell: 2
  max_steps: 100
  eval_max_steps: 500
reward:
  scale: 1.0e-3
model:
  channels: [16, 32]
  kernels: [1, 3]
  strides: [1, 2]
  paddings: [0, 1]
  hidden: [128]
  legal_actions: true
  decode_cells: true
collector:
  frames_per_batch: 1024
  total_frames: 600000
  max_agent_steps: 2000000
buffer:
  size: 100000
  batch_size: 256
  prioritized: true
loss:
  gamma: 0.99
  double_dqn: true
  n_steps: 3
  hard_update_interval: 200
optim:
  lr: 1.0e-3
  replay_ratio: 3
exploration:
  eps_start: 1.0
  eps_end: 0.05
  decay_frames: 150000
  spread: 0.0
train:
  eval_interval: 16384
