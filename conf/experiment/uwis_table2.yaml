# @package _global_
# THOR2 Table II: THOR-style renders of YOUR YCB meshes (the user-mesh manifest, docs/render.md) as the training
# library, evaluated on UW-IS Occluded (environment x occlusion, and All) with THOR's rule-code table.
#   thor2-run -m experiment=uwis_table2 render.objects.manifest=/data/ycb/manifest.yaml dataset.root=/data/uwis \
#       seed=2019,2020,2021,2022,2023
experiment: uwis_table2
defaults:
  - override /render/objects@render.objects: user_meshes
  - override /dataset: uwis
render_job: views
render:
  views:                   # THOR's full sphere: 72 x 33 views at 800 x 600 (spec §1.2)
    azimuth_step_deg: 5
    polar_step_deg: 5
dataset:
  root: ???
rules:
  mode: auto               # THOR's table (it covers the 17 UW-IS classes)
eval:
  conditions: [[environment, occlusion], [environment], [occlusion]]
