# thor2-run: the composed THOR2 pipeline (docs/experiments.md). Experiments are `# @package _global_` diffs:
#   thor2-run experiment=demo                                   # the demo (THOR's schedule, reduced data, procedural objects)
#   thor2-run -m experiment=smoke seed=1,2                      # a seed sweep; thor2-aggregate <sweep dir>
#   thor2-run -m experiment=demo seed=2019,2020,2021,2022,2023 ablation=thor2,fusion_per_set
# Stages: colour network -> training views (render) -> descriptor caches -> M1/M2 library -> [RGB-D ViT, vit.enabled]
# -> evaluation -> report;
# each is skipped when its content-keyed result exists (colour network and descriptor caches: cache keys; renders:
# COMPLETE markers; library: <data_root>/library/<key>/seed<seed>; evaluation: <data_root>/eval/<key>).
defaults:
  - paths: default
  - hydra: default
  - colornet: default
  - descriptor: default
  - render/objects@render.objects: procedural
  - render@render.views: views
  - render@render.scenes: scenes
  - dataset: scenes          # the evaluation dataset (our rendered scenes by default)
  - model: keras
  - trainer: default
  - logger: csv
  - vit_model@vit.model: tiny   # the ViT stage's model (conf/vit_model/; used only with vit.enabled)
  - _self_
  - experiment: demo         # conf/experiment/<name>.yaml (thor2-run alone = the demo)
  - ablation: thor2          # conf/ablation/<name>.yaml (thor | m2_only | thor2 | ...)

experiment: ???           # set by conf/experiment/<name>.yaml
experiment_notes: []       # lines the experiment wants printed with every run and table (e.g. "reduced recipe")
seed: 0                    # training seed (weights, dropout, shuffles); the sweep axis
data_root: ${paths.output_root}/run_data   # renders, libraries (library/<key>/seed<seed>), evaluations (eval/<key>)
cache_dir: ${paths.cache_dir}
workers: 2
progress: true
render_job: both           # both (views + our scenes) | views (the evaluation dataset is the user's, e.g. UW-IS)
contact:
  tile_width: 320
  n_views: 4
  n_scenes: 4
render:
  views:
    azimuth_step_deg: 30
    polar_step_deg: 40
  scenes:
    lights: [1]
    videos_per_condition: 1
    frames_per_video: 1
# --- the library (thor2-train's keys) ---
split:
  mode: random
  val_fraction: 0.2
  seed: 2022
train:
  lr: 0.01
  lr_decayed: 0.001
  decay_after_epoch: 50
  epochs: 100
  adam_betas: [0.9, 0.999]
  adam_eps: 1.0e-07
  weights: last
  optimizer_impl: fused
train_stage:               # the other thor2-train keys
  family: [m1, m2]
  view_set: [front, side, top]
  layers: null
  batch_size: 32
  num_workers: 0
  group: true
  checkpoint_every_n_epochs: 1
  jobs: 1                  # groups trained at once in their own processes (weights identical to jobs: 1)
# --- the RGB-D ViT baseline (stage 05b_vit, thor2-vit's keys; docs/vit.md): off unless an experiment enables it ---
vit:
  enabled: false           # true: train a ViT on the training views' crops and add the method `vit` to the evaluation
  model:
    init_seed: ${seed}     # the ViT's initial weights follow the run's seed
  view_set: all
  crops:
    size: 224
    pad: 0.1
    min_side: 16
    mask_background: false
    normals:
      fill_iterations: 10
      min_depth_m: 1.0e-06
      max_depth_m: null
  train:
    epochs: 30
    lr: 1.0e-04
    min_lr: 1.0e-06
    weight_decay: 0.05
    betas: [0.9, 0.999]
    eps: 1.0e-08
    warmup_epochs: 2.0
    label_smoothing: 0.0
  trainer:
    accelerator: auto
    devices: 1
    strategy: auto
    precision: auto        # bf16-mixed with CUDA, else 32-true
    deterministic: true
    log_every_n_steps: 50
    limit_train_batches: null
    limit_val_batches: null
    fast_dev_run: false
    enable_model_summary: false
  batch_size: 32
  eval_batch_size: 64
# --- the evaluation (thor2-eval's keys) ---
eval:
  methods: [thor, m2_only, thor2]
  fusion: final
  layer_source: view
  strict: false
  seed: 0
  bootstrap_resamples: 1000
  conditions: [[environment, occlusion], [environment], [occlusion], [light], [category], [camera]]
  mcnemar: [[thor, thor2], [vit, thor2]]   # a pair with a method not evaluated (vit when vit.enabled=false) is left out
  ece_bins: 15
  classes: library         # library (a class the library lacks is an error) | subset
rules:
  mode: auto
  table: uwis.yaml
  variant: compat
  dimensions: library      # the extents the library recorded from its meshes (classes.json)
  procedural_seed: 0
  tolerance: 0.2
expect_weights: null
bn_statistics: trained     # trained (THOR) | recalibrated (ablation=bn_recalibration: BN statistics re-estimated after training)
eval_stage:                # the other thor2-eval keys
  batch_size: 1024
  frames_per_unit: 64
  figures: true
  scenes_per_condition: 2
  scene_method: null
ablation: thor2

hydra:
  job:
    name: thor2-run        # the run's log file: <run folder>/thor2-run.log
