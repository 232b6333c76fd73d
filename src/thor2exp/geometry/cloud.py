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
from .checks import FrameInputError, check_frame, check_outlier_params, check_points, check_voxel
from .filters import open3d_voxel_rank, radius_keep_columns, voxel_columns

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
_NEIGHBOUR_DR = np.array([d[0] for d in _FOUR_NEIGHBOURS])[:, None]  # (4, 1) row / column steps
_NEIGHBOUR_DC = np.array([d[1] for d in _FOUR_NEIGHBOURS])[:, None]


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
    * ``voxel_order``: the order of the down-sampled non-boundary points in the cloud: ``"index"`` (default;
      sorted by integer voxel index, deterministic) or ``"open3d"`` (the output order of Open3D 0.20's own
      ``voxel_down_sample`` on the same points, i.e. THOR's order; costs one Open3D call per object). The
      descriptors do not depend on it (``describe_cloud`` sorts the rows first); THOR's flow rule does, through
      ``facts.point_order=cloud``.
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
    voxel_order: str = "index"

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
        if self.voxel_order not in ("index", "open3d"):
            raise ConfigError(f"cloud.voxel_order={self.voxel_order!r} must be 'index' (sorted voxels) or 'open3d' "
                              "(THOR's order).")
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
        index, or in Open3D's output order with ``CloudParams.voxel_order="open3d"``), then the boundary points
        (row-major pixel order).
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

    @classmethod
    def from_checked(cls, points: np.ndarray, colors: np.ndarray, boundary: np.ndarray,
                     instance_id: int = 0) -> "ObjectCloud":
        """Constructor without the checks, for arrays that already pass them: fresh, read-only, owning
        (N, 3) C-contiguous finite float64 points, (N, 3) uint8 colours, (N,) bool flags (the cloud builders'
        outputs and their row permutations). Same object as ``ObjectCloud(...)`` would build, without copies."""
        cloud = object.__new__(cls)
        for name, arr in (("points", points), ("colors", colors), ("boundary", boundary)):
            object.__setattr__(cloud, name, arr)
        object.__setattr__(cloud, "instance_id", int(instance_id))
        return cloud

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


# instance_boxes scans the label image once per id value while the largest id is at most this (vectorised
# compares: ~0.1 ms per id on a 1280 x 720 frame, vs ~2-3 ms for scipy's find_objects pixel loop).
_MAX_SCAN_LABELS = 16


def instance_boxes(labels: np.ndarray) -> dict[int, tuple[int, int, int, int]]:
    """Bounding boxes ``{k: (row0, row1, col0, col1)}`` (half-open) of every instance id k > 0 present.

    The same dict as from ``scipy.ndimage.find_objects`` (ascending k, Python ints; tested). 2-D integer label
    images with ids <= 16 are scanned per id (rows / columns holding k) inside the box of all non-zero pixels.
    """
    labels = np.asarray(labels)
    if labels.size == 0:
        return {}
    top = labels.max()
    if top == 0:
        return {}
    if labels.ndim == 2 and labels.dtype.kind in "ui" and 1 <= top <= _MAX_SCAN_LABELS:
        return _scan_boxes(labels, int(top))
    from scipy import ndimage

    # find_objects indexes by label value; a uint8/uint16 label image with ids up to 65535 is fine.
    slices = ndimage.find_objects(labels)
    out = {}
    for i, s in enumerate(slices):
        if s is not None:
            out[i + 1] = (s[0].start, s[0].stop, s[1].start, s[1].stop)
    return out


def _scan_boxes(labels: np.ndarray, top: int) -> dict[int, tuple[int, int, int, int]]:
    """:func:`instance_boxes` of a 2-D integer label image whose largest id ``top`` is small (>= 1)."""
    # Box of all non-zero pixels first (negative ids included: a superset), then per id its rows, and its
    # columns within those rows. Exact integer work; the same half-open boxes as find_objects.
    rows = np.flatnonzero(labels.any(axis=1))
    r0 = int(rows[0])
    sub = labels[r0:int(rows[-1]) + 1]
    cols = np.flatnonzero(sub.any(axis=0))
    c0 = int(cols[0])
    sub = sub[:, c0:int(cols[-1]) + 1]
    out = {}
    for k in range(1, top + 1):
        m = sub == k
        rk = np.flatnonzero(m.any(axis=1))
        if len(rk) == 0:
            continue
        ck = np.flatnonzero(m[rk[0]:rk[-1] + 1].any(axis=0))
        out[k] = (r0 + int(rk[0]), r0 + int(rk[-1]) + 1, c0 + int(ck[0]), c0 + int(ck[-1]) + 1)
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
                    compat: bool = False, origin: tuple[int, int] = (0, 0),
                    frame_shape: tuple[int, int] | None = None) -> np.ndarray:
    """Occlusion flags (n,) bool of the contour pixels ``contour`` (n, 2) (row, col) (spec §6.2 step 2).

    A contour pixel is flagged if the object is cut by the image border there (fixed: any border;
    ``compat``: only the bottom row and the right column), or if a 4-neighbour q has ``labels[q] > 0``,
    ``labels[q] != instance_id`` and a nearer raw depth (invalid = 0 counts as nearer). ``compat`` also lets the
    r-1 / c-1 neighbours of row / column 0 wrap to the opposite border (Python negative indexing in THOR).

    ``labels`` / ``depth_m`` may be a window of the frame (:class:`~thor2exp.geometry.FrameWindow`): ``contour``
    is then in window coordinates, ``origin`` is the window's (row, col) in the frame and ``frame_shape`` the
    frame's (H, W), for the border tests. The window must hold every in-frame 4-neighbour of the contour (the
    instance's box plus one pixel does), and, with ``compat`` and a contour on row / column 0, the whole frame.
    """
    h, w = labels.shape
    big_h, big_w = (h, w) if frame_shape is None else frame_shape
    r, c = contour[:, 0], contour[:, 1]
    rf, cf = (r, c) if origin == (0, 0) else (r + origin[0], c + origin[1])
    if compat:
        cut = (rf == big_h - 1) | (cf == big_w - 1)
    else:
        cut = (rf == 0) | (rf == big_h - 1) | (cf == 0) | (cf == big_w - 1)
    d0 = _raw_depth(depth_m[r, c])
    # The four neighbours at once: (4, n) index arrays, one gather each for labels and depth (the same test per
    # neighbour as a loop over _FOUR_NEIGHBOURS, or-ed).
    rr = r[None, :] + _NEIGHBOUR_DR
    cc = c[None, :] + _NEIGHBOUR_DC
    if compat:
        inside = ~cut  # THOR never looks at the neighbours of a bottom / right border pixel
        rr, cc = np.mod(rr, h), np.mod(cc, w)  # -1 wraps; +1 cannot leave the image where not cut
    else:
        inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        rr, cc = np.clip(rr, 0, h - 1), np.clip(cc, 0, w - 1)
    lab = labels[rr, cc]
    nearer = _raw_depth(depth_m[rr, cc]) < d0
    occ = (inside & (lab > 0) & (lab != instance_id) & nearer).any(axis=0)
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
    bp = check_points(points[black])  # float64, finite (as voxel_down_sample checks)
    rp = points[boundary]
    return _assemble_cloud((bp[:, 0], bp[:, 1], bp[:, 2]), colors[black], (rp[:, 0], rp[:, 1], rp[:, 2]),
                           colors[boundary], params, instance_id)


