# The paper's reward weights (section 5.1) with its Frobenius distance term: the defaults of
# cr_torchrl.grid.rules.Rewards (the config's scale, a positive factor on the total, is in cr_torchrl/config.py)
