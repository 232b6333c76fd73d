# Run folders cannot collide: a microsecond stamp names each one.
run:
  dir: ${oc.env:THOR2EXP_OUTPUTS,outputs}/${hydra:job.config_name}/${now:%Y-%m-%d_%H-%M-%S-%f}
sweep:
  dir: ${oc.env:THOR2EXP_OUTPUTS,outputs}/${hydra:job.config_name}_multirun/${now:%Y-%m-%d_%H-%M-%S-%f}
  subdir: ${hydra:job.num}
job:
  chdir: false
