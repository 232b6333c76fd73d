# thor2-render: the synthetic view library (job=views), cluttered UW-IS-layout test scenes (job=scenes), or both.
#   thor2-render job=views render.views.azimuth_step_deg=30 render.views.polar_step_deg=40   # a quick library
#   thor2-render job=scenes render@render.scenes=scenes_small                                 # a quick scene set
#   thor2-render job=both workers=2 scenes_root=/data/scenes
#   thor2-render render/objects=user_meshes render.objects.manifest=/path/to/manifest.yaml
# Writes run_info.json, render_summary.json and contact_sheet.png into the run folder. Both jobs resume: a rerun
# skips finished views / frames.
defaults:
  - paths: default
  - hydra: default
  - render/objects: procedural       # -> render.objects (ObjectSetParams); classes = object order
  - render@render.views: views       # -> render.views (ViewSphereParams)
  - render@render.scenes: scenes     # -> render.scenes (SceneParams); scenes_small for a quick set
  - _self_

job: both                            # views | scenes | both
views_root: ${paths.data_dir}/views
scenes_root: ${paths.data_dir}/scenes
workers: 1                           # processes (views: view chunks; scenes: frames); >= 1 or -1 = all cores
progress: true
overwrite: false                     # scenes: regenerate a scenes_root made with other parameters
contact:
  tile_width: 320
  n_views: 4
  n_scenes: 4

hydra:
  job:
    name: thor2-render     # the run's log file: <run folder>/thor2-render.log
