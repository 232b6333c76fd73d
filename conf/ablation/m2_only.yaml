# @package _global_
# M2 alone (TOPS2 library through THOR's decision; spec §8.1 footnote "either alone is ~7 % worse").
ablation: m2_only
eval:
  methods: [m2_only]
  mcnemar: []
