# @package _global_
# The demo (scripts/demo.sh): all 16 procedural objects, our cluttered scenes, THOR / M2 only / THOR2 per
# occlusion level. A REDUCED recipe so that two seeds fit in ~15 minutes on 2 cores: a coarse view sphere
# (45° azimuth x 40° polar = 40 views per object at 400 x 300; THOR: 5° x 5° at 800 x 600), 10 epochs of batch 64
# instead of 100 of batch 32 (lr decay after epoch 6 instead of 50), one scene frame per condition (18 frames).
experiment: demo
dataset:                   # the evaluation set: our rendered scenes
  root: ${data_root}/scenes
render:
  views:
    azimuth_step_deg: 45
    polar_step_deg: 40
    width: 400
    height: 300
  scenes:
    environments: [warehouse, lounge]
    levels: [1, 2, 3]
    categories: [kitchen, food, tools]
    lights: [1]
    videos_per_condition: 1
    frames_per_video: 1
train:
  epochs: 10
  decay_after_epoch: 6
train_stage:
  batch_size: 64
eval_stage:
  scenes_per_condition: 1
