# Run folders cannot collide: a microsecond stamp names each one; a sweep's jobs get <sweep dir>/<job number>.
# (hydra.sweep.dir is resolved before any job runs, where the ${hydra:...} resolver is not available yet, so it
# names the config through the plain interpolation ${hydra.job.config_name}.)
run:
  dir: ${paths.output_root}/${hydra.job.config_name}/${now:%Y-%m-%d_%H-%M-%S-%f}
sweep:
  dir: ${paths.output_root}/${hydra.job.config_name}_multirun/${now:%Y-%m-%d_%H-%M-%S-%f}
  subdir: ${hydra.job.num}
job:
  chdir: false
# The console shows the apps' own lines and warnings; INFO records (build steps, library details) go to the run's
# log file only (<run folder>/<app>.log keeps everything at INFO).
job_logging:
  handlers:
    console:
      level: WARNING