def _assemble_cloud(black: tuple[np.ndarray, np.ndarray, np.ndarray], black_colors: np.ndarray,
                    red: tuple[np.ndarray, np.ndarray, np.ndarray], red_colors: np.ndarray, params: CloudParams,
                    instance_id: int, trusted: bool = False) -> ObjectCloud:
    """Steps 6-8 of :func:`filter_object_points` on coordinate columns (the work of both cloud builders).

    ``black``: (x, y, z) float64 columns of the non-boundary points in input order, ``black_colors`` their
    (N_b, 3) uint8 colours; ``red``: the boundary points' columns (any float, stored as float64) and (N_r, 3)
    uint8 colours. The cloud holds the voxel means kept by the radius filter (voxel-index order, or Open3D's with
    ``params.voxel_order="open3d"``), then ``red``.
    ``trusted``: all points are known to be finite (checked by object_cloud), the cloud checks are skipped.
    """
    for c in (black_colors, red_colors):
        if c.dtype != np.uint8:
            raise FrameInputError(f"colors must be (N, 3) uint8, got {c.shape} {c.dtype}")
    n_red = len(red_colors)
    means, counts, csums = [np.zeros(0)] * 3, np.zeros(0), [np.zeros(0)] * 3
    if len(black[0]):
        check_voxel(params.voxel_size_m)
        means, counts, csums = voxel_columns(*black, params.voxel_size_m, black_colors)
        rank = None
        if params.voxel_order == "open3d":
            rank = open3d_voxel_rank(*black, params.voxel_size_m, means)
        if params.filter_outliers:
            check_outlier_params(params.outlier_nb_points, params.outlier_radius_m)
            keep = radius_keep_columns(*means, params.outlier_nb_points, params.outlier_radius_m)
            if not keep.all():
                means, counts, csums = [a[keep] for a in means], counts[keep], [s[keep] for s in csums]
                rank = None if rank is None else rank[keep]
        if rank is not None:  # Open3D's order of the kept voxels (its radius filter keeps the input order)
            o = np.argsort(rank)
            means, counts, csums = [a[o] for a in means], counts[o], [s[o] for s in csums]
    n_black = len(counts)
    if n_black < params.min_interior_points:
        raise TooFewPoints(
            f"only {n_black} non-boundary points survive the voxel / radius filters "
            f"(> {params.outlier_nb_points} neighbours within {params.outlier_radius_m} m needed)",
            instance_id=instance_id, interior=n_black, boundary=n_red)
    n = n_black + n_red
    if n < params.min_points:
        raise TooFewPoints(f"{n} points after filtering, at least {params.min_points} needed",
                           instance_id=instance_id)
    # Filled column by column (no (N, 3) temporaries, no concatenation); the same values as stacking the voxel
    # means / rounded mean colours over the boundary rows. Mean colour = round_colors(sums / counts): rint (half to
    # even) of the float mean; its clip to 0..255 is a no-op for a mean of uint8 values and is left out.
    pts = np.empty((n, 3))
    cols = np.empty((n, 3), dtype=np.uint8)
    for d in range(3):
        pts[:n_black, d] = means[d]
        pts[n_black:, d] = red[d]
        mean = csums[d] / counts
        cols[:n_black, d] = np.rint(mean, out=mean)  # integral values in 0..255: the uint8 cast is exact
    cols[n_black:] = red_colors
    flags = np.zeros(n, dtype=bool)
    flags[n_black:] = True
    for a in (pts, cols, flags):
        a.setflags(write=False)  # fresh arrays: frozen in place, no copy
    return (ObjectCloud.from_checked if trusted else ObjectCloud)(pts, cols, flags, instance_id)


