# thor2-recognize: every frame of a folder in the UW-IS layout with a trained library (docs/recognize.md).
#   thor2-recognize input=/data/uwis library=outputs/train_app/<run>
#   thor2-recognize input=outputs/default/scenes library=... method=thor workers=2 images=false
defaults:
  - paths: default
  - hydra: default
  - _self_

input: ???                 # a folder of frames in the UW-IS layout: <video>/images/<id>_{rgb,depth,labels}.png
library: ???               # a thor2-train run folder (its train_summary.json names the library) or the library folder
method: thor2              # thor (M1 only) | m2_only | thor2
fusion: final              # final (A17) | per_set | mean (as eval.fusion of thor2-eval)
layer_source: view         # view (THOR) | max
rules:                     # THOR's rule codes, as thor2-eval's rules block (thor2exp.eval.rules.resolve_rules)
  mode: auto               # auto | table | derive | none
  table: uwis.yaml
  variant: compat
  dimensions: library      # the extents the library recorded from its meshes (classes.json)
  procedural_seed: 0
  tolerance: 0.2
workers: 1                 # describer worker processes (2 on a 2-core robot)
colornet_dir: null         # a folder holding the colour network <key>/ (default: the library or its training cache)
dataset: {}                # extra UWISReader arguments (classes, intrinsics, depth_units_per_m, ...)
images: true               # annotated PNGs (green = correct, red = wrong, yellow = no ground truth, grey = not recognised)
max_frames: null           # only the first N frames (sorted ids)
progress: true

hydra:
  job:
    name: thor2-recognize  # the run's log file: <run folder>/thor2-recognize.log
