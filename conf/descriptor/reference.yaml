# The THOR reference preset: every switch under which this project's test path reproduces the authors' THOR test
# code (testUWISOccludedMLP_Step1.py) — TOPS to ~1e-16 and the view facts (layer, model sets, return code,
# face areas) exactly on ../shared/parity (tests/test_parity.py). Use it for numbers comparable with THOR's:
#   thor2-prepare descriptor=reference ...
# A diff over default.yaml; docs/DEVIATIONS.md explains each switch.
defaults:
  - default
  - _self_

cloud:
  boundary_compat: true     # THOR's border quirks (top / left borders not cuts, wrap-around neighbours)
  min_interior_points: 0    # THOR goes on with contour pixels alone
  voxel_order: open3d       # the down-sampled points in Open3D's own output order (THOR's)
view:
  obb: open3d               # Open3D's OrientedBoundingBox.create_from_points (solver-defined axis signs)
  order: code               # VN in metres, then x2.5 (THOR's test code)
facts:
  flow_compat: true         # THOR's flow (unsorted eig, array-order lines)
  layer_rule: code          # the reduced model only when flipped
  point_order: cloud        # the flow walks the points in the cloud's (THOR's) order
