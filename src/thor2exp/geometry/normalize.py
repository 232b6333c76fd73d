"""View normalisation (spec §3.2), the occlusion flip (§6.3 steps 11-12) and the final transforms (§6.3 13-14).

The VN core ``rotateToFlatForLayering`` on working rows (N object rows + cam1 + cam2, see
:mod:`thor2exp.geometry.transforms`):

(a) OBB: principal axes of the convex-hull vertices (covariance, descending eigenvalues) -> ``rotate(R^T)``;
(b) XY footprint: 224 x 224 raster over ``[min - 0.1, min + 0.9]``, 11 x 11 erosion, inverse threshold 127,
    largest contour, ``minAreaRect`` and THOR's angle rule -> ``rotate(Rz(theta))``;
(c) YZ footprint: the same on (y, z) -> ``rotate(Rx(theta))``;
(d) if cam2.z > 0 in the current absolute frame -> ``rotate(Rx(pi))``.

All rotations turn about the centroid of all rows, markers included (§0.2). Units: whatever the rows are in
(metres at test time in THOR's order, scaled units in training or with ``order="scale_first"``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import ConfigError, DegenerateGeometry, RasterOverflow, TooFewPoints
from ._fast import col_min
from .cloud import ObjectCloud, frozen
from .transforms import append_markers, rot_x, rot_y, rot_z

__all__ = [
    "ViewParams",
    "AlignedObject",
    "obb_axes",
    "footprint_angle",
    "digitize_uniform",
    "normalize_view",
    "need_to_flip",
    "align_object",
]

OBB_MODES = ("fixed", "open3d")
ORDERS = ("code", "scale_first")


@dataclass(frozen=True)
class ViewParams:
    """View normalisation and the final transforms (spec §3.2, §3.3, §6.3; defaults = THOR).

    * ``scale``: σ_s (THOR 2.5), applied about the origin, markers included at test time.
    * ``order``: ``"code"`` = VN on the metric cloud, then ×σ_s (THOR's test code); ``"scale_first"`` = ×σ_s
      before VN (the THOR2 paper; the raster then has the same resolution as in training).
    * ``obb``: ``"fixed"`` = own OBB (Qhull hull vertices, covariance, ``eigh``; each of the first two axes signed
      so its largest component is positive, third = first × second, det = +1); ``"open3d"`` = Open3D 0.20's
      ``OrientedBoundingBox.create_from_points`` itself (compat; solver-defined signs).
    * ``raster_size``, ``raster_below``, ``raster_above``: the footprint raster ``linspace(min - below,
      min + above, size)`` (THOR 224, 0.1, 0.9). A coordinate >= min + above on the column axis raises
      ``RasterOverflow`` (THOR's IndexError); the row axis saturates, as in THOR.
    * ``erode_size``, ``threshold``: the square erosion kernel (11) and the inverse binary threshold (127).
    * ``tilt``: the final rotation angle about y in radians (THOR: Ry(−π/4), the paper's α).
    * ``flip_step``: the need-to-flip grid step in scaled units (0.01, §6.3 step 11).
    """

    scale: float = 2.5
    order: str = "code"
    obb: str = "fixed"
    raster_size: int = 224
    raster_below: float = 0.1
    raster_above: float = 0.9
    erode_size: int = 11
    threshold: int = 127
    tilt: float = -math.pi / 4
    flip_step: float = 0.01

    def __post_init__(self) -> None:
        for name in ("scale", "raster_below", "raster_above", "flip_step"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"view.{name}={v!r} must be a finite number > 0.")
        if not (isinstance(self.tilt, (int, float)) and math.isfinite(self.tilt)):
            raise ConfigError(f"view.tilt={self.tilt!r} must be a finite angle in radians (THOR: -pi/4).")
        if self.order not in ORDERS:
            raise ConfigError(f"view.order={self.order!r} must be one of {list(ORDERS)}.")
        if self.obb not in OBB_MODES:
            raise ConfigError(f"view.obb={self.obb!r} must be one of {list(OBB_MODES)}.")
        for name, lo in (("raster_size", 8), ("erode_size", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ConfigError(f"view.{name}={v!r} must be an integer >= {lo}.")
        if isinstance(self.threshold, bool) or not isinstance(self.threshold, int) or not 0 <= self.threshold < 255:
            raise ConfigError(f"view.threshold={self.threshold!r} must be an integer in [0, 254] (THOR: 127).")


@dataclass(frozen=True, eq=False)
class AlignedObject:
    """An object after the test-time (or training-time) alignment, ready for the descriptors.

    Attributes
    ----------
    points:
        (N, 3) float64 final object points in scaled units (after Ry(tilt) and T: min = 0 per axis).
    colors:
        (N, 3) uint8 sRGB, row-aligned with ``points``.
    boundary:
        (N,) bool occlusion flags (all False for synthetic views).
    need_to_flip:
        Whether the Rz(π) occlusion flip was applied (§6.3 step 11).
    flip_counts:
        (boundary points at the low-x end, at the high-x end) that decided ``need_to_flip``.
    flat:
        (N + 2, 3) float64 rows (object rows + cam1 + cam2) before the tilt, translated to the origin (THOR's
        ``flatT``, §6.4 step 15); ``None`` on the training path.
    augmentation:
        Training flip augmentation 0..3 (§4.1 step 3); ``None`` at test time.
    """

    points: np.ndarray
    colors: np.ndarray
    boundary: np.ndarray
    need_to_flip: bool = False
    flip_counts: tuple[int, int] = (0, 0)
    flat: np.ndarray | None = None
    augmentation: int | None = None

    def __post_init__(self) -> None:
        for name in ("points", "colors", "boundary", "flat"):
            a = getattr(self, name)
            if a is not None:
                object.__setattr__(self, name, frozen(a))


def obb_axes(points: np.ndarray, mode: str = "fixed") -> np.ndarray:
    """(3, 3) rotation whose columns are the principal axes of the convex-hull vertices, descending (§3.2a).

    ``points``: (N, 3) float64 object rows. ``mode="fixed"``: own implementation (det = +1, deterministic
    signs); ``"open3d"``: Open3D's ``OrientedBoundingBox.create_from_points(points).R`` (compat).

    A planar cloud (a box face seen head-on in metric synthetic data) has no 3-D hull; in fixed mode its hull is
    the 2-D convex polygon in its own plane (the plane of the two leading principal axes), whose vertices then
    enter the covariance as usual. Raises ``TooFewPoints`` (< 4 points) or ``DegenerateGeometry`` (collinear
    points; in ``"open3d"`` mode also coplanar ones, as Open3D itself fails there).
    """
    if len(points) < 4:
        raise TooFewPoints(f"the convex hull needs >= 4 points, got {len(points)}")
    if mode == "open3d":
        import open3d as o3d

        try:
            obb = o3d.geometry.OrientedBoundingBox.create_from_points(o3d.utility.Vector3dVector(points))
        except RuntimeError as e:  # Qhull failure inside Open3D
            raise DegenerateGeometry(f"Open3D OBB failed: {str(e).strip()[:200]}") from None
        return np.array(obb.R, dtype=np.float64)
    from scipy.spatial import ConvexHull, QhullError

    try:
        vertices = ConvexHull(points).vertices
    except QhullError as e:
        vertices = _planar_hull_vertices(points)
        if vertices is None:
            raise DegenerateGeometry(f"convex hull failed (collinear points): "
                                     f"{str(e).strip().splitlines()[0][:160]}") from None
    v = points[vertices]
    d = v - v.mean(axis=0)
    cov = d.T @ d / len(v)
    w, u = np.linalg.eigh(cov)
    u = u[:, np.argsort(-w, kind="stable")]
    for j in (0, 1):
        i = int(np.argmax(np.abs(u[:, j])))
        if u[i, j] < 0:
            u[:, j] = -u[:, j]
    u[:, 2] = np.cross(u[:, 0], u[:, 1])
    return u


def _planar_hull_vertices(points: np.ndarray) -> np.ndarray | None:
    """Indices of the 2-D convex-hull vertices of (nearly) coplanar points, or None when they are collinear.

    The points are expressed in their two leading principal directions and hulled there (Qhull in 2-D).
    """
    from scipy.spatial import ConvexHull, QhullError

    d = points - points.mean(axis=0)
    w, u = np.linalg.eigh(d.T @ d)
    if w[-1] <= 0 or w[-2] <= 1e-12 * w[-1]:
        return None
    try:
        return ConvexHull(d @ u[:, [2, 1]]).vertices
    except QhullError:
        return None


def digitize_uniform(x: np.ndarray, grid: np.ndarray, right: bool = False) -> np.ndarray:
    """``np.digitize(x, grid, right)`` for an evenly spaced ascending ``grid`` (a ``linspace`` / ``arange``), exact.

    An arithmetic first guess ``floor((x - g0) / step) + 1`` is corrected by comparing with the actual grid values,
    so the result equals ``np.digitize`` bit for bit (tested), in a few vector operations instead of a binary
    search per value. (N,) int64.
    """
    n = len(grid)
    if n < 2:
        return np.digitize(x, grid, right=right).astype(np.int64)
    step = (grid[-1] - grid[0]) / (n - 1)
    k = np.clip(np.floor((x - grid[0]) / step).astype(np.int64) + 1, 0, n)
    ext = np.concatenate([[-np.inf], grid, [np.inf]])  # ext[k] = grid[k - 1]
    below = (lambda g, v: g < v) if right else (lambda g, v: g <= v)
    for _ in range(4):  # the guess is off by at most one in either direction; iterate until stable
        up = below(ext[k + 1], x)        # grid[k] also counts
        down = ~below(ext[k], x)         # grid[k - 1] does not count
        if not (up.any() or down.any()):
            return k
        k = k + up - down
    return np.digitize(x, grid, right=right).astype(np.int64)  # pragma: no cover (non-uniform grid)


def footprint_angle(u: np.ndarray, v: np.ndarray, params: ViewParams = ViewParams()) -> float:
    """THOR's 2-D footprint alignment angle in degrees for coordinates ``u`` (columns) and ``v`` (rows) (§3.2b).

    ``u``, ``v``: (N,) float64. Column = ``digitize(u, ug)``, row = ``size - digitize(v, vg)`` with
    ``ug = linspace(min u - below, min u + above, size)``; black dots on white, erosion, inverse threshold,
    largest contour, ``minAreaRect`` -> (w, h, angle); θ = angle if h < w else −(90 − angle). Rotating by θ
    about the normal axis makes the long side of the rectangle parallel to the u axis.
    """
    n = params.raster_size
    ug = np.linspace(u.min() - params.raster_below, u.min() + params.raster_above, n)
    vg = np.linspace(v.min() - params.raster_below, v.min() + params.raster_above, n)
    col = digitize_uniform(u, ug)
    if col.max() >= n:
        raise RasterOverflow(f"footprint longer than the raster: extent {float(u.max() - u.min()):.4f} >= "
                             f"{params.raster_above} (units of the VN frame)", extent=float(u.max() - u.min()))
    row = n - digitize_uniform(v, vg)
    img = np.full((n, n), 255, dtype=np.uint8)
    img[row, col] = 0
    img = cv2.erode(img, np.ones((params.erode_size, params.erode_size), dtype=np.uint8))
    _, img = cv2.threshold(img, params.threshold, 255, cv2.THRESH_BINARY_INV)
    contours, _ = cv2.findContours(img, cv2.RETR_TREE, cv2.CHAIN_APPROX_NONE)
    areas = [cv2.contourArea(c) for c in contours]
    (_, _), (w, h), angle = cv2.minAreaRect(contours[int(np.argmax(areas))])
    return float(angle) if h < w else -(90.0 - float(angle))


def _vn_rotation(rows: np.ndarray, params: ViewParams) -> tuple[np.ndarray, np.ndarray]:
    """The VN core as one rotation ``R`` about ``c`` (the mean of all rows): result = (rows − c) Rᵀ + c.

    Every VN rotation turns about the centroid of all rows, which it leaves fixed, so the four rotations compose
    into one; only the coordinates a step needs are materialised (x, y for the XY raster, y, z for the YZ
    raster, cam2.z for the camera test). Equal to applying the steps one by one up to rounding (tested).
    """
    c = rows.mean(axis=0)
    d = rows - c
    r = obb_axes(rows[:-2], params.obb).T  # rotate(R^T) with R = the OBB axes
    xy = d[:-2] @ r[:2].T + c[:2]
    theta = footprint_angle(xy[:, 0], xy[:, 1], params)
    r = rot_z(theta * math.pi / 180.0) @ r
    yz = d[:-2] @ r[1:].T + c[1:]
    theta = footprint_angle(yz[:, 0], yz[:, 1], params)
    r = rot_x(theta * math.pi / 180.0) @ r
    if float(d[-1] @ r[2] + c[2]) > 0:  # the absolute camera test (d), kept although orientCamBottom supersedes it
        r = rot_x(math.pi) @ r
    return r, c


def normalize_view(rows: np.ndarray, params: ViewParams = ViewParams()) -> np.ndarray:
    """THOR's VN core ``rotateToFlatForLayering`` (§3.2 a-d) on (N + 2, 3) rows; returns new rows.

    After it, x is (approximately) the longest extent of the object rows, y the middle and z the thinnest.
    Raises ``TooFewPoints`` / ``DegenerateGeometry`` (OBB) and ``RasterOverflow`` (footprint >= 0.9 units).
    """
    rows = np.asarray(rows, dtype=np.float64)
    r, c = _vn_rotation(rows, params)
    return (rows - c) @ r.T + c


def need_to_flip(points: np.ndarray, boundary: np.ndarray, step: float = 0.01) -> tuple[bool, int, int]:
    """THOR's ``checkNeedToFlipMinusCam`` (§6.3 step 11) on scaled object points (N, 3) and flags (N,).

    With x translated to a zero minimum and ``G = arange(0, xmax + 1.5 step, step)``, each x is ceiling-binned
    to G; ``low`` = boundary points in the first two bins, ``high`` = in the last two. Returns
    ``(low > high, low, high)``: more boundary points at the low-x end means the object is occluded there.
    """
    x = points[:, 0] - points[:, 0].min()
    g = np.arange(0, x.max() + 1.5 * step, step)
    idx = digitize_uniform(x, g, right=True)
    b = np.asarray(boundary, dtype=bool)
    low = int(np.count_nonzero(b & (idx <= 1)))
    high = int(np.count_nonzero(b & (idx >= len(g) - 2)))
    return low > high, low, high


def align_object(cloud: ObjectCloud, params: ViewParams = ViewParams()) -> AlignedObject:
    """Test-time alignment of one object cloud (spec §6.3 steps 9-14).

    ``cloud``: metric camera-frame :class:`ObjectCloud`. Steps: markers appended; VN core (metres, or scaled
    first with ``order="scale_first"``); ×σ_s; need-to-flip and Rz(π); T; orientCamBottom; copy as ``flat``;
    Ry(tilt); T. Returns the final object rows (scaled units, min 0) and ``T(flat)`` for the view facts.

    Every rotation after the VN also turns about the (scaled) centroid of all rows and T only translates, so the
    whole chain is one rotation about that centroid followed by a translation; it is evaluated that way, with
    the need-to-flip and camera-bottom decisions taken on the coordinates they look at.
    """
    rows = append_markers(cloud.points)
    pre = params.scale if params.order == "scale_first" else 1.0
    post = params.scale if params.order == "code" else 1.0
    if pre != 1.0:
        rows = rows * pre
    r, c = _vn_rotation(rows, params)
    d = rows - c
    # after VN and ×post: p' = post (d Rᵀ + c); rotations about the centroid post·c compose on the left of R
    x = post * (d[:-2] @ r[0] + c[0])
    flip, low, high = need_to_flip(x[:, None], cloud.boundary, params.flip_step)
    if flip:
        r = rot_z(math.pi) @ r
    z = post * (d @ r[2] + c[2])
    if z[-1] - z[:-2].min() > 0:  # orientCamBottom, relative to the object's lowest point
        r = rot_x(math.pi) @ r
    flat = post * (d @ r.T + c)
    flat = flat - col_min(flat[:-2])
    # Ry(tilt) about the centroid followed by T: the centre only shifts the result, which T removes
    final = flat[:-2] @ rot_y(params.tilt).T
    final = final - col_min(final)
    final.setflags(write=False)  # fresh arrays: frozen in place, no copy
    flat.setflags(write=False)
    return AlignedObject(points=final, colors=cloud.colors, boundary=cloud.boundary, need_to_flip=flip,
                         flip_counts=(low, high), flat=flat)
