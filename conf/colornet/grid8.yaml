# Ablation of spec A1: a 8^3 clustering grid (eps follows A5 automatically). Otherwise as default.yaml.
defaults:
  - default
  - _self_

grid_levels: 8
