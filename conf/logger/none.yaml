backend: none
exp_name: dqn
log_interval: 5
progress: auto
eval_image: false
