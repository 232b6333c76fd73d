# @package _global_
# Spec §6.3 step 12 / §6.4 step 22 (object unity) off: no Rz(pi) occlusion flip (new test descriptors, a new
# evaluation cache entry; the library is reused, training views are never flipped) and always the largest L.
ablation: no_object_unity
eval:
  layer_source: max
descriptor:
  view:
    occlusion_flip: false
