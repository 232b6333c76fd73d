# @package _global_
# Spec §6.3 step 12 / §6.4 step 22 (object unity) off: no Rz(pi) occlusion flip and always the largest L.
# NOT RUNNABLE YET: DescribeParams has no switch for the Rz(pi) flip (thor2exp.geometry.ViewParams has none), so
# this file sets the missing key descriptor.view.occlusion_flip and the run fails naming it instead of silently
# evaluating the default descriptors. The layer half alone is eval.layer_source=max.
ablation: no_object_unity
eval:
  layer_source: max
descriptor:
  view:
    occlusion_flip: false
