# thor2-eval: THOR / M2 only / THOR2 on a frame dataset with a trained library (docs/eval.md).
#   thor2-eval library=outputs/train_app/<run> dataset=uwis dataset.root=/data/uwis
#   thor2-eval library=... dataset=scenes dataset.root=outputs/default/scenes ablation=fusion_per_set
#   thor2-eval -m library=... dataset.root=... ablation=thor,m2_only,thor2      # one run folder per ablation
#   thor2-eval library=... dataset.root=... vit=outputs/vit/vit_synthetic/seed0  # + the RGB-D ViT baseline row
defaults:
  - paths: default
  - dataset: uwis
  - descriptor: default
  - colornet: default
  - hydra: default
  - _self_
  - ablation: thor2          # conf/ablation/*.yaml: Hydra diffs over this config (thor2 = the defaults)

library: ???               # a thor2-train run folder (its train_summary.json names the library) or the library folder
cache_dir: ${paths.cache_dir}      # the descriptor cache (shared with thor2-prepare / thor2-train)
eval:                      # thor2exp.eval.EvalParams
  methods: [thor, m2_only, thor2]   # thor = M1 only; m2_only; thor2 = M1 + M2 fused
  fusion: final            # final (A17: the more confident of the M1 / M2 decisions, tie M1) | per_set | mean |
                           # product | calibrated | percentile (docs/eval.md "Fusion rules")
  layer_source: view       # view (L from the view facts, THOR) | max (always the largest L)
  strict: false            # true: a missing (family, view set, L) model is an error, not a counted no_model
  seed: 0                  # bootstrap seed
  bootstrap_resamples: 1000
  conditions: [[environment, occlusion], [environment], [occlusion], [light], [category], [camera]]
  mcnemar: [[thor, thor2], [vit, thor2]]  # exact McNemar tests between these method pairs (a pair with a method
                           # that is not evaluated, e.g. vit without vit=, is left out)
  ece_bins: 15
  classes: library         # library: a dataset object of a class the library lacks is an error naming both
                           # lists | subset: score the library's classes only (metrics + printout say which)
rules:                     # THOR's rule codes (spec §6.6), thor2exp.eval.rules.resolve_rules
  mode: auto               # auto (the table if it covers every class, else derived) | table | derive | none
  table: uwis.yaml         # conf/rules/<name> or a path
  variant: compat          # compat (as published, scissors [14]) | corrected (scissors [4])
  dimensions: library      # derive from: library (the extents the library recorded from its meshes, classes.json),
                           # procedural (thor2exp.render.procedural) or a YAML class -> [x, y, z] (metres)
  procedural_seed: 0
  tolerance: 0.2           # the 20 % threshold
expect_weights: null       # null | last | best: require the library's models to have these weights
bn_statistics: trained     # trained (THOR) | recalibrated: BatchNorm statistics re-estimated after training (ablation=bn_recalibration)
prepare: true              # compute missing evaluation descriptors (false: only load; missing = error)
prepare_workers: 1
batch_size: 1024
frames_per_unit: 64
figures: true              # confusion matrices, reliability diagram, Fig. 4-style scenes
scenes_per_condition: 2    # frames per occlusion level drawn with green / red boxes (0 = none)
scene_method: null         # null = thor2 when evaluated, else the last of thor / m2_only (the ViT only when alone)
progress: false
vit: null                  # a thor2-vit model folder (model.json) or run folder: adds the method `vit` (the RGB-D ViT
                           # on the crops of the same objects; all methods are then scored on their common objects)
vit_batch_size: 32         # crops per ViT forward pass
views_root: null           # the synthetic view library the library was trained on: its validation rows fit the
                           # calibrated / percentile fusion rules (null: the dataset.root of library='s thor2-train run)
ablation: thor2            # set by the ablation config (recorded in run_info.json)

hydra:
  job:
    name: thor2-eval       # the run's log file: <run folder>/thor2-eval.log
