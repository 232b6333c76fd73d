"""RGB-D frame + instance labels -> one coloured object cloud per instance (spec §6.2, THOR2 A15/A16).

Per instance k (spec §6.2 steps 1-8):

1. contour = the largest-area external contour of ``labels == k`` (``cv2.findContours``, CHAIN_APPROX_NONE);
2. occlusion-boundary flag on those contour pixels: the object is cut by the image border, or a 4-neighbour
   belongs to another instance and is nearer (an invalid neighbour depth counts as nearer, as THOR's raw
   uint16 comparison does). ``boundary_compat=True`` reproduces THOR's quirks (the top and left borders are
   not cuts; the r-1 / c-1 neighbours of row / column 0 wrap around to the opposite border);
3. keep the pixels of k whose depth lies in the window ``[depth_min_m, depth_max_m]`` (THOR 260-2500 mm);
4. back-project them with the frame's intrinsics, in row-major pixel order, carrying the sRGB colour per point;
5. the non-boundary ("black") points are voxel down-sampled (3 mm, colours averaged and rounded to uint8) and
   radius-outlier filtered (keep iff > 220 points within 5 cm, self included); boundary ("red") points are kept
   as they are and appended after the black ones.

The occlusion flag lives in its own boolean array (THOR stores it in the red colour channel; A16).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import Intrinsics
from ..errors import ConfigError, EmptyMask, NoValidDepth, TooFewPoints
from ._checks import FrameInputError, check_frame
from .filters import radius_outlier_mask, voxel_down_sample

__all__ = [
    "CloudParams",
    "ObjectCloud",
    "instance_boxes",
    "largest_contour",
    "occlusion_boundary_mask",
    "boundary_pixels",
    "object_cloud",
    "filter_object_points",
    "round_colors",
]

_FOUR_NEIGHBOURS = ((-1, 0), (1, 0), (0, -1), (0, 1))


@dataclass(frozen=True)
class CloudParams:
    """Object-cloud construction at test time (spec §6.2; defaults = THOR on UW-IS).

    * ``depth_min_m``, ``depth_max_m``: inclusive depth window in metres (THOR keeps 260-2500 mm).
    * ``voxel_size_m``: voxel down-sampling of the non-boundary points (THOR 0.003 m).
    * ``outlier_nb_points``, ``outlier_radius_m``: radius outlier removal of the down-sampled non-boundary points;
      keep iff more than ``nb_points`` points lie strictly within the radius, the point itself included
      (Open3D 0.20; THOR 220 and 0.05 m). ``filter_outliers=False`` skips it.
    * ``boundary_compat``: reproduce THOR's border quirks in the occlusion-boundary test (see module doc).
    * ``min_points``: fewer cloud points than this raise ``TooFewPoints`` (4: the convex hull of the
      view normalisation needs a 3-D point set).
    * ``min_interior_points``: fewer surviving non-boundary points raise ``TooFewPoints`` (1: an object made
      of its contour pixels only has no surface to describe; THOR would go on with them, see
      docs/DEVIATIONS.md).
    """

    depth_min_m: float = 0.26
    depth_max_m: float = 2.5
    voxel_size_m: float = 0.003
    outlier_nb_points: int = 220
    outlier_radius_m: float = 0.05
    filter_outliers: bool = True
    boundary_compat: bool = False
    min_points: int = 4
    min_interior_points: int = 1

    def __post_init__(self) -> None:
        for name in ("depth_min_m", "depth_max_m", "voxel_size_m", "outlier_radius_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"cloud.{name}={v!r} must be a finite number > 0 (metres).")
        if not self.depth_max_m > self.depth_min_m:
            raise ConfigError(f"cloud.depth_max_m={self.depth_max_m} must be > depth_min_m={self.depth_min_m} "
                              "(THOR: 0.26 .. 2.5).")
        for name, lo in (("outlier_nb_points", 1), ("min_points", 1), ("min_interior_points", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ConfigError(f"cloud.{name}={v!r} must be an integer >= {lo}.")
        for name in ("filter_outliers", "boundary_compat"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"cloud.{name} must be true or false, got {getattr(self, name)!r}.")


@dataclass(frozen=True, eq=False)
class ObjectCloud:
    """One object's coloured cloud in the camera frame (OpenCV axes: x right, y down, z forward).

    Attributes
    ----------
    points:
        (N, 3) float64, metres, camera frame. Test path: the filtered non-boundary points first (sorted by voxel
        index), then the boundary points (row-major pixel order).
    colors:
        (N, 3) uint8 sRGB (voxel averages rounded half-to-even for down-sampled points, raw pixels otherwise).
    boundary:
        (N,) bool occlusion-boundary flag (THOR's "red" points).
    instance_id:
        The label value k of the instance in the frame (0 when not from a labelled frame).
    """

    points: np.ndarray
    colors: np.ndarray
    boundary: np.ndarray
    instance_id: int = 0

    def __post_init__(self) -> None:
        p = np.asarray(self.points)
        if p.ndim != 2 or p.shape[1] != 3 or not np.issubdtype(p.dtype, np.floating):
            raise FrameInputError(f"ObjectCloud.points must be (N, 3) float, got {p.shape} {p.dtype}")
        n = len(p)
        c = np.asarray(self.colors)
        if c.shape != (n, 3) or c.dtype != np.uint8:
            raise FrameInputError(f"ObjectCloud.colors must be ({n}, 3) uint8, got {c.shape} {c.dtype}")
        b = np.asarray(self.boundary)
        if b.shape != (n,) or b.dtype != np.bool_:
            raise FrameInputError(f"ObjectCloud.boundary must be ({n},) bool, got {b.shape} {b.dtype}")
        if n and not np.isfinite(p).all():
            raise FrameInputError("ObjectCloud.points contains NaN or inf; drop invalid points first")
        for name, arr in (("points", np.ascontiguousarray(p, dtype=np.float64)), ("colors", c), ("boundary", b)):
            object.__setattr__(self, name, frozen(arr))
        object.__setattr__(self, "instance_id", int(self.instance_id))

    def __len__(self) -> int:
        return len(self.points)


def frozen(a: np.ndarray) -> np.ndarray:
    """A read-only array with the values of ``a``: ``a`` itself when it is read-only and owns its data, otherwise a
    frozen copy (a caller's array is never frozen, nor aliased through a writeable base)."""
    a = np.asarray(a)
    if a.flags.writeable or not a.flags.owndata:
        a = a.copy()
        a.setflags(write=False)
    return a


def round_colors(colors: np.ndarray) -> np.ndarray:
    """Averaged colours (N, 3) float -> uint8, rounding half-to-even and clipping to 0..255 (spec A8)."""
    return np.clip(np.rint(colors), 0, 255).astype(np.uint8)


def instance_boxes(labels: np.ndarray) -> dict[int, tuple[int, int, int, int]]:
    """Bounding boxes ``{k: (row0, row1, col0, col1)}`` (half-open) of every instance id k > 0 present."""
    from scipy import ndimage

    labels = np.asarray(labels)
    if labels.size == 0 or labels.max() == 0:
        return {}
    # find_objects indexes by label value; a uint8/uint16 label image with ids up to 65535 is fine.
    slices = ndimage.find_objects(labels)
    out = {}
    for i, s in enumerate(slices):
        if s is not None:
            out[i + 1] = (s[0].start, s[0].stop, s[1].start, s[1].stop)
    return out


def largest_contour(mask: np.ndarray) -> np.ndarray:
    """(n, 2) int64 (row, col) pixels of the largest-area external contour of a boolean mask (§6.2 step 1).

    ``cv2.findContours(RETR_EXTERNAL, CHAIN_APPROX_NONE)``; the first contour of maximal ``contourArea`` wins
    (THOR uses RETR_TREE, whose largest contour is always an external one as well). Empty for an empty mask.
    """
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2), dtype=np.int64)
    areas = [cv2.contourArea(c) for c in contours]
    c = contours[int(np.argmax(areas))].reshape(-1, 2)
    return np.stack([c[:, 1], c[:, 0]], axis=1).astype(np.int64)


