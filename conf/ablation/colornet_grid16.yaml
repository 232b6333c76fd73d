# @package _global_
# Spec A1: the colour network built on a 16^3 sub-grid (a new n_c, new TOPS2). Needs a library trained the same way.
defaults:
  - override /colornet: grid16
ablation: colornet_grid16
