gamma: 0.99
double_dqn: true
n_steps: 1
loss_function: l2
target_update: hard
hard_update_interval: 250
tau: 0.005
