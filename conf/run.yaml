# thor2-run: the composed THOR2 pipeline (docs/experiments.md). Experiments are `# @package _global_` diffs:
#   thor2-run experiment=demo                                   # the demo (reduced recipe, procedural objects)
#   thor2-run -m experiment=smoke seed=1,2                      # a seed sweep; thor2-aggregate <sweep dir>
#   thor2-run -m experiment=demo seed=2019,2020,2021,2022,2023 ablation=thor2,fusion_per_set
# Stages: colour network -> training views (render) -> descriptor caches -> M1/M2 library -> evaluation -> report;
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
  - _self_
  - experiment: demo         # conf/experiment/<name>.yaml (thor2-run alone = the demo)
  - ablation: thor2          # conf/ablation/<name>.yaml (thor | m2_only | thor2 | ...)

experiment: ???           # set by conf/experiment/<name>.yaml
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
# --- the evaluation (thor2-eval's keys) ---
eval:
  methods: [thor, m2_only, thor2]
  fusion: final
  layer_source: view
  strict: false
  seed: 0
  bootstrap_resamples: 1000
  conditions: [[environment, occlusion], [environment], [occlusion], [light], [category], [camera]]
  mcnemar: [[thor, thor2]]
  ece_bins: 15
rules:
  mode: auto
  table: uwis.yaml
  variant: compat
  dimensions: procedural
  procedural_seed: 0
  tolerance: 0.2
expect_weights: null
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
