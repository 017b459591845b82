# Reward sweeps on a Slurm cluster (hydra-submitit-launcher): one job per sweep point, each a full cr-train.
#   cr-train -m hydra/launcher=submitit_slurm hydra.launcher.partition=<yours> reward.collision=-1000,-100
# The same sweep runs locally through submitit with hydra/launcher=submitit_local (tests do that).
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
timeout_min: 60          # the default preset solves parking_4v in well under 15 min on 2 CPU cores
cpus_per_task: 2
gpus_per_node: null
tasks_per_node: 1
mem_gb: 8
nodes: 1
name: ${hydra.job.name}
stderr_to_stdout: false
partition: null
qos: null
comment: null
constraint: null
exclude: null
gres: null
cpus_per_gpu: null
gpus_per_task: null
mem_per_gpu: null
mem_per_cpu: null
account: null
signal_delay_s: 120
max_num_timeout: 0       # raise together with resume= support in a requeue wrapper
additional_parameters: {}
array_parallelism: 64
setup: null
