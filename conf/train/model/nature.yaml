# NatureCNN (Stable-Baselines3 CnnPolicy): the paper's network, for 140x140 observations
name: nature
channels: [32, 64, 64]
kernels: [8, 4, 3]
strides: [4, 2, 1]
paddings: null
hidden: [512]
