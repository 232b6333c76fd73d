# A quick smoke-test dataset: 320 x 180 images (UW-IS intrinsics scaled by 0.25), one video per condition of a few
# conditions, 2 frames each. Use: thor2-render job=scenes render@render.scenes=scenes_small
defaults:
  - scenes
  - _self_

environments: [warehouse, lounge]
lights: [1]
levels: [1, 2, 3]
categories: [kitchen]
videos_per_condition: 1
frames_per_video: 2
camera:
  image_scale: 0.25
sensor:
  focal_px: 160.0            # the stereo focal length scales with the image
  hole_size_px: 2.0
  edge_width_px: 1
warehouse:
  table: {resolution: 128}
  wall: {resolution: 128}
  floor: {resolution: 128}
lounge:
  table: {resolution: 128}
  wall: {resolution: 128}
  floor: {resolution: 128}