def _raw_depth(depth: np.ndarray) -> np.ndarray:
    # THOR compares raw uint16 millimetres, where invalid = 0: map NaN / non-positive to 0 the same way.
    d = np.asarray(depth, dtype=np.float64)
    return np.where(d > 0, d, 0.0)  # NaN > 0 is False


def boundary_pixels(labels: np.ndarray, depth_m: np.ndarray, instance_id: int, contour: np.ndarray,
                    compat: bool = False) -> np.ndarray:
    """Occlusion flags (n,) bool of the contour pixels ``contour`` (n, 2) (row, col) (spec §6.2 step 2).

    A contour pixel is flagged if the object is cut by the image border there (fixed: any border;
    ``compat``: only the bottom row and the right column), or if a 4-neighbour q has ``labels[q] > 0``,
    ``labels[q] != instance_id`` and a nearer raw depth (invalid = 0 counts as nearer). ``compat`` also lets the
    r-1 / c-1 neighbours of row / column 0 wrap to the opposite border (Python negative indexing in THOR).
    """
    h, w = labels.shape
    r, c = contour[:, 0], contour[:, 1]
    if compat:
        cut = (r == h - 1) | (c == w - 1)
    else:
        cut = (r == 0) | (r == h - 1) | (c == 0) | (c == w - 1)
    d0 = _raw_depth(depth_m[r, c])
    occ = np.zeros(len(r), dtype=bool)
    for dr, dc in _FOUR_NEIGHBOURS:
        rr, cc = r + dr, c + dc
        if compat:
            inside = ~cut  # THOR never looks at the neighbours of a bottom / right border pixel
            rr, cc = np.mod(rr, h), np.mod(cc, w)  # -1 wraps; +1 cannot leave the image where not cut
        else:
            inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
            rr, cc = np.clip(rr, 0, h - 1), np.clip(cc, 0, w - 1)
        lab = labels[rr, cc]
        nearer = _raw_depth(depth_m[rr, cc]) < d0
        occ |= inside & (lab > 0) & (lab != instance_id) & nearer
    return cut | occ


