# Cluttered tabletop test scenes in the UW-IS Occluded layout -> thor2exp.render.scenes.SceneParams (keys = fields).
# docs/scenes.md explains every block; the values below are the code defaults (a test keeps them in sync).
# The two lighting conditions of each environment (UW-IS light 1 / light 2) live in scenes_lights.yaml.
defaults:
  - scenes_lights
  - _self_

seed: 0
# Which UW-IS videos (spec §7 ids) to generate: every environment x light x level x category combination,
# the first `videos_per_condition` (1 or 2) ids of each cell, `frames_per_video` frames each (72 x 4 = 288 frames).
environments: [warehouse, lounge]
lights: [1, 2]
levels: [1, 2, 3]            # 1 / 2 / 3 = none / low / high occlusion (also accepts the names)
categories: [kitchen, food, tools]
videos_per_condition: 2
frames_per_video: 4
rgb_noise_std: 1.5           # colour sensor noise, 8-bit units

# Occlusion levels from each object's visible fraction (scene pixels / pixels rendered alone):
# level 1 (none): every object >= none_min; level 2 (low): min in [low_min, none_min); level 3 (high): min in
# [floor, low_min). No written frame has an object below `floor`.
occlusion:
  none_min: 0.95
  low_min: 0.6
  floor: 0.15

camera:                      # a RealSense on a robot looking down at the table
  distance_m: [0.8, 1.4]     # camera centre -> look-at point on the table
  elevation_deg: [35.0, 65.0]  # optical axis below the horizontal
  azimuth_deg: [-35.0, 35.0]   # around the table; 0 = facing the back wall
  roll_deg: [-3.0, 3.0]
  target_jitter_m: 0.05
  image_scale: 1.0           # 1280 x 720 with the UW-IS intrinsics; 0.25 -> 320 x 180 (scaled intrinsics)

placement:
  n_objects: [3, 8]          # objects per video (every frame of a video shows the same objects)
  duplicates: true           # repeat objects when the category is smaller than n (names suffixed _2, _3, ...)
  region_m: [0.32, 0.22]     # half extents (lateral, along the view) of the placement area on the table
  min_gap_m: 0.005
  upright_prob: 0.7          # natural (modelled) resting pose vs. the other statically stable ones
  contact_tol_m: 0.003
  frame_margin_px: 12        # objects lie fully inside the image (full-resolution pixels)
  min_object_px: 600         # least pixel area of an object rendered alone (full resolution)
  search_scale: 0.5          # resolution of the occlusion search; recorded fractions are full resolution
  max_attempts: 40
  max_moves: 6

sensor:                      # RealSense-like depth model (thor2exp.render.sensor.SensorParams)
  enabled: true
  min_range_m: 0.2
  max_range_m: 6.0
  focal_px: 640.0            # stereo pair focal length and baseline (D435-like)
  baseline_m: 0.05
  quantization: disparity    # disparity | uniform | none
  disparity_step_px: 0.03125
  uniform_step_m: 0.001
  noise_subpixel_px: 0.08    # sigma(z) = noise_floor_m + z^2 * noise_subpixel_px / (focal_px * baseline_m)
  noise_floor_m: 0.0
  edge_jump_m: 0.02          # a discontinuity: jump > edge_jump_m + edge_jump_rel * z
  edge_jump_rel: 0.02
  edge_width_px: 2
  edge_dropout_prob: 0.5
  edge_side: both            # both | far (the background side only, like a stereo shadow)
  hole_fraction: 0.01
  hole_size_px: 6.0
  dropout_rate: 0.003

# Environments: textures (kind noise | wood | blocks | stripes) and geometry; lights in scenes_lights.yaml.
warehouse:
  table: {kind: noise, colour: [150, 152, 150], colour2: [118, 120, 120], tile_m: 1.0, feature_m: 0.03, contrast: 0.12, resolution: 512, seed: 11}
  wall: {kind: blocks, colour: [172, 170, 162], colour2: [118, 116, 110], tile_m: 1.6, feature_m: 0.2, contrast: 0.1, resolution: 512, seed: 12}
  floor: {kind: noise, colour: [112, 110, 104], colour2: [84, 82, 78], tile_m: 2.0, feature_m: 0.12, contrast: 0.2, resolution: 512, seed: 13}
  table_size_m: [1.8, 1.2]
  wall_y_m: 1.4
  floor_z_m: -0.75
lounge:
  table: {kind: wood, colour: [156, 104, 62], colour2: [112, 70, 40], tile_m: 1.2, feature_m: 0.012, contrast: 0.15, resolution: 512, seed: 21}
  wall: {kind: noise, colour: [214, 200, 172], colour2: [196, 180, 150], tile_m: 1.5, feature_m: 0.08, contrast: 0.08, resolution: 512, seed: 22}
  floor: {kind: noise, colour: [96, 72, 84], colour2: [70, 52, 62], tile_m: 1.0, feature_m: 0.006, contrast: 0.3, resolution: 512, seed: 23}
  table_size_m: [1.8, 1.2]
  wall_y_m: 1.4
  floor_z_m: -0.75
