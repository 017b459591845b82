# cr-pipeline: the whole chain (see cr_torchrl/pipeline.py). Override on the command line, e.g.
#   cr-pipeline strategy=planner scenario=parking_2v
defaults:
  - pipeline_schema
  - scenario: parking_4v  # a scenario under conf/scenario/ (put new ones there)
  - _self_

strategy: dqn             # dqn | planner | file
path: null                # strategies file, for strategy=file
checkpoint: null          # trained policy or training run dir: skip training
train: []                 # extra cr-train overrides, e.g. '[collector.total_frames=200000]'
plan: [--budget, "60"]    # extra cr-plan arguments
opt: []                   # extra cr-opt solve arguments, e.g. '[--set,d_min=0.1]'
figures: true
seed: 0
out: ???                  # set from the Hydra run directory

hydra:
  run:
    dir: outputs/pipeline/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