def occlusion_boundary_mask(labels: np.ndarray, depth_m: np.ndarray, instance_id: int,
                            compat: bool = False) -> np.ndarray:
    """(H, W) bool occlusion-boundary mask of instance ``instance_id`` (spec §6.2 steps 1-2).

    ``labels``: (H, W) integer instance ids (0 = background); ``depth_m``: (H, W) float metres, NaN / 0 = invalid.
    """
    labels = np.asarray(labels)
    depth_m = np.asarray(depth_m)
    if labels.shape != depth_m.shape[:2]:
        raise FrameInputError(f"labels {labels.shape} and depth_m {depth_m.shape} must have the same size")
    contour = largest_contour(labels == instance_id)
    out = np.zeros(labels.shape, dtype=bool)
    if len(contour):
        flags = boundary_pixels(labels, depth_m, instance_id, contour, compat)
        out[contour[flags, 0], contour[flags, 1]] = True
    return out


def filter_object_points(points: np.ndarray, colors: np.ndarray, boundary: np.ndarray, params: CloudParams,
                         instance_id: int = 0) -> ObjectCloud:
    """Voxel + radius filtering of the non-boundary points, boundary points appended (spec §6.2 steps 6-8).

    ``points`` (N, 3) float metres, ``colors`` (N, 3) uint8, ``boundary`` (N,) bool. Raises ``TooFewPoints``
    when fewer than ``params.min_points`` points (or ``min_interior_points`` non-boundary points) survive.
    """
    points = np.asarray(points)
    n = len(points)
    if points.ndim != 2 or points.shape[1] != 3 or not np.issubdtype(points.dtype, np.floating):
        raise FrameInputError(f"points must be (N, 3) float metres, got {points.shape} {points.dtype}")
    colors = np.asarray(colors)
    if colors.shape != (n, 3) or colors.dtype != np.uint8:
        raise FrameInputError(f"colors must be ({n}, 3) uint8, got {colors.shape} {colors.dtype}")
    boundary = np.asarray(boundary)
    if boundary.shape != (n,) or boundary.dtype != np.bool_:
        raise FrameInputError(f"boundary must be ({n},) bool, got {boundary.shape} {boundary.dtype}")
    black = ~boundary
    bp, bc = voxel_down_sample(points[black], params.voxel_size_m, colors[black])
    if params.filter_outliers and len(bp):
        keep = radius_outlier_mask(bp, params.outlier_nb_points, params.outlier_radius_m)
        bp, bc = bp[keep], bc[keep]
    n_black = len(bp)
    if n_black < params.min_interior_points:
        raise TooFewPoints(
            f"only {n_black} non-boundary points survive the voxel / radius filters "
            f"(> {params.outlier_nb_points} neighbours within {params.outlier_radius_m} m needed)",
            instance_id=instance_id, interior=n_black, boundary=int(boundary.sum()))
    rp, rc = points[boundary], colors[boundary]
    pts = np.concatenate([bp, rp]) if len(rp) else bp
    if len(pts) < params.min_points:
        raise TooFewPoints(f"{len(pts)} points after filtering, at least {params.min_points} needed",
                           instance_id=instance_id)
    cols = np.concatenate([round_colors(bc), rc]) if len(rp) else round_colors(bc)
    flags = np.concatenate([np.zeros(n_black, dtype=bool), np.ones(len(rp), dtype=bool)])
    for a in (pts, cols, flags):
        a.setflags(write=False)  # fresh arrays: frozen in place, no copy
    return ObjectCloud(pts, cols, flags, instance_id)


