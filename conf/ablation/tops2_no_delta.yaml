# @package _global_
# Spec §8.1 / A9: TOPS2 with Delta = identity (E^i = C^i^T, no colour similarity). New descriptors for training
# and test (new cache entries, a new M2 library: a library trained with Delta is refused by its descriptor key).
ablation: tops2_no_delta
descriptor:
  descriptors:
    tops2:
      delta: identity
