size: 100000      # car transitions
batch_size: 256
storage: tensor   # or memmap (files under the run directory)
prioritized: false
alpha: 0.6
beta: 0.4
