# @package _global_
# Tiny, for tests: 4 procedural objects (2 same-shape pairs), a very coarse sphere at 160 x 120, 2 scene frames,
# 2 epochs. Numbers from it mean nothing; it only proves that every stage runs.
experiment: smoke
defaults:
  - override /colornet: grid8
  - override /render@render.scenes: scenes_small
workers: 1
progress: false
contact:
  n_views: 2
  n_scenes: 1
dataset:                   # the evaluation set: our rendered scenes
  root: ${data_root}/scenes
render:
  objects:
    include: [can_red, can_blue, mug_red, mug_blue]
  views:
    azimuth_step_deg: 90
    polar_step_deg: 40
    width: 160
    height: 120
  scenes:
    environments: [warehouse]
    levels: [1]
    categories: [kitchen, food]
    frames_per_video: 1
train:
  epochs: 2
  decay_after_epoch: 0
eval:
  bootstrap_resamples: 100
eval_stage:
  figures: false
vit:                       # a minimal ViT stage (1 block of width 32 on 32 x 32 crops, 1 epoch): it only has to run
  enabled: true
  model:
    img_size: 32
    patch_size: 8
    embed_dim: 32
    depth: 1
    num_heads: 2
  crops:
    size: 32
    mask_background: true
  train:
    epochs: 1
    warmup_epochs: 0.0
  batch_size: 16
