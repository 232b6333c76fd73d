"""Rounding, z-slicing and column binning of a final aligned cloud (spec §4.2, §4.3, §0.3).

THOR rounds with ``np.round`` (rint of the scaled binary value, half-to-even: ``np.round(0.25, 1) = 0.2``,
``np.round(0.35, 1) = 0.4``, ``np.round(-0.04, 1) = -0.0``) and numbers the layers by the *sorted unique*
rounded z values, so empty z levels are skipped and later indices shift down (spec §4.2, A20).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ExtentOverflow, TooFewPoints
from .params import SliceParams

# Above this many distinct z levels (a wildly spread cloud) the O(N) bincount ranking gives way to np.unique.
_MAX_DENSE_LEVELS = 1 << 20


@dataclass(frozen=True)
class Slices:
    """A rounded, sliced cloud.

    Attributes
    ----------
    x, y:
        (N,) float64, ``np.round(x, xy_decimals)`` / ``np.round(y, xy_decimals)`` in scaled units.
    layer:
        (N,) int64 slice index of each point, 0 = the lowest occupied rounded z.
    z_levels:
        (n_layers,) float64, the sorted unique rounded z values (scaled units); ``z_levels[layer]`` is each
        point's rounded z (−0.0 and 0.0 are one level, reported as +0.0).
    """

    x: np.ndarray
    y: np.ndarray
    layer: np.ndarray
    z_levels: np.ndarray

    @property
    def n_layers(self) -> int:
        return int(self.z_levels.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.x.shape[0])


def check_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    """Validate an (N, 3) finite float cloud and return it as float64 (raises TooFewPoints when N = 0)."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {pts.shape}; pass the aligned object rows only.")
    if not np.issubdtype(pts.dtype, np.floating) and not np.issubdtype(pts.dtype, np.integer):
        raise ValueError(f"{name} must be a float array, got dtype {pts.dtype}.")
    pts = pts.astype(np.float64, copy=False)
    if pts.shape[0] == 0:
        raise TooFewPoints("no points to slice", n_points=0)
    if not np.isfinite(pts).all():
        raise ValueError(f"{name} contains NaN or inf; drop invalid points before computing descriptors.")
    return pts


def slice_cloud(points: np.ndarray, params: SliceParams) -> Slices:
    """Round x, y, z and assign each point to a z slice (spec §4.2).

    Parameters
    ----------
    points:
        (N, 3) float64 final aligned object points, scaled units (min z = 0 after T; slightly negative
        values from THOR's compat translation bug are allowed and may add a −0.1 layer).
    params:
        :class:`SliceParams` (THOR: x, y to 2 decimals; z to 1 decimal, i.e. σ1 = 0.1).

    Returns
    -------
    Slices
        Rounded x, y, the layer index per point and the sorted unique rounded z levels.

    Raises
    ------
    TooFewPoints
        If the cloud is empty.
    """
    pts = check_points(points)
    x = np.round(pts[:, 0], params.xy_decimals)
    y = np.round(pts[:, 1], params.xy_decimals)
    layer, levels = z_layers(pts[:, 2], params.z_decimals)
    return Slices(x=x, y=y, layer=layer, z_levels=levels)


def z_layers(z: np.ndarray, decimals: int) -> tuple[np.ndarray, np.ndarray]:
    """Layer index (N,) int64 and sorted unique levels of ``np.round(z, decimals)``.

    ``np.round(z, d)`` is ``rint(z * 10**d) / 10**d``; the integers ``k = rint(z * 10**d)`` have the same order
    and the same ties as the rounded floats, so the layers are the ranks of the distinct k (O(N) by bincount).
    """
    f = 10.0 ** decimals
    k = np.multiply(z, f)
    np.rint(k, out=k)
    kmin = k.min()
    span = k.max() - kmin + 1
    if span <= _MAX_DENSE_LEVELS:
        if abs(kmin) < 2.0 ** 52:  # exact integers: k - kmin as int64 = k as int64 - int(kmin)
            ki = k.astype(np.int64)
            if kmin != 0:
                ki -= int(kmin)
        else:
            ki = (k - kmin).astype(np.int64)
        present = np.bincount(ki, minlength=int(span)) > 0
        if present.all():  # no empty level in between: the rank of each k is k - kmin itself
            layer = ki
        else:
            layer = (np.cumsum(present) - 1)[ki]
        levels = (np.flatnonzero(present) + kmin) / f
    else:
        uk, layer = np.unique(k, return_inverse=True)
        levels = uk / f
    levels = levels + 0.0  # −0.0 → +0.0
    return layer.astype(np.int64, copy=False), levels


