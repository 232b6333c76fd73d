# @package _global_
# Spec A17 alternative (issue 22): each family's temperature fitted (NLL) on the library's own validation rows of the
# synthetic views, p_T ∝ exp(log p / T), each family's rule step, then the paper's max rule. No test label is used.
ablation: fusion_calibrated
eval:
  fusion: calibrated
