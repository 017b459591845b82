# The PettingZoo ParallelEnv through torchrl's PettingZooWrapper; num_envs copies in a SerialEnv
# (parallel: true for a ParallelEnv of worker processes, slower on 2 cores)
backend: pettingzoo
num_envs: 8
