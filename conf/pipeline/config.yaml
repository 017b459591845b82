# cr-pipeline: the whole chain (see cr_torchrl/pipeline.py). Override on the command line, e.g.
#   cr-pipeline strategy=planner scenario=parking_2v
#   cr-pipeline scenario=path/to/lot.yaml
# (This folder, not conf/, is the Hydra root, so that scenario= takes a name or a path.)
defaults:
  - pipeline_schema
  - _self_

scenario: parking_4v      # a name under conf/scenario/ or a path to a scenario YAML file
strategy: dqn             # dqn | planner | file
path: null                # strategies file, for strategy=file
checkpoint: null          # trained policy or training run dir: skip training
train: []                 # extra cr-train overrides, e.g. "train=['collector.total_frames=200000']"
plan: [--budget, "60"]    # extra cr-plan arguments
# the replay check of the strategies (cr-plan --check): the physical rules (no handover, car bodies 0.3 m
# apart and 0.05 m clear of the obstacles); [] checks the plain grid rules only
check: [--no-handover, --body-clearance, "0.3", --obstacle-clearance, "0.05"]
opt: []                   # extra cr-opt solve arguments, e.g. "opt=[--set,'d_min=0.1']"
figures: true
seed: 0
out: ???                  # set from the Hydra run directory

hydra:
  run:
    dir: outputs/pipeline/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