def object_cloud(rgb: np.ndarray, depth_m: np.ndarray, labels: np.ndarray, instance_id: int,
                 intrinsics: Intrinsics, params: CloudParams = CloudParams(), *,
                 box: tuple[int, int, int, int] | None = None, validate: bool = True) -> ObjectCloud:
    """The filtered coloured cloud of instance ``instance_id`` (spec §6.2).

    Parameters
    ----------
    rgb:
        (H, W, 3) uint8 sRGB.
    depth_m:
        (H, W) float depth in metres, aligned to ``rgb``; NaN or 0 = invalid.
    labels:
        (H, W) integer instance ids, 0 = background.
    instance_id:
        The label value k > 0 of the object.
    intrinsics:
        Pinhole intrinsics of the (colour-aligned) depth image; their size must equal (W, H).
    params:
        :class:`CloudParams`.
    box:
        Optional precomputed bounding box (row0, row1, col0, col1) of the instance (speed; see
        :func:`instance_boxes`). ``validate=False`` skips the array checks (callers that checked the frame).

    Raises
    ------
    EmptyMask, NoValidDepth, TooFewPoints
        Degenerate objects (typed :class:`~thor2exp.errors.ObjectSkip`; callers count them).
    """
    if validate:
        rgb, depth_m, labels = check_frame(rgb, depth_m, labels, intrinsics)
    k = int(instance_id)
    h, w = labels.shape
    if box is None:
        rows_any = np.flatnonzero((labels == k).any(axis=1))
        if len(rows_any) == 0:
            raise EmptyMask(f"instance {k} has no pixel in the label image", instance_id=k)
        cols_any = np.flatnonzero((labels[rows_any[0]:rows_any[-1] + 1] == k).any(axis=0))
        box = (int(rows_any[0]), int(rows_any[-1]) + 1, int(cols_any[0]), int(cols_any[-1]) + 1)
    # One pixel of margin so that the contour of the crop equals the contour in the full image.
    r0, r1 = max(box[0] - 1, 0), min(box[1] + 1, h)
    c0, c1 = max(box[2] - 1, 0), min(box[3] + 1, w)
    mask = labels[r0:r1, c0:c1] == k
    if not mask.any():
        raise EmptyMask(f"instance {k} has no pixel in the label image", instance_id=k)
    contour = largest_contour(mask)
    contour[:, 0] += r0
    contour[:, 1] += c0
    flags = boundary_pixels(labels, depth_m, k, contour, params.boundary_compat)
    d = depth_m[r0:r1, c0:c1]
    valid = mask & (d >= params.depth_min_m) & (d <= params.depth_max_m)  # NaN compares False
    rr, cc = np.nonzero(valid)  # row-major order, as THOR's pixel loop
    if len(rr) == 0:
        raise NoValidDepth(f"instance {k}: none of its {int(mask.sum())} pixels has a depth in "
                           f"[{params.depth_min_m}, {params.depth_max_m}] m", instance_id=k)
    z = d[rr, cc].astype(np.float64)
    rr_full, cc_full = rr + r0, cc + c0
    points = intrinsics.backproject(rr_full, cc_full, z)
    colors = rgb[rr_full, cc_full]
    bmask = np.zeros((r1 - r0, c1 - c0), dtype=bool)
    bmask[contour[flags, 0] - r0, contour[flags, 1] - c0] = True
    boundary = bmask[rr, cc]
    return filter_object_points(points, colors, boundary, params, k)
