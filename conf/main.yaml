# thor2-main: the end-to-end job on the embedded default (procedural objects rendered by the project itself).
#   thor2-main                                   # the default: a coarse view sphere, 18 scene frames
#   thor2-main workers=1 render.views.azimuth_step_deg=5 render.views.polar_step_deg=5   # THOR's full sphere
#   thor2-main colornet=grid16 data_root=/data/thor2 cache_dir=/data/thor2/cache
# Stages write into numbered sub-folders of the run folder; data and the descriptor cache live under data_root and
# cache_dir and are reused by later runs (every stage resumes).
defaults:
  - paths: default
  - hydra: default
  - colornet: default
  - descriptor: default
  - render/objects@render.objects: procedural
  - render@render.views: views
  - render@render.scenes: scenes
  - dataset@datasets.views: synthetic    # stage 03 reads the rendered view library ...
  - dataset@datasets.scenes: scenes      # ... and stage 04 the rendered scenes
  - _self_

data_root: ${paths.output_root}/default
cache_dir: ${paths.cache_dir}
workers: 2                  # processes of every stage (>= 1, or -1 = all cores)
progress: true
datasets:                   # thor2-render writes them here, thor2-prepare reads them
  views:
    root: ${data_root}/views
  scenes:
    root: ${data_root}/scenes
contact:
  tile_width: 320
  n_views: 4
  n_scenes: 4
render:
  views:                    # 12 azimuths x 5 polar angles = 60 views per object (THOR: 5° steps, 2376 views)
    azimuth_step_deg: 30
    polar_step_deg: 40
  scenes:                   # 2 environments x 3 occlusion levels x 3 categories, light 1, one frame each
    lights: [1]
    videos_per_condition: 1
    frames_per_video: 1

hydra:
  job:
    name: thor2-main       # the run's log file: <run folder>/thor2-main.log
