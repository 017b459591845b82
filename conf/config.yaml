# cr-train: Hydra composes one typed config (schema: cr_torchrl/config.py, TrainConfig).
# Swap any group on the command line: scenario=parking_2v env=pettingzoo model=nature preset=paper ...
defaults:
  - train_schema          # the dataclass schema from the ConfigStore: every group below is type-checked
  - scenario: parking_4v  # conf/scenario/*.yaml, the scenario files themselves
  - env: batched
  - reward: paper
  - model: small
  - collector: default
  - buffer: default
  - loss: default
  - optim: default
  - exploration: default
  - logger: tensorboard
  - train: default
  - preset: fast          # sets the tuned numbers across groups; preset=paper is the paper's setup
  - _self_

seed: 0
num_threads: 1            # 1 is fastest on a shared 2-core CPU (measured)
device: cpu
resume: null              # a run directory (or checkpoint file) to continue

hydra:
  job:
    chdir: false
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
