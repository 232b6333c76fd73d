# @package _global_
# Spec §8.1 / A9: TOPS2 with Delta = identity (E^i = C^i^T, no colour similarity).
# NOT RUNNABLE YET: neither DescriptorParams.tops2 nor ColorNetworkParams has a Delta switch, so this file sets the
# missing key descriptor.descriptors.tops2.delta and the run fails naming it instead of silently evaluating the
# default descriptors.
ablation: tops2_no_delta
descriptor:
  descriptors:
    tops2:
      delta: identity
