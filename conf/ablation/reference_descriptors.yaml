# @package _global_
# Spec §9.3: the reference's compat behaviour instead of our fixed defaults (THOR's image-border quirks,
# Open3D's OBB, the [:-2] translation bug, face labels for every object). Needs a library trained the same way.
ablation: reference_descriptors
descriptor:
  cloud:
    boundary_compat: true
  view:
    obb: open3d
  synthetic:
    translate_compat: true
  facts:
    face_labels: always
