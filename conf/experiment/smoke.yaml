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
