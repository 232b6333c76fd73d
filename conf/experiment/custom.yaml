# @package _global_
# YOUR objects, from a folder of textured meshes to THOR2's Table II in one command (docs/your-objects.md):
#   thor2-run experiment=custom render.objects.manifest=my_meshes/manifest.yaml        # + test scenes of them
#   thor2-run experiment=custom render.objects.manifest=... dataset=uwis dataset.root=/data/recordings
#   thor2-run experiment=custom render.objects.manifest=... dataset=ocid_ycb10 dataset.root=/data/OCID-dataset \
#       dataset.class_map=/data/ocid_classes.yaml
#   thor2-run -m experiment=custom render.objects.manifest=... seed=2019,2020,2021,2022,2023   # thor2-aggregate <sweep>
# * Training views: THOR's view sphere (radius 1.5 m, 800 x 600, hfov 40°, unlit) on a 15° x 15° grid by default:
#   24 azimuths x 11 polars (10°..160°) = 264 views per object. THOR's full sphere is 5° x 5° = 2376 views per object
#   (render.views.azimuth_step_deg=5 render.views.polar_step_deg=5): 9x the renders, descriptors and training time.
#   On 2 loaded CPU cores 20 epochs of a 60-view grid of 3 objects trained in ~3 min (docs/your-objects.md), so THOR's
#   100 epochs on this grid take about an hour per seed for 3 objects and grow with the objects; trainer=gpu helps.
# * Training: THOR's recipe (conf/run.yaml): batch 32, 100 epochs, Adam lr 1e-2 -> 1e-3 after epoch 50, 80/20 split.
# * Evaluation dataset: by default cluttered scenes of the same meshes in the UW-IS layout (render_job=auto renders
#   them because dataset.root is this run's scenes folder; every object needs a UW-IS `category:` in the manifest:
#   kitchen, food or tools); with dataset=uwis / ocid_ycb10 and your recordings only the training views are rendered.
# * Classes: the dataset's class list is the library's (the manifest's names); a dataset object of another class is
#   an error naming both lists, unless eval.classes=subset (then the metrics and the printout say what was scored).
# * Rule codes: THOR's table when it covers every class, else derived from the meshes' extents that the renderer
#   recorded (rules.dimensions=library); the printed "rule codes:" line and metrics.json say which.
experiment: custom
defaults:
  - override /render/objects@render.objects: user_meshes
  - override /dataset: scenes
render_job: auto
dataset:
  root: ${data_root}/scenes
render:
  views:
    azimuth_step_deg: 15
    polar_step_deg: 15
  scenes:                  # the UW-IS layout in full (render/scenes.yaml): 2 environments x 2 lights x 3 occlusion
    lights: [1, 2]         # levels x your categories, 2 videos per condition, 4 frames each, 1280 x 720
    videos_per_condition: 2
    frames_per_video: 4
    categories: auto       # the categories of your objects
eval:
  conditions: [[environment, occlusion], [environment], [occlusion], [camera]]   # camera: OCID's lower / upper
