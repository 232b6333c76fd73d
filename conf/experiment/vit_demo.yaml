# @package _global_
# The demo's ViT row: ViT-Tiny, random initialisation, a few epochs on the demo's synthetic crops (thor2-main's
# data_root/views), predictions of the demo scenes (data_root/scenes). Not the paper's ViT-B/16 (the summary says so).
#   thor2-vit experiment=vit_demo
defaults:
  - override /vit_model: tiny
name: vit_demo
dataset:
  root: ${paths.output_root}/default/views
eval_dataset:
  _target_: uwis
  root: ${paths.output_root}/default/scenes
train:
  epochs: 3
  warmup_epochs: 1.0
