# Local parallel sweeps (hydra-joblib-launcher): one process per sweep point, n_jobs at a time.
# With n_jobs 2 on a 2-core machine, give each job num_threads=1 (the default 2 is for one job alone).
_target_: hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher
n_jobs: 2
backend: loky
prefer: processes
require: null
verbose: 0
timeout: null
pre_dispatch: 2*n_jobs
batch_size: auto
temp_folder: null
max_nbytes: null
mmap_mode: r