def _pixel_colors(rgb: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """``rgb[sel]``: the (n, 3) colours of the pixels of boolean mask ``sel`` (h, w) in row-major order.

    For uint8 RGB with packed pixels each pixel is gathered as one 3-byte item (a void view): the same bytes as
    NumPy's (n, 3) fancy gather, ~30x faster (that one copies element by element)."""
    if rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3 and rgb.strides[1:] == (3, 1):
        return rgb.view(np.dtype((np.void, 3)))[..., 0][sel].view(np.uint8).reshape(-1, 3)
    return rgb[sel]


def object_cloud(rgb: np.ndarray, depth_m: np.ndarray, labels: np.ndarray, instance_id: int,
                 intrinsics: Intrinsics, params: CloudParams = CloudParams(), *,
                 box: tuple[int, int, int, int] | None = None, validate: bool = True,
                 origin: tuple[int, int] = (0, 0), frame_shape: tuple[int, int] | None = None) -> ObjectCloud:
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
    origin, frame_shape:
        When the arrays are a window of the frame (:func:`~thor2exp.geometry.window_cloud` passes them):
        the window's (row, col) in the frame and the frame's (H, W); ``box`` is then in window coordinates.
        The result equals the cloud built from the whole frame (same pixel coordinates, same border tests).

    Raises
    ------
    EmptyMask, NoValidDepth, TooFewPoints
        Degenerate objects (typed :class:`~thor2exp.errors.ObjectSkip`; callers count them).
    """
    if validate and frame_shape is None:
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
    flags = boundary_pixels(labels, depth_m, k, contour, params.boundary_compat, origin, frame_shape)
    d = depth_m[r0:r1, c0:c1]
    valid = mask & (d >= params.depth_min_m) & (d <= params.depth_max_m)  # NaN compares False
    if not valid.any():
        raise NoValidDepth(f"instance {k}: none of its {int(mask.sum())} pixels has a depth in "
                           f"[{params.depth_min_m}, {params.depth_max_m}] m", instance_id=k)
    # Boundary ("red") and interior ("black") pixels. Boolean-mask gathers return row-major order, as THOR's
    # pixel loop: the same points as splitting the row-major point list by its boundary flags.
    red = np.zeros(valid.shape, dtype=bool)
    red[contour[flags, 0] - r0, contour[flags, 1] - c0] = True
    red &= valid
    black = valid & ~red
    # Back-projection (Intrinsics.backproject, frame pixel coordinates) per column: x = ((c - cx) * z) / fx,
    # y = ((r - cy) * z) / fy with (c - cx), (r - cy) taken from per-column / per-row tables (same float values).
    xc = np.arange(c0 + origin[1], c1 + origin[1]).astype(np.float64) - intrinsics.cx
    yr = np.arange(r0 + origin[0], r1 + origin[0]).astype(np.float64) - intrinsics.cy
    rgb_crop = rgb[r0:r1, c0:c1]

    def columns(sel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        z = np.asarray(d[sel], dtype=np.float64)
        x = np.broadcast_to(xc, sel.shape)[sel]
        x *= z
        x /= intrinsics.fx
        y = np.broadcast_to(yr[:, None], sel.shape)[sel]
        y *= z
        y /= intrinsics.fy
        return x, y, z

    black_xyz, red_xyz = columns(black), columns(red)
    # Valid depths give finite points unless the intrinsics are absurd; then fail as filter_object_points does
    # (non-finite non-boundary points: ValueError; boundary points: the ObjectCloud check).
    if not all(np.isfinite(a).all() for a in black_xyz):
        raise ValueError("points contains NaN or inf; remove invalid points first")
    return _assemble_cloud(black_xyz, _pixel_colors(rgb_crop, black), red_xyz, _pixel_colors(rgb_crop, red), params,
                           k, trusted=all(np.isfinite(a).all() for a in red_xyz))
