eval_interval: 20000      # env frames between greedy evaluations
stop_on_solve: true       # stop at the first evaluation that brings every car home with no collision
checkpoint_interval: 100000
policy_file: policy.pt
