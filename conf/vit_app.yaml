# thor2-vit: the RGB-D ViT baseline (Tziafas & Kasaei 2023) on synthetic crops, optionally + real YCB images,
# evaluated on a frame dataset (docs/vit.md).
#   thor2-vit experiment=vit_synthetic dataset.root=outputs/default/views
#   thor2-vit experiment=vit_real20 dataset.root=... real.root=/data/ycb_real       # S + 20 % YCB
#   thor2-vit experiment=vit_synthetic dataset.root=... eval_dataset._target_=uwis eval_dataset.root=/data/uwis
#   thor2-vit -m experiment=vit_synthetic,vit_real20,vit_real100 dataset.root=... real.root=... seed=0,1,2
defaults:
  - paths: default
  - dataset@dataset: synthetic
  - vit_model: base
  - hydra: default
  - _self_
  - experiment: null

name: vit                  # experiment name: the output folder <output_root>/<name>/seed<seed>
output_root: ${paths.output_root}/vit   # model folders <output_root>/<name>/seed<seed>/
cache_dir: ${paths.cache_dir}   # crop entries (vit_crops_*) live beside the descriptor ones
seed: 0                    # lightning.seed_everything (shuffles, drop path); initial weights: model.init_seed
view_set: all              # training views of the synthetic library: front | side | top | all
objects: null              # library objects (null = all)
real: null                 # YCB real images joining the training side: a conf/dataset/ycb_real.yaml mapping
eval_dataset:              # a frame dataset to evaluate on: _target_ uwis | ocid | ... + its reader arguments
  _target_: null           # null = no evaluation
  root: null
crops:                     # thor2exp.geometry.crops.CropParams
  size: 224
  pad: 0.1
  min_side: 16
  mask_background: false
  normals:
    fill_iterations: 10
    min_depth_m: 1.0e-06
    max_depth_m: null
split:                     # the descriptor DataModules' split (thor2exp.data.library.SplitParams)
  mode: random
  val_fraction: 0.2
  seed: 2022
  group_azimuth_deg: 30
  group_polar_deg: 30
train:                     # thor2exp.models.vit_module.ViTTrainParams
  epochs: 30
  lr: 1.0e-04
  min_lr: 1.0e-06
  weight_decay: 0.05
  betas: [0.9, 0.999]
  eps: 1.0e-08
  warmup_epochs: 2.0
  label_smoothing: 0.0
trainer:                   # lightning.Trainer arguments
  accelerator: auto
  devices: 1
  strategy: auto
  precision: auto          # auto = bf16-mixed when CUDA is available, else 32-true
  deterministic: true
  log_every_n_steps: 50
  limit_train_batches: null
  limit_val_batches: null
  fast_dev_run: false
  enable_model_summary: false
logger:                    # csv | wandb (offline unless mode=online) | none; files inside the run folder
  name: csv
batch_size: 32
eval_batch_size: 64
num_workers: 0
prepare_workers: 1
progress: true
strict: false

hydra:
  job:
    name: thor2-vit        # the run's log file: <run folder>/thor2-vit.log
