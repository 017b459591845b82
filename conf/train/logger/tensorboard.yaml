# TorchRL's TensorboardLogger under <run dir>/tb: the default (cr_torchrl/config.py, LoggerConfig)
