# @package _global_
# THOR alone (M1 on TOPS; spec §6.4-6.6): no M2 models needed.
ablation: thor
eval:
  methods: [thor]
  mcnemar: []
