# thor2exp.describe.DescribeParams: frame -> object clouds -> view normalisation -> TOPS / TOPS2 + view facts.
# Key names equal the dataclass fields (build_params(DescribeParams, cfg.descriptor, "descriptor")); a misspelt
# key fails. Values = the THOR reference (thor-reference-spec.md); section numbers refer to that spec.
# descriptor=reference (reference.yaml) switches on every reproduction of THOR's test code (README, DEVIATIONS).
cloud:                      # §6.2 object cloud at test time (metres)
  depth_min_m: 0.26         # depth window, inclusive (THOR 260-2500 mm)
  depth_max_m: 2.5
  voxel_size_m: 0.003       # voxel down-sampling of the non-boundary points
  outlier_nb_points: 220    # keep iff > 220 points within 5 cm, self included (Open3D 0.20)
  outlier_radius_m: 0.05
  filter_outliers: true
  boundary_compat: false    # true: THOR's border quirks (top/left not cuts, wrap-around neighbours)
  min_points: 4             # fewer cloud points -> TooFewPoints
  min_interior_points: 1    # fewer surviving non-boundary points -> TooFewPoints
  voxel_order: index        # index: down-sampled points sorted by voxel index | open3d: Open3D's output order (THOR)
view:                       # §3.2 view normalisation, §6.3 final transforms
  scale: 2.5                # sigma_s
  order: code               # code: VN in metres then x2.5 (THOR test code) | scale_first (THOR2 paper)
  obb: fixed                # fixed: own OBB, det +1 | open3d: Open3D's create_from_points (compat)
  raster_size: 224
  raster_below: 0.1         # raster = linspace(min - 0.1, min + 0.9, 224)
  raster_above: 0.9
  erode_size: 11
  threshold: 127
  tilt: -0.7853981633974483 # Ry(-pi/4), the paper's alpha (radians)
  flip_step: 0.01           # need-to-flip grid (scaled units)
  # occlusion_flip: true    # Rz(pi) when need-to-flip (§6.3 step 12); false = ablation no_object_unity. Left unset
                            # here so the keys of runs made before the switch existed stay the same.
synthetic:                  # §2.3 (proposal), §3.1, §4.1 training views
  backprojection: metric    # metric | authors (§2.1 compat for THOR's own depth-buffer renders)
  voxel_size: 0.01          # scaled units, after x2.5
  rz_minus_half_pi: null    # null: only for authors clouds
  translate_compat: false   # true: THOR's last-T bug (minima over rows[:-2])
  augmentations: [0, 1, 2, 3]
  authors_focal: 1099.0
  authors_center: [300.0, 400.0]   # (row, column)
facts:                      # §6.4 view facts
  knn: 30                   # normals: Open3D estimate_normals default
  knn_backend: open3d       # normals by Open3D's estimate_normals (THOR's routine) | scipy (cKDTree + numpy PCA)
  normal_stride: 1          # 1 = exact; s > 1 labels every s-th point only (approximate, faster)
  area_tolerance: 0.2       # the 20 % rule of cmp2 / cmp3
  flow_radius: 0.05         # curvature neighbourhood of the flow rule (scaled units)
  flow_compat: true         # THOR's flow exactly (unsorted eig etc.)
  layer_rule: code          # code | symmetric (A21)
  face_labels: needed       # needed: normals only when the flow rule runs (same decision) | always (THOR, diagnostics)
  point_order: canonical    # order the flow rule walks the points: canonical (sorted rows) | cloud (input; THOR's)
descriptors:                # thor2exp.descriptors.DescriptorParams (§4.2-§4.5, §8)
  slices:
    xy_decimals: 2
    z_decimals: 1
  diagrams:
    column_start: 0.0
    column_stop: 0.775
    column_width: 0.025
    max_persistence: 0.75
    construction: thor
    ph0_essential: drop
  image:
    birth_range: [-0.025, 0.775]
    pers_range: [-0.025, 0.775]
    pixel: 0.025
    variance: 0.00025
    backend: table
  tops2:
    strip_width: 0.025
    placement: absolute
    phi_norm: none
    # delta: network        # Delta of E = (C Delta)^T; identity = ablation tops2_no_delta (unset: keys unchanged)
  max_layers: 7             # every ObjectDescriptor is padded to this many layers
compute_facts: true
