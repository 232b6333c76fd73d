# @package hydra.launcher
# Parallel jobs on one machine (hydra-joblib-launcher==1.2.0): thor2-run -m ... hydra/launcher=joblib
# Replaces the plugin's own config of this name (the keys are its JobLibLauncherConf fields). Two jobs by default:
# each job is single-threaded-ish training; set n_jobs to the cores you have. Prepare the descriptor caches first
# (one seed alone) so that concurrent jobs do not compute the same missing entry twice.
_target_: hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher
n_jobs: 2
backend: null
prefer: processes
require: null
verbose: 0
timeout: null
pre_dispatch: 2*n_jobs
batch_size: auto
temp_folder: null
max_nbytes: null
mmap_mode: r
