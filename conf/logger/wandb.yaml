# Weights & Biases, offline unless mode=online: files under <run folder>/logs/<family>/<view_set>/wandb
# (sync later with `wandb sync <folder>`).
name: wandb
project: thor2exp
mode: offline              # offline | online | disabled
entity: null
group: null
tags: []
