"""RGB-D -> coloured object clouds, filters, view normalisation, view facts (THOR spec §2-§3, §6.2-§6.4).

Test path, one object::

    cloud   = object_cloud(rgb, depth_m, labels, k, intrinsics, CloudParams())   # §6.2 -> ObjectCloud
    aligned = align_object(cloud, ViewParams())                                  # §6.3 -> AlignedObject
    # descriptors: thor2exp.descriptors.compute_descriptors(aligned.points, aligned.colors, ...)
    facts   = view_facts(aligned.flat, n_layers, aligned.need_to_flip, FactsParams())   # §6.4 -> ViewFacts

Training path, one synthetic view::

    pts, cols = synthetic_points(rgb, depth_m, intrinsics, SyntheticParams())     # §2.3 metric, ×2.5, voxel
    views     = align_synthetic(pts, cols, ViewParams(), SyntheticParams())      # 4 flip augmentations

The one-call API over all of this is :mod:`thor2exp.describe`. Degenerate objects raise
:class:`~thor2exp.errors.ObjectSkip` subclasses; see ``docs/descriptors.md`` and
``docs/DEVIATIONS.md``.
"""

from .cloud import (
    CloudParams,
    ObjectCloud,
    boundary_pixels,
    filter_object_points,
    instance_boxes,
    largest_contour,
    object_cloud,
    occlusion_boundary_mask,
    round_colors,
)
from .facts import (
    REFERENCE_NORMALS,
    FactsParams,
    ViewFacts,
    choose_model,
    cmp2,
    cmp3,
    estimate_normals,
    knn_indices,
    face_flow,
    face_labels,
    select_layer,
    view_facts,
)
from .filters import radius_counts_exact, radius_outlier_mask, voxel_down_sample, voxel_indices
from .normalize import (
    AlignedObject,
    ViewParams,
    align_object,
    digitize_uniform,
    footprint_angle,
    need_to_flip,
    normalize_view,
    obb_axes,
)
from .synthetic import SyntheticParams, align_synthetic, synthetic_points
from .transforms import (
    CAM1,
    CAM2,
    append_markers,
    orient_cam_bottom,
    rot_x,
    rot_y,
    rot_z,
    rotate_about_centroid,
    translate_to_origin,
)
from .window import FrameWindow, object_window, window_cloud
from .checks import FrameInputError

__all__ = [
    "AlignedObject", "CAM1", "CAM2", "CloudParams", "FactsParams", "FrameInputError", "FrameWindow", "ObjectCloud",
    "REFERENCE_NORMALS", "SyntheticParams", "ViewFacts", "ViewParams",
    "align_object", "align_synthetic", "append_markers", "boundary_pixels", "choose_model", "cmp2", "cmp3",
    "digitize_uniform", "estimate_normals", "knn_indices", "face_flow", "face_labels", "filter_object_points", "footprint_angle",
    "instance_boxes",
    "largest_contour", "need_to_flip", "normalize_view", "obb_axes", "object_cloud", "object_window",
    "occlusion_boundary_mask",
    "orient_cam_bottom", "radius_counts_exact", "radius_outlier_mask", "rot_x", "rot_y", "rot_z",
    "rotate_about_centroid", "round_colors", "select_layer", "synthetic_points", "translate_to_origin",
    "view_facts", "voxel_down_sample", "voxel_indices", "window_cloud",
]
