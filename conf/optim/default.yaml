lr: 1.0e-3
lr_end: null
lr_decay_frac: 0.7
replay_ratio: 1.0
max_grad_norm: 10.0
weight_decay: 0.0
