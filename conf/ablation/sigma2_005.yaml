# @package _global_
# Spec A10: TOPS2 strip thickness sigma2 = 0.05 scaled units (n_s_max = 16). New descriptors: needs a library
# trained with the same setting (thor2-train descriptor.descriptors.tops2.strip_width=0.05).
ablation: sigma2_005
descriptor:
  descriptors:
    tops2:
      strip_width: 0.05
