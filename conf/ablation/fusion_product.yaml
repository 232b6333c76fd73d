# @package _global_
# Spec A17 alternative (issue 22): per view set the product of the M1 and M2 class distributions (the sum of their
# log-probabilities, renormalised), then THOR's rule step. Evaluation only: reuses the library.
ablation: fusion_product
eval:
  fusion: product
