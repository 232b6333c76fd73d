# @package _global_
# Spec A17 alternative (issue 22): each family's decision confidence replaced by its percentile among that family's
# validation confidences (the library's synthetic validation rows), then the paper's max rule. No test label is used.
ablation: fusion_percentile
eval:
  fusion: percentile
