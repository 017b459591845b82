# @package _global_
# The default preset: the defaults of cr_torchrl/config.py, chosen and measured to learn fast on a 2-core
# CPU (scripts/bench_train.py). What the policy optimises is the paper's reward times a positive scale;
# everything else is how it learns:
#   - compact observations (2 px per cell: 28 x 28) read by a fixed cell decoder and a small CNN;
#   - only moves that a wall does not refuse (those are never better than Stop);
#   - reward scale 1e-3 (TD targets O(1-10)), 3-step returns, double DQN, TorchRL's prioritized replay;
#   - 128 copies in the batched env, a replay ratio of 3 car-samples per car transition;
#   - training episodes truncate at 100 steps (and bootstrap); evaluation and cr-rollout keep 500;
#   - exploring starts: in a training reset each car starts, with probability 0.5, at a random pose from
#     which it can arrive alone; evaluation and cr-rollout start at the scenario's start;
#   - train.stop=best: training goes on after the first solve for a shorter makespan.
preset: fast
