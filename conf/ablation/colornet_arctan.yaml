# @package _global_
# Spec A3: the paper's literal hue lens xi + arctan(b*/a*) instead of atan2. Needs a library trained the same way.
defaults:
  - override /colornet: arctan
ablation: colornet_arctan
