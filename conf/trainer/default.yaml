# lightning.Trainer arguments (thor2exp.models.app.build_trainer_kwargs): one CPU process.
name: default
accelerator: cpu
devices: 1
strategy: auto
precision: 32-true
log_every_n_steps: 50
enable_model_summary: false