def column_index(x: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """Ceiling-bin rounded x onto a column grid (spec §4.3): the index of the smallest grid value ≥ x.

    Identical to THOR's ``np.digitize(x, B, right=True)`` (``searchsorted(B, x, 'left')``), so a 2-decimal 0.15
    goes to the bin labelled 0.15000000000000002 and x = 0 (or x < 0) to bin 0.

    Parameters
    ----------
    x:
        (N,) float64 rounded x, scaled units.
    columns:
        (n_columns,) ascending grid B (``DiagramParams.columns()``).

    Returns
    -------
    (N,) int64 column indices in [0, n_columns).

    Raises
    ------
    ExtentOverflow
        If some x is above the last grid value (THOR: x > 0.75 after the tilt; object longer than the range).
    """
    idx = ceil_index(x, columns)
    if idx.size and idx.max() >= columns.shape[0]:
        raise ExtentOverflow(
            "object extends beyond the last diagram column after alignment",
            max_x=float(np.max(x)), last_column=float(columns[-1]))
    return idx.astype(np.int64, copy=False)


def ceil_index(x: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """``np.searchsorted(grid, x, side="left")`` for an ascending, (nearly) uniform grid, in O(N).

    The arithmetic estimate ceil((x − g0)/step) is within one of the answer; it is then corrected against the
    grid values themselves, so the result equals searchsorted bit for bit (the grid's ulp-offset elements
    included), about 5x faster than a binary search per point. Returns (N,) int64 in [0, len(grid)].
    """
    x = np.asarray(x, dtype=np.float64)
    n = grid.shape[0]
    if n < 2 or x.size == 0:
        return np.searchsorted(grid, x, side="left").astype(np.int64)
    step = (grid[-1] - grid[0]) / (n - 1)
    est = np.ceil((x - grid[0]) / step)
    j = np.clip(est, 0, n).astype(np.int64)
    padded = np.concatenate([[-np.inf], grid, [np.inf]])  # padded[j] = grid[j-1], padded[j+1] = grid[j]
    for _ in range(4):
        down = padded[j] >= x  # grid[j-1] >= x: the answer is smaller
        up = padded[j + 1] < x  # grid[j] < x: the answer is larger
        if not (down.any() or up.any()):
            return j
        j = j - down + up
    return np.searchsorted(grid, x, side="left").astype(np.int64)  # non-uniform grid: exact fallback


# ---- the fused fast path: rounding integers instead of rounded floats ----------------------------------------------

# Above this many distinct rounded x values the lattice table gives way to column_index on the rounded floats.
_MAX_LATTICE = 1 << 16


def round_keys(v: np.ndarray, decimals: int) -> np.ndarray:
    """``rint(v * 10**decimals)``, new (N,) float64: the integers that ``np.round(v, decimals)`` divides by
    ``10**decimals`` (NumPy rounds as multiply, rint, true_divide by the exact power of ten, decimals <= 8), so
    ``round_keys(v, d) / 10.0**d`` equals ``np.round(v, d)`` bit for bit."""
    k = np.multiply(v, 10.0 ** decimals)
    np.rint(k, out=k)
    return k


def lattice_column_index(k: np.ndarray, f: float, columns: np.ndarray) -> np.ndarray:
    """``column_index(k / f, columns)`` for rounding integers ``k`` (:func:`round_keys`), bit for bit.

    The rounded x = ``k / f`` takes one value per distinct integer in [min k, max k], so the ceiling bins are
    looked up in a table built with ``np.searchsorted`` on those few values (exactly ``column_index``'s
    answer, including the ulp-offset grid elements); the table is monotonic, so its last entry is the largest
    index (the ExtentOverflow test) and its last value ``np.max(x)``. (N,) int64.
    """
    lo = k.min()
    hi = k.max()
    if not (hi - lo < _MAX_LATTICE and abs(lo) < 2.0 ** 52):  # a wildly spread cloud: the generic path
        return column_index(k / f, columns)
    values = np.arange(lo, hi + 1.0) / f  # exact integers, divided as np.round divides
    table = np.searchsorted(columns, values, side="left")
    if table[-1] >= columns.shape[0]:
        raise ExtentOverflow(
            "object extends beyond the last diagram column after alignment",
            max_x=float(values[-1]), last_column=float(columns[-1]))
    ki = k.astype(np.intp)
    if lo != 0:
        ki -= int(lo)
    return table.take(ki)
