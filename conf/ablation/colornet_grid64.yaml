# @package _global_
# Spec A1: the colour network built on a 64^3 sub-grid. Needs a library trained the same way.
defaults:
  - override /colornet: grid64
ablation: colornet_grid64
