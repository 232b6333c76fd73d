# THOR's view sphere (thor-reference-spec.md §1.2-1.3) -> thor2exp.render.ViewSphereParams (keys = its fields).
# 72 azimuths x 33 polar angles = 2376 views per object at 800 x 600. For a quick library use a coarser
# step, e.g. azimuth_step_deg: 30, polar_step_deg: 40 (12 x 5 = 60 views).
radius_m: 1.5
azimuth_start_deg: 0
azimuth_stop_deg: 355
azimuth_step_deg: 5
polar_start_deg: 10        # b in {0, 5, 175, 180} are dropped downstream in THOR (spec §1.2)
polar_stop_deg: 170
polar_step_deg: 5
width: 800
height: 600
hfov_deg: 40.0             # horizontal; fx = fy = 400 / tan(20°) ≈ 1099, principal point (400, 300)
depth_scale: 10000         # uint16 depth PNG units per metre (0.1 mm)
background_rgb: [0, 0, 0]
center_objects: false      # THOR renders meshes as loaded, at the origin
lighting:
  mode: unlit              # THOR: no lights, raw texture colour; "lambert" = directional light below
  direction: [0.3, 0.5, 1.0]   # direction the light travels, in `frame` (camera: a head-light from top-left)
  intensity: 0.8
  colour: [1.0, 1.0, 1.0]
  ambient: 0.3
  frame: camera
  colour_temperature_k: null   # e.g. 3200 for warm light; overrides colour
