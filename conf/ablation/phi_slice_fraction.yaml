# @package _global_
# Spec A12: Phi normalised per slice (C^i / the slice's point count) instead of literal counts. Needs a library
# trained the same way.
ablation: phi_slice_fraction
descriptor:
  descriptors:
    tops2:
      phi_norm: slice_fraction
