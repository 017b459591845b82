# cr-train: Hydra composes one typed config. The schema and every default are the dataclasses of
# cr_torchrl/config.py (TrainConfig; the defaults are the default preset's). The files below hold only
# what differs from them: swap a group on the command line (env=pettingzoo model=nature preset=paper ...)
# or set any value (collector.total_frames=200000, scenario=path/to/lot.yaml).
defaults:
  - train_schema          # the dataclass schema from the ConfigStore: every value is type-checked
  - env: batched
  - reward: paper
  - model: small
  - logger: tensorboard
  - preset: fast          # preset=paper is the paper's setup
  - _self_

hydra:
  job:
    chdir: false
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  callbacks:
    # sweep_summary.csv / .md / .png in the sweep folder at the end of `cr-train -m` (cr-sweep-report
    # rebuilds them); drop with ~hydra.callbacks.sweep_summary
    sweep_summary:
      _target_: cr_torchrl.sweep.SweepSummary
