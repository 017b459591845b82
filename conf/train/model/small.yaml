# The default network, every field's default in cr_torchrl/config.py (ModelConfig): a fixed cell decoder,
# a 1 x 1 conv per cell, a 3 x 3 / stride-2 conv, then an MLP head, for compact (2 px per cell) observations
