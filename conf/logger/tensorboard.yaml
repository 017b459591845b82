backend: tensorboard   # TorchRL TensorboardLogger under <run dir>/tb
exp_name: dqn
log_interval: 5
progress: auto         # bar (tqdm), lines, none
eval_image: true
