# @package _global_
# Spec A10: TOPS2 strip thickness sigma2 = 0.1 scaled units (n_s_max = 8). Needs a library trained the same way.
ablation: sigma2_010
descriptor:
  descriptors:
    tops2:
      strip_width: 0.1
