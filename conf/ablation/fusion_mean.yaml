# @package _global_
# Spec A17 variant: average the M1 and M2 probability vectors per view set, then THOR's rule step.
ablation: fusion_mean
eval:
  fusion: mean
