# @package _global_
# THOR2 Table I: OCID YCB10, lower and upper camera. Training library as uwis_table2 (your YCB meshes).
#   thor2-run -m experiment=ocid_table1 render.objects.manifest=/data/ycb/manifest.yaml dataset.root=/data/ocid \
#       dataset.class_map=/data/ocid/class_map.yaml seed=2019,2020,2021,2022,2023
experiment: ocid_table1
defaults:
  - override /render/objects@render.objects: user_meshes
  - override /dataset: ocid_ycb10
render_job: views
render:
  views:
    azimuth_step_deg: 5
    polar_step_deg: 5
dataset:
  root: ???
eval:
  conditions: [[camera]]
