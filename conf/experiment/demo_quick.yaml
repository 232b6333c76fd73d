# @package _global_
# The quick look (scripts/demo.sh --quick, ~7 minutes for two seeds on 2 cores): the demo's data with the OLD REDUCED
# RECIPE, 10 epochs of batch 64 (150 steps per model) instead of THOR's 100 epochs of batch 32. Its models do NOT
# converge (thor2-train lists them as not_converged: M1's BatchNorm running statistics still carry their initial
# values, its L >= 3 models have learned only the ones padding; docs/experiments.md), so THOR's row here says nothing
# about THOR. Use it to see every stage run; use experiment=demo for numbers.
experiment: demo_quick
experiment_notes:
  - "demo_quick: UNCONVERGED models (10 epochs of batch 64 = 150 steps per model, not THOR's 100 epochs of batch 32); numbers are a smoke test of the pipeline, not results. Use experiment=demo."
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
  jobs: 2
  checkpoint_every_n_epochs: 5
eval_stage:
  scenes_per_condition: 1
# The demo's ViT row (stage 05b_vit): a TINY ViT trained BRIEFLY from random weights on the demo's synthetic crops,
# NOT the paper's pretrained ViT-B/16 (the printed report says so). Sized for ~60 s per seed on a quiet 2-core
# machine (crops, cached across seeds, + training + predicting the 94 scene objects; measured ~30-50 s on the loaded
# build machine): 4 blocks of width 96 (3 heads), 8 x 8 patches of 48 x 48 crops (36 tokens), 8 epochs of the 512
# training crops at lr 1e-3. Crops mask the background (the views are rendered on black; THOR gets the instance
# mask too): without it this ViT scored ~12 % on the scenes against ~65 % with it (one seed, docs/vit.md).
vit:
  enabled: true
  model:
    img_size: 48
    patch_size: 8
    embed_dim: 96
    depth: 4
    num_heads: 3
  crops:
    size: 48
    mask_background: true
  train:
    epochs: 8
    lr: 1.0e-03
    warmup_epochs: 1.0
