# @package _global_
# Spec A17 alternative: fuse M1 and M2 per view set (the more confident softmax, tie M1) before the rule step.
ablation: fusion_per_set
eval:
  fusion: per_set
