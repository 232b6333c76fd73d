# @package _global_
# The demo (scripts/demo.sh): all 16 procedural objects, our cluttered scenes, THOR / M2 only / THOR2 / a tiny ViT
# per environment x occlusion level (Table II's layout). Every M1 / M2 model trains on THOR'S OWN SCHEDULE (batch 32,
# 100 epochs, lr 1e-2 -> 1e-3 after epoch 50, the last epoch's weights: conf/run.yaml's train block, untouched here),
# so that its models converge (thor2-train reports each model's convergence; docs/experiments.md). Reduced, because
# none of it decides convergence: the VIEW SPHERE (45° azimuth x 40° polar = 40 views per object at 400 x 300 instead
# of THOR's 5° x 5° = 2376 at 800 x 600: fewer rows per epoch, the same 100 epochs) and the SCENES (one frame per
# condition: 18 frames, 94 objects). Two seeds fit in about 35-45 minutes on 2 cores, setup included
# (docs/experiments.md). Speed without changing a weight: the six (family, view set) groups, split into balanced
# sub-groups, train two at a time in their own processes (train_stage.jobs; byte-identical to jobs: 1), and the resume
# checkpoint is written every 10 epochs. The 7-minute look with the old reduced recipe is experiment=demo_quick
# (its models do NOT converge).
experiment: demo
experiment_notes:
  - "demo: reduced DATA, THOR's training schedule. 40 views per object at 400x300 (THOR: 2376 at 800x600) and 18 scene frames (94 objects); every model trained as THOR (batch 32, 100 epochs, lr 1e-2 -> 1e-3 after epoch 50, last-epoch weights)."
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
train_stage:
  batch_size: 32
  jobs: 2
  checkpoint_every_n_epochs: 10
eval_stage:
  scenes_per_condition: 1
# The demo's ViT row (stage 05b_vit): a TINY ViT trained BRIEFLY from random weights on the demo's synthetic crops,
# NOT the paper's pretrained ViT-B/16 (the printed report says so). Sized for ~60 s per seed on a quiet 2-core
# machine: 4 blocks of width 96 (3 heads), 8 x 8 patches of 48 x 48 crops (36 tokens), 8 epochs of the 512 training
# crops at lr 1e-3. Crops mask the background (the views are rendered on black; THOR gets the instance mask too):
# without it this ViT scored ~12 % on the scenes against ~65 % with it (one seed, docs/vit.md).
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
