# @package _global_
# PyTorch's defaults instead of Keras': Kaiming-uniform Linear init, BN momentum 0.1 / eps 1e-5, cross-entropy on
# the output BN values as logits, Adam eps 1e-8.
model:
  hidden: [512, 256, 128, 64]
  dropout: 0.2
  output_bn: true
  preset: torch
  init: null
  bn_momentum: null
  bn_eps: null
  loss: null
  clip_eps: 1.0e-07
train:
  adam_eps: 1.0e-08
