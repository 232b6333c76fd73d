# One accelerator if there is one (accelerator auto), else the CPU.
name: gpu
accelerator: auto
devices: 1
strategy: auto
precision: 32-true
log_every_n_steps: 50
enable_model_summary: false
