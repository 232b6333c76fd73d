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
from functools import lru_cache
from typing import ClassVar

import cv2
import numpy as np

from ..errors import ConfigError, DegenerateGeometry, RasterOverflow, TooFewPoints
from .cloud import ObjectCloud, frozen
from .reductions import col_min
from .transforms import add_cols, append_markers, mean_rows, rot_x, rot_y, rot_z, sub_cols, sub_cols_inplace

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
    * ``occlusion_flip``: apply the Rz(π) occlusion flip when the need-to-flip test says so (THOR: true, §6.3
      step 12). ``false`` (the ``no_object_unity`` ablation) still runs the test, and reports its outcome as
      ``need_to_flip`` (which the layer rule reads), but never turns the cloud. Test time only: the training
      path has no occlusion flip, so this is not part of the descriptor key a library is checked against.
    """

    #: fields left out of cache keys at their default (added after keys existed; :mod:`thor2exp.hashing`)
    KEY_OPTIONAL_FIELDS: ClassVar[tuple[str, ...]] = ("occlusion_flip",)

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
    occlusion_flip: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.occlusion_flip, bool):
            raise ConfigError(f"view.occlusion_flip={self.occlusion_flip!r} must be true or false (THOR: true).")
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
        The need-to-flip test's outcome (§6.3 step 11); the Rz(π) flip was applied iff this and
        ``ViewParams.occlusion_flip``.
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


try:  # SciPy's Qhull run behind ConvexHull (private; pinned SciPy 1.17). Without it, ConvexHull itself is used.
    from scipy.spatial._qhull import _Qhull as _QHULL_RUNNER
except ImportError:  # pragma: no cover (another SciPy layout)
    _QHULL_RUNNER = None


def _hull_vertices(points: np.ndarray) -> np.ndarray:
    """``scipy.spatial.ConvexHull(points).vertices`` of (N, 3) points: sorted indices of the hull vertices.

    The same Qhull run as ``ConvexHull`` (mode ``"i"``, options ``"Qt"``, triangulated), read out the same way
    (the vertices of the simplicial facets, sorted), but without the wrapper's work this path does not use
    (facet neighbours / equations arrays as attributes, area and volume, the points' bounding box), which is
    ~25 % of ``ConvexHull`` here. Qhull's input and options are identical, so are its facets; the sorted
    distinct simplex vertices equal ``np.unique(simplices)``. Raises ``QhullError`` exactly as ``ConvexHull``.
    """
    if _QHULL_RUNNER is None:  # pragma: no cover (exercised in the tests by patching)
        return _public_hull_vertices(points)
    try:
        q = _QHULL_RUNNER(b"i", np.ascontiguousarray(points, dtype=np.double), b"", required_options=b"Qt")
    except (AttributeError, TypeError):  # pragma: no cover (a SciPy whose private runner differs)
        return _public_hull_vertices(points)
    try:
        q.triangulate()
        simplices = q.get_simplex_facet_array()[0]
    finally:
        q.close()
    used = np.zeros(len(points), dtype=bool)
    used[simplices.ravel()] = True
    return np.flatnonzero(used)


def _public_hull_vertices(points: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull

    return ConvexHull(points).vertices


def _principal_axes(w: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The fixed-mode sign and order rules on ``np.linalg.eigh``'s (w, u), with scalar arithmetic (exact).

    Equal to ``u = u[:, np.argsort(-w, kind="stable")]``, each of columns 0 and 1 negated when its
    largest-magnitude entry (first one on ties) is negative, ``u[:, 2] = np.cross(u[:, 0], u[:, 1])``:
    the order is a stable sort of 3 keys, negation is exact, and ``np.cross`` evaluates each component as
    ``a1*b2 - a2*b1`` etc. with one rounding per product and per difference, which Python floats reproduce.
    Returned with the same memory layout as that fancy-indexed result (Fortran order), so every later
    matrix product sees the same operands.
    """
    wl = w.tolist()
    ul = u.tolist()
    cols = [[ul[0][j], ul[1][j], ul[2][j]] for j in sorted(range(3), key=lambda j: -wl[j])]
    for j in (0, 1):
        mag = [abs(x) for x in cols[j]]
        if cols[j][mag.index(max(mag))] < 0:
            cols[j] = [-x for x in cols[j]]
    (a0, a1, a2), (b0, b1, b2) = cols[0], cols[1]
    cols[2] = [a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0]
    return np.array(cols).T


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
    from scipy.spatial import QhullError

    try:
        vertices = _hull_vertices(points)
    except QhullError as e:
        vertices = _planar_hull_vertices(points)
        if vertices is None:
            raise DegenerateGeometry(f"convex hull failed (collinear points): "
                                     f"{str(e).strip().splitlines()[0][:160]}") from None
    v = points[vertices]
    d = sub_cols(v, mean_rows(v))  # v - v.mean(axis=0), bit for bit
    cov = d.T @ d / len(v)
    w, u = np.linalg.eigh(cov)
    return _principal_axes(w, u)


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


def _digitize_rows(x: np.ndarray, grid: np.ndarray, right: bool) -> np.ndarray:
    """Row-wise ``np.digitize(x[i], grid[i], right)`` for (R, M) values and (R, n) ascending grids, n >= 2.

    A first guess ``trunc((x - g0) / step) + 1`` (clipped into [0, n]) is corrected by comparing with the actual
    grid values until, for every value, grid[k - 1] counts and grid[k] does not (``<=``; ``<`` when ``right``),
    which is exactly digitize's answer for an ascending grid, whatever the guess; the guess is off by at most one
    for an evenly spaced grid, so one or two passes do. After 4 passes (a non-uniform grid, NaN) ``np.digitize``
    itself answers. (R, M) int64.
    """
    r, n = grid.shape
    g0 = grid[:, :1]
    step = (grid[:, -1:] - g0) / (n - 1)
    k = ((x - g0) / step).astype(np.int64)
    k += 1
    np.minimum(k, n, out=k)
    np.maximum(k, 0, out=k)
    ext = np.empty((r, n + 2))  # row i: -inf, grid[i], +inf; so ext[i, k] = grid[i, k - 1], ext[i, k + 1] = grid[i, k]
    ext[:, 0] = -np.inf
    ext[:, 1:-1] = grid
    ext[:, -1] = np.inf
    flat = ext.reshape(-1)
    nxt = flat[1:]
    base = (np.arange(r) * (n + 2))[:, None] if r > 1 else 0
    idx = k + base if r > 1 else k  # flat index of ext[i, k]
    below = np.less if right else np.less_equal
    for _ in range(4):
        up = below(nxt.take(idx), x)          # grid[k] also counts
        down = ~below(flat.take(idx), x)      # grid[k - 1] does not count
        if not (up.any() or down.any()):
            return idx - base if r > 1 else idx
        idx = idx + up - down
    return np.stack([np.digitize(x[i], grid[i], right=right) for i in range(r)]).astype(np.int64)


def digitize_uniform(x: np.ndarray, grid: np.ndarray, right: bool = False) -> np.ndarray:
    """``np.digitize(x, grid, right)`` for an evenly spaced ascending ``grid`` (a ``linspace`` / ``arange``), exact.

    An arithmetic first guess ``(x - g0) / step + 1`` is corrected by comparing with the actual grid values,
    so the result equals ``np.digitize`` bit for bit (tested), in a few vector operations instead of a binary
    search per value. int64 of ``x``'s shape.
    """
    n = len(grid)
    if n < 2:
        return np.digitize(x, grid, right=right).astype(np.int64)
    x = np.asarray(x)
    return _digitize_rows(x.reshape(1, -1), np.asarray(grid).reshape(1, -1), right).reshape(x.shape)


def _linspace_rows(start: np.ndarray, stop: np.ndarray, n: int) -> np.ndarray:
    """(R, n) rows ``np.linspace(start[i], stop[i], n)``, bit for bit, n >= 2.

    NumPy's own formula (numpy 1.20 - 2.x): ``arange(n) * ((stop - start) / (n - 1)) + start``, last value
    ``stop``; the ``arange`` is cached per n. A zero or non-finite step (NumPy takes another branch) goes
    to ``np.linspace`` itself.
    """
    step = (stop - start) / (n - 1)
    if not (np.isfinite(step).all() and (step != 0).all()):
        return np.stack([np.linspace(a, b, n) for a, b in zip(start, stop)])
    g = _arange(n) * step[:, None]
    g += start[:, None]
    g[:, -1] = stop
    return g


@lru_cache(maxsize=8)
def _arange(n: int) -> np.ndarray:
    a = np.arange(0, n, dtype=np.float64)
    a.setflags(write=False)
    return a


@lru_cache(maxsize=8)
def _kernel(size: int) -> np.ndarray:
    k = np.ones((size, size), dtype=np.uint8)
    k.setflags(write=False)
    return k


def footprint_angle(u: np.ndarray, v: np.ndarray, params: ViewParams = ViewParams()) -> float:
    """THOR's 2-D footprint alignment angle in degrees for coordinates ``u`` (columns) and ``v`` (rows) (§3.2b).

    ``u``, ``v``: (N,) float64. Column = ``digitize(u, ug)``, row = ``size - digitize(v, vg)`` with
    ``ug = linspace(min u - below, min u + above, size)``; black dots on white, erosion, inverse threshold,
    largest contour, ``minAreaRect`` -> (w, h, angle); θ = angle if h < w else −(90 − angle). Rotating by θ
    about the normal axis makes the long side of the rectangle parallel to the u axis.

    Evaluated on the occupied part of the raster only, with the same pixels, contours and rectangle (see
    :func:`_footprint`).
    """
    uv = np.empty((2, len(u)))
    uv[0] = u
    uv[1] = v
    return _footprint(uv, params)


_EPS = 2.0 ** -53  # unit roundoff of float64


def _raster_counts(uv: np.ndarray, params: ViewParams) -> tuple[np.ndarray, list[int], list[int], list[float]]:
    """``digitize(uv[r], linspace(min uv[r] - below, min uv[r] + above, n))`` for both rows, exact.

    Returns (k (2, N) int64, per-row min k, per-row max k, per-row min uv). Fast path: with s, h the grid's
    start and step (NumPy's linspace: g_i = fl(fl(i h) + s), g_(n-1) = stop), t = fl(fl(u - s) / h) and
    τ = (u - s) / h, every g_i lies within ε (2.01 n + |s| / h) steps of s + i h and |t - τ| <= 2.01 ε |t|
    (ε = 2^-53). So when every t is at least B = 8 ε (n + |s| / h + max t) away from an integer (the
    fractional part of t is computed exactly for t >= 0), ``floor(t) + 1`` (clamped to n) IS the number of grid
    values <= u; otherwise (values on or next to a grid line, huge coordinates) the grids are built and
    :func:`_digitize_rows` corrects against them. t is monotonic in u, so its extremes come from those of uv.
    """
    n = params.raster_size
    below, above = params.raster_below, params.raster_above
    (lo0, lo1), (hi0, hi1) = uv.min(axis=1).tolist(), uv.max(axis=1).tolist()
    starts = [lo0 - below, lo1 - below]
    stops = [lo0 + above, lo1 + above]
    h0, h1 = (stops[0] - starts[0]) / (n - 1), (stops[1] - starts[1]) / (n - 1)  # linspace's step
    if h0 > 0 and h1 > 0 and math.isfinite(h0) and math.isfinite(h1):
        tmin = [(lo0 - starts[0]) / h0, (lo1 - starts[1]) / h1]
        tmax = [(hi0 - starts[0]) / h0, (hi1 - starts[1]) / h1]
        bound = 8 * _EPS * (n + max(abs(starts[0]) / h0, abs(starts[1]) / h1) + max(tmax))
        if tmin[0] >= 0 and tmin[1] >= 0 and bound < 0.25:
            t = uv - np.array(starts)[:, None]
            t /= np.array([[h0], [h1]])
            whole = np.floor(t)
            frac = np.subtract(t, whole, out=t)
            if frac.min() >= bound and frac.max() <= 1.0 - bound:
                k = whole.astype(np.int64)
                k += 1
                kmax = [math.floor(tmax[0]) + 1, math.floor(tmax[1]) + 1]
                for r in (0, 1):
                    if kmax[r] > n:  # beyond the last grid value: all n count
                        np.minimum(k[r], n, out=k[r])
                        kmax[r] = n
                return k, [math.floor(tmin[0]) + 1, math.floor(tmin[1]) + 1], kmax, [lo0, lo1]
    grid = _linspace_rows(np.array(starts), np.array(stops), n)
    k = _digitize_rows(uv, grid, right=False)
    return k, k.min(axis=1).tolist(), k.max(axis=1).tolist(), [lo0, lo1]


def _footprint(uv: np.ndarray, params: ViewParams) -> float:
    """:func:`footprint_angle` of the (2, N) coordinates ``uv`` (row 0 = u, row 1 = v).

    Exactly the raster of the full-size algorithm (THOR's: digitize on both linspace grids, dots on a white
    n x n image, erode, inverse threshold, contours; ``tests/vn_reference.py``), restricted to a window:

    * the pixel of each point: both rows at once, exact (:func:`_raster_counts`);
    * erode(255 − dots) then the inverse threshold equals ``dilate(dots)`` (the rectangular kernel, anchor and
      default border are the same for both, a window minimum over {0, 255} is 255 minus the maximum, and any
      threshold in [0, 254] maps 0 -> 255, 255 -> 0);
    * the window is the dots' bounding box grown by ``erode_size + 1`` pixels, clipped to the raster: it holds
      the whole dilated blob plus a ring of background (or the raster's own edge), so ``findContours`` with the
      window's offset returns the same contours, points and order as on the full raster (its scan is row-major
      over the same nonzero pixels; pixels outside are background either way). ``contourArea`` and
      ``minAreaRect`` then see identical input.
    """
    n = params.raster_size
    k, kmin, kmax, lo = _raster_counts(uv, params)
    if kmax[0] >= n:
        ext = float(uv[0].max() - lo[0])
        raise RasterOverflow(f"footprint longer than the raster: extent {ext:.4f} >= "
                             f"{params.raster_above} (units of the VN frame)", extent=ext)
    c_lo, c_hi = kmin[0], kmax[0]
    r_lo, r_hi = n - kmax[1], n - kmin[1]  # row = n - digitize(v)
    # Every v is >= its grid's start (min v - below), so digitize(v) >= 1 and every row < n.
    assert r_hi < n
    m = params.erode_size + 1  # the dilation reaches < erode_size pixels from a dot
    r0, r1 = max(r_lo - m, 0), min(r_hi + m + 1, n)
    c0, c1 = max(c_lo - m, 0), min(c_hi + m + 1, n)
    w = c1 - c0
    img = np.zeros((r1 - r0, w), dtype=np.uint8)
    pos = k[1] * -w  # flat index in the window: (n - k1 - r0) * w + (k0 - c0)
    pos += k[0]
    pos += (n - r0) * w - c0
    img.reshape(-1)[pos] = 255
    img = cv2.dilate(img, _kernel(params.erode_size))
    contours, _ = cv2.findContours(img, cv2.RETR_TREE, cv2.CHAIN_APPROX_NONE, offset=(c0, r0))
    return _rect_angle(contours)


def _rect_angle(contours) -> float:
    """THOR's angle rule on the largest contour's ``minAreaRect``."""
    if len(contours) == 1:
        best = contours[0]
    else:
        best = contours[int(np.argmax([cv2.contourArea(c) for c in contours]))]
    (_, _), (w, h), angle = cv2.minAreaRect(best)
    return float(angle) if h < w else -(90.0 - float(angle))


def _projected_angle(m: np.ndarray, c2: np.ndarray, params: ViewParams) -> float:
    """Footprint angle of the coordinates ``m + c2`` ((N, 2) product rows plus the centroid's two entries)."""
    uv = np.empty((2, m.shape[0]))
    np.add(m.T, c2[:, None], out=uv)  # the same element-wise sums as m + c2, stored as (2, N)
    return _footprint(uv, params)


def _vn_core(rows: np.ndarray, params: ViewParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The VN core as one rotation ``R`` about ``c`` (the mean of all rows): result = (rows − c) Rᵀ + c.

    Returns ``(R, c, rows - c)``. Every VN rotation turns about the centroid of all rows, which it leaves fixed,
    so the four rotations compose into one; only the coordinates a step needs are materialised (x, y for the XY
    raster, y, z for the YZ raster, cam2.z for the camera test). Equal to applying the steps one by one up to
    rounding (tested).
    """
    c = mean_rows(rows)
    d = sub_cols(rows, c)
    obj = d[:-2]
    r = obb_axes(rows[:-2], params.obb).T  # rotate(R^T) with R = the OBB axes
    theta = _projected_angle(obj @ r[:2].T, c[:2], params)
    r = rot_z(theta * math.pi / 180.0) @ r
    theta = _projected_angle(obj @ r[1:].T, c[1:], params)
    r = rot_x(theta * math.pi / 180.0) @ r
    if float(d[-1] @ r[2] + c[2]) > 0:  # the absolute camera test (d), kept although orientCamBottom supersedes it
        r = rot_x(math.pi) @ r
    return r, c, d


def normalize_view(rows: np.ndarray, params: ViewParams = ViewParams()) -> np.ndarray:
    """THOR's VN core ``rotateToFlatForLayering`` (§3.2 a-d) on (N + 2, 3) rows; returns new rows.

    After it, x is (approximately) the longest extent of the object rows, y the middle and z the thinnest.
    Raises ``TooFewPoints`` / ``DegenerateGeometry`` (OBB) and ``RasterOverflow`` (footprint >= 0.9 units).
    """
    rows = np.asarray(rows, dtype=np.float64)
    r, c, d = _vn_core(rows, params)
    return add_cols(d @ r.T, c)


def need_to_flip(points: np.ndarray, boundary: np.ndarray, step: float = 0.01) -> tuple[bool, int, int]:
    """THOR's ``checkNeedToFlipMinusCam`` (§6.3 step 11) on scaled object points (N, 3) and flags (N,).

    With x translated to a zero minimum and ``G = arange(0, xmax + 1.5 step, step)``, each x is ceiling-binned
    to G; ``low`` = boundary points in the first two bins, ``high`` = in the last two. Returns
    ``(low > high, low, high)``: more boundary points at the low-x end means the object is occluded there.

    Only the boundary points are binned, by comparison: ceiling bin (``digitize(right=True)`` = the number of
    G values below x) <= 1 iff x <= G[1], and >= len(G) - 2 iff not x <= G[-3]; ``max(x - min) = max - min``
    as rounding is monotonic.
    """
    p = points[:, 0]
    pmin = p.min()
    g = np.arange(0, (p.max() - pmin) + 1.5 * step, step)
    b = np.asarray(boundary, dtype=bool)
    if len(g) < 3 or b.shape != p.shape:  # the literal form (a tiny extent, or flags that only broadcast)
        idx = digitize_uniform(p - pmin, g, right=True)
        low = int(np.count_nonzero(b & (idx <= 1)))
        high = int(np.count_nonzero(b & (idx >= len(g) - 2)))
        return low > high, low, high
    xb = p[b] - pmin
    low = int(np.count_nonzero(xb <= g[1]))
    high = int(np.count_nonzero(~(xb <= g[-3])))
    return low > high, low, high


def align_object(cloud: ObjectCloud, params: ViewParams = ViewParams()) -> AlignedObject:
    """Test-time alignment of one object cloud (spec §6.3 steps 9-14).

    ``cloud``: metric camera-frame :class:`ObjectCloud`. Steps: markers appended; VN core (metres, or scaled
    first with ``order="scale_first"``); ×σ_s; need-to-flip and Rz(π) (not with ``occlusion_flip=False``); T;
    orientCamBottom; copy as ``flat``;
    Ry(tilt); T. Returns the final object rows (scaled units, min 0) and ``T(flat)`` for the view facts.

    Every rotation after the VN also turns about the (scaled) centroid of all rows and T only translates, so the
    whole chain is one rotation about that centroid followed by a translation; it is evaluated that way, with
    the need-to-flip and camera-bottom decisions taken on the coordinates they look at. (Column-wise, in-place
    forms of the same element-wise operations; ×1.0 is skipped, being exact.)
    """
    rows = append_markers(cloud.points)
    pre = params.scale if params.order == "scale_first" else 1.0
    post = params.scale if params.order == "code" else 1.0
    if pre != 1.0:
        rows = rows * pre
    r, c, d = _vn_core(rows, params)
    # after VN and ×post: p' = post (d Rᵀ + c); rotations about the centroid post·c compose on the left of R
    x = d[:-2] @ r[0]
    x += c[0]
    if post != 1.0:
        x *= post
    flip, low, high = need_to_flip(x[:, None], cloud.boundary, params.flip_step)
    if flip and params.occlusion_flip:
        r = rot_z(math.pi) @ r
    z = d @ r[2]
    z += c[2]
    if post != 1.0:
        z *= post
    if z[-1] - z[:-2].min() > 0:  # orientCamBottom, relative to the object's lowest point
        r = rot_x(math.pi) @ r
    flat = add_cols(d @ r.T, c)
    if post != 1.0:
        flat *= post
    sub_cols_inplace(flat, col_min(flat[:-2]))  # T: flat - min over the object rows
    # Ry(tilt) about the centroid followed by T: the centre only shifts the result, which T removes
    final = flat[:-2] @ rot_y(params.tilt).T
    sub_cols_inplace(final, col_min(final))
    final.setflags(write=False)  # fresh arrays: frozen in place, no copy
    flat.setflags(write=False)
    return AlignedObject(points=final, colors=cloud.colors, boundary=cloud.boundary, need_to_flip=flip,
                         flip_counts=(low, high), flat=flat)
