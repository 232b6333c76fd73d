# @package _global_
# Spec §9.3: the THOR reference preset (conf/descriptor/reference.yaml: THOR's border quirks, Open3D's OBB and voxel
# order, THOR's flow and point order) instead of the default descriptor settings. Needs a library trained the same way.
defaults:
  - override /descriptor: reference
ablation: reference_descriptors
