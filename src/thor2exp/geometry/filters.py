"""Point-cloud filters of the test path: voxel down-sampling and radius outlier removal (spec §6.2 step 7).

Both reproduce Open3D 0.20's semantics exactly (verified in ``tests/test_geometry_filters.py``) but are
deterministic and vectorised:

* :func:`voxel_down_sample` anchors the grid at ``min_bound - voxel/2`` (voxel index
  ``floor((p - (p_min - v/2)) / v)``, Appendix D), averages points and colours per voxel in input order, and
  emits the voxels sorted lexicographically by their integer index (Open3D's order is hash order).
* :func:`radius_outlier_mask` keeps a point iff its radius neighbourhood INCLUDING itself holds more than
  ``nb_points`` points, with Open3D/nanoflann's strict ``|p - q|^2 < r^2`` test. Instead of one ball query per
  point (THOR spends ~130 ms per object there) it bounds every point's count from a voxel grid of cell size
  ``r / 6`` (whole cells inside / possibly touching the ball, summed with z-prefix sums) and counts exactly
  only the points whose bounds straddle the threshold.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import ConfigError
from ._fast import col_max, col_min

__all__ = ["voxel_down_sample", "voxel_indices", "radius_outlier_mask", "radius_counts_exact"]

# Cells per radius of the bounding grid: 6 gives 69 z-columns for the lower bound (169 for the upper one, only
# evaluated where the lower bound does not keep the cell); the bounds then decide ~97-99 % of the points of a
# typical object (4 left 10-20 % undecided, 8 makes the stencils 3x larger).
_CELLS_PER_RADIUS = 6
# voxel_down_sample uses an occupancy table instead of a sort while the packed key range is at most this many
# voxels (5 bytes each: a few MB for an object's bounding box at 3 mm).
_MAX_DENSE_VOXELS = 1 << 22
# A dense count grid larger than this falls back to the exact ragged count on a coarser grid.
_MAX_DENSE_CELLS = 1 << 22


def _check_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {points.shape}")
    if not np.issubdtype(points.dtype, np.floating):
        raise TypeError(f"{name} must be a float array, got dtype {points.dtype}")
    points = np.ascontiguousarray(points, dtype=np.float64)
    if points.size and not np.isfinite(points).all():
        raise ValueError(f"{name} contains NaN or inf; remove invalid points first")
    return points


def voxel_indices(points: np.ndarray, voxel: float) -> np.ndarray:
    """Open3D's integer voxel index of every point, (N, 3) int64 (spec §3.1 step 2, Appendix D).

    ``floor((p - (p_min - voxel/2)) / voxel)`` evaluated in the same order as Open3D's
    ``VoxelDownSample`` (the anchor ``p_min - 0.5 voxel`` is formed first).
    """
    return _voxel_indices(_check_points(points), voxel)


def _voxel_indices(points: np.ndarray, voxel: float) -> np.ndarray:
    """:func:`voxel_indices` of already checked (N, 3) float64 points."""
    if not (voxel > 0 and math.isfinite(voxel)):
        raise ConfigError(f"voxel size must be a finite number > 0, got {voxel!r}")
    if len(points) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    anchor = col_min(points) - voxel * 0.5
    return np.floor((points - anchor) / voxel).astype(np.int64)


def voxel_down_sample(points: np.ndarray, voxel: float, colors: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray | None]:
    """Average points (and colours) per voxel, Open3D 0.20 semantics, deterministic output order.

    Parameters
    ----------
    points:
        (N, 3) float, any unit (the voxel size is in the same unit).
    voxel:
        Edge length of the cubic voxels (THOR: 0.003 m at test time, 0.01 scaled units in training).
    colors:
        Optional (N, 3) per-point values (uint8 sRGB or float); averaged like the points.

    Returns
    -------
    (M, 3) float64 voxel means, sorted lexicographically by integer voxel index (x, then y, then z), and the
    (M, 3) float64 mean colours (``None`` when no colours were given). Rounding averaged uint8 colours back to
    integers is the caller's choice (:func:`thor2exp.geometry.cloud.round_colors`).
    """
    points = _check_points(points)
    n = len(points)
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != (n, 3):
            raise ValueError(f"colors must have shape ({n}, 3) like points, got {colors.shape}")
    if n == 0:
        return np.zeros((0, 3)), (None if colors is None else np.zeros((0, 3)))
    idx = _voxel_indices(points, voxel)
    span = col_max(idx) + 1
    n_keys = float(span[0]) * float(span[1]) * float(span[2])
    if n_keys < 2.0 ** 62:
        key = (idx[:, 0] * span[1] + idx[:, 1]) * span[2] + idx[:, 2]
        if n_keys <= _MAX_DENSE_VOXELS:
            uniq, inverse = _dense_unique(key, int(n_keys))
        else:
            uniq, inverse = np.unique(key, return_inverse=True)
    else:  # astronomically many voxels: unique rows instead of a packed key
        uniq, inverse = np.unique(idx, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    m = len(uniq)
    counts = np.bincount(inverse, minlength=m).astype(np.float64)
    # bincount accumulates in input order, as Open3D's AccumulatedPoint does, so the sums are identical.
    out = np.empty((m, 3))
    for d in range(3):
        out[:, d] = np.bincount(inverse, weights=points[:, d], minlength=m) / counts
    out_c = None
    if colors is not None:
        c = colors.astype(np.float64)
        out_c = np.empty((m, 3))
        for d in range(3):
            out_c[:, d] = np.bincount(inverse, weights=c[:, d], minlength=m) / counts
    return out, out_c


def _dense_unique(key: np.ndarray, n_keys: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(key, return_inverse=True)`` for (N,) int64 keys in ``[0, n_keys)``, by an occupancy table.

    O(N + n_keys) instead of a sort; the same sorted unique keys (M,) int64 and inverse (N,) int64 (tested).
    """
    present = np.zeros(n_keys, dtype=bool)
    present[key] = True
    uniq = np.flatnonzero(present)
    rank = np.empty(n_keys, dtype=np.int32 if len(uniq) < 2 ** 31 else np.int64)
    rank[uniq] = np.arange(len(uniq))
    return uniq, rank[key].astype(np.int64)


def radius_counts_exact(points: np.ndarray, radius: float, queries: np.ndarray | None = None) -> np.ndarray:
    """Exact neighbour counts ``#{q : |p - q|^2 < r^2}`` (self included) by brute force on a cell grid.

    The reference implementation for tests and the fallback of :func:`radius_outlier_mask`. (N,) int64 for
    ``queries`` (indices into ``points``; all points when ``None``).
    """
    points = _check_points(points)
    n = len(points)
    if queries is None:
        queries = np.arange(n)
    queries = np.asarray(queries, dtype=np.int64)
    if n == 0 or len(queries) == 0:
        return np.zeros(len(queries), dtype=np.int64)
    grid = _CellGrid(points, radius, 1)
    return grid.exact_counts(queries)


def radius_outlier_mask(points: np.ndarray, nb_points: int, radius: float) -> np.ndarray:
    """Open3D ``remove_radius_outlier(nb_points, radius)`` as a keep-mask, exactly (spec §6.2 step 7).

    A point is kept iff ``#{q : |p - q|^2 < radius^2} > nb_points``, the count including the point itself
    (Open3D 0.20 / nanoflann semantics; THOR: ``nb_points=220``, ``radius=0.05`` m).

    Algorithm: cells of size ``radius / 6``; per occupied cell a lower bound (cells wholly inside the ball of
    every point of the cell) and, where that does not keep the cell, an upper bound (cells that can touch it),
    both from z-prefix sums, decide most points. The undecided ones are counted with
    ``cKDTree.query_ball_point`` at ``radius (1 -+ 1e-9)``; a point whose two counts straddle the threshold
    (a distance within 1e-9 relative of the radius) is counted with the exact nanoflann distance expression
    ``(dx*dx + dy*dy) + dz*dz < r*r``.

    Parameters
    ----------
    points:
        (N, 3) float, same unit as ``radius``.

    Returns
    -------
    (N,) bool keep-mask, in input order.
    """
    points = _check_points(points)
    if isinstance(nb_points, bool) or not isinstance(nb_points, (int, np.integer)) or nb_points < 1:
        raise ConfigError(f"outlier nb_points must be an integer >= 1 (THOR: 220), got {nb_points!r}")
    if not (radius > 0 and math.isfinite(radius)):
        raise ConfigError(f"outlier radius must be a finite number > 0 (THOR: 0.05 m), got {radius!r}")
    n = len(points)
    if n <= nb_points:  # nobody can have more than nb_points neighbours
        return np.zeros(n, dtype=bool)
    grid = _CellGrid(points, radius, _CELLS_PER_RADIUS)
    if grid.dense:
        zpre = grid._zprefix()
        keep_cell = grid.cell_bound("inner", zpre=zpre) > nb_points
        maybe = np.flatnonzero(~keep_cell)  # the upper bound only matters where the lower one did not decide
        open_cell = np.zeros(len(keep_cell), dtype=bool)
        if len(maybe):
            open_cell[maybe] = grid.cell_bound("outer", maybe, zpre) > nb_points
        keep_sorted = np.repeat(keep_cell, grid.cell_sizes)  # per point, grid-sorted order
        undecided = grid.order[np.repeat(open_cell, grid.cell_sizes)]
        keep = np.empty(n, dtype=bool)
        keep[grid.order] = keep_sorted
    else:
        keep = np.zeros(n, dtype=bool)
        undecided = np.arange(n)
    if len(undecided):
        keep[undecided] = _exact_above(points, grid, undecided, radius, nb_points)
    return keep


def _exact_above(points: np.ndarray, grid: "_CellGrid", queries: np.ndarray, radius: float,
                 nb_points: int) -> np.ndarray:
    """``count(q) > nb_points`` for the query indices, exact in Open3D's strict semantics."""
    from scipy.spatial import cKDTree

    # The tree's shape does not change the decisions: every count that decides is taken at radius (1 -+ 1e-9),
    # far beyond the rounding of a node bound or a distance, and ties go to the exact count. An unbalanced
    # (sliding-midpoint), non-compact tree with 32-point leaves builds about twice as fast.
    tree = cKDTree(points, leafsize=32, balanced_tree=False, compact_nodes=False)
    q = points[queries]
    lo = np.asarray(tree.query_ball_point(q, radius * (1.0 - 1e-9), return_length=True, workers=1))
    out = lo > nb_points
    rest = np.flatnonzero(~out)
    if len(rest):
        hi = np.asarray(tree.query_ball_point(q[rest], radius * (1.0 + 1e-9), return_length=True, workers=1))
        tie = rest[hi > nb_points]  # a neighbour lies within 1e-9 r of the sphere: decide exactly
        if len(tie):
            out[tie] = grid.exact_counts(queries[tie]) > nb_points
    return out


class _CellGrid:
    """Points sorted into a dense, padded grid of cubic cells of size ``radius / k`` (z fastest).

    ``order``: (N,) the point indices sorted by cell; ``cell_flat``: (M,) the occupied cells' flat indices
    (ascending); ``cell_sizes``: (M,) points per occupied cell; ``starts``: prefix offsets into ``order``.
    """

    def __init__(self, points: np.ndarray, radius: float, k: int):
        self.points = points
        self.radius = float(radius)
        self.r2 = self.radius * self.radius
        n = len(points)
        h = self.radius / k
        lo = col_min(points)
        cell = np.floor((points - lo) / h).astype(np.int64)
        pad = k + 2
        dims = col_max(cell) + 1 + 2 * pad
        self.dense = float(np.prod(dims.astype(np.float64))) <= _MAX_DENSE_CELLS
        if not self.dense:
            # Too large for a dense grid at this resolution: a coarse grid with cell = radius suffices for
            # the exact count (candidates are always the 3x3x3 neighbourhood).
            k = 1
            h = self.radius
            cell = np.floor((points - lo) / h).astype(np.int64)
            pad = 2
            dims = col_max(cell) + 1 + 2 * pad
        self.k, self.h, self.pad = k, h, pad
        self.dims = dims
        cell += pad
        flat = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
        self.order = np.argsort(flat, kind="stable")
        flat_sorted = flat[self.order]
        self.cell_flat, first, self.cell_sizes = np.unique(flat_sorted, return_index=True, return_counts=True)
        self.point_cell = np.repeat(np.arange(len(self.cell_flat)), self.cell_sizes)  # cell id per sorted point
        self.flat_sorted = flat_sorted
        self.sorted_points = points[self.order]
        self.n = n
        # Per-point squared distance is evaluated exactly like nanoflann: ((dx*dx + dy*dy) + dz*dz).

    # -- column stencils ---------------------------------------------------------------------------
    def _columns(self, kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dx, dy, m) of the z-columns of a ball stencil in cell units.

        ``inner``: offsets whose whole cell lies within r of every point of the centre cell,
        ((|dx|+1)^2 + (|dy|+1)^2 + (|dz|+1)^2) <= k^2. ``outer``: offsets whose cell can hold a point within r
        of some point of the centre cell, (g(dx)^2 + g(dy)^2 + g(dz)^2) <= k^2 with g(d) = max(|d| - 1, 0)
        (inclusive bounds, so the lower bound never over-counts and the upper bound never under-counts).
        """
        k = self.k
        rng = np.arange(-(k + 1), k + 2)
        dx, dy = np.meshgrid(rng, rng, indexing="ij")
        dx, dy = dx.ravel(), dy.ravel()
        if kind == "inner":
            rest = k * k - (np.abs(dx) + 1) ** 2 - (np.abs(dy) + 1) ** 2
            ok = rest >= 1
            m = np.floor(np.sqrt(np.maximum(rest, 0))).astype(np.int64) - 1
        else:
            gx, gy = np.maximum(np.abs(dx) - 1, 0), np.maximum(np.abs(dy) - 1, 0)
            rest = k * k - gx ** 2 - gy ** 2
            ok = rest >= 0
            m = np.floor(np.sqrt(np.maximum(rest, 0))).astype(np.int64) + 1
        # Guard against sqrt rounding: enforce the defining inequality on the integer m.
        if kind == "inner":
            while True:
                bad = ok & (m >= 0) & ((np.abs(dx) + 1) ** 2 + (np.abs(dy) + 1) ** 2 + (m + 1) ** 2 > k * k)
                if not bad.any():
                    break
                m[bad] -= 1
            ok &= m >= 0
        return dx[ok], dy[ok], m[ok]

    def _zprefix(self) -> np.ndarray:
        dims = self.dims
        counts = np.zeros(int(np.prod(dims)), dtype=np.int64)
        counts[self.cell_flat] = self.cell_sizes
        # Exclusive z-prefix sums: zpre[x, y, z] = sum of counts[x, y, :z], flattened.
        zpre = np.zeros((dims[0], dims[1], dims[2] + 1), dtype=np.int64)
        np.cumsum(counts.reshape(dims), axis=2, out=zpre[:, :, 1:], dtype=np.int64)
        return zpre.ravel()

    def cell_bound(self, kind: str, cells: np.ndarray | None = None, zpre: np.ndarray | None = None) -> np.ndarray:
        """Lower (``"inner"``) or upper (``"outer"``) bound of the neighbour count of every point of the occupied
        cells ``cells`` (indices into ``cell_flat``; all by default), (M,) int64."""
        dims = self.dims
        zpre = self._zprefix() if zpre is None else zpre
        flat = self.cell_flat if cells is None else self.cell_flat[cells]
        cx = flat // (dims[1] * dims[2])
        cy = (flat // dims[2]) % dims[1]
        cz = flat % dims[2]
        base = (cx * dims[1] + cy) * (dims[2] + 1) + cz  # index of (cx, cy, cz) in zpre
        dx, dy, m = self._columns(kind)
        off = (dx * dims[1] + dy) * (dims[2] + 1)
        return (zpre[base[:, None] + (off + m + 1)[None, :]] - zpre[base[:, None] + (off - m)[None, :]]).sum(axis=1)

    def cell_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds (M,) int64 of the neighbour count of every point of each occupied cell."""
        zpre = self._zprefix()
        return self.cell_bound("inner", zpre=zpre), self.cell_bound("outer", zpre=zpre)

    def exact_counts(self, queries: np.ndarray) -> np.ndarray:
        """Exact counts for point indices ``queries`` (original indexing), chunked ragged evaluation."""
        if len(queries) == 0:
            return np.zeros(0, dtype=np.int64)
        inv = np.empty(self.n, dtype=np.int64)
        inv[self.order] = np.arange(self.n)
        qs = inv[queries]  # positions in sorted order
        dims = self.dims
        # Candidate z-columns: every (dx, dy) whose column can reach within r (the outer stencil).
        dx, dy, m = self._columns("outer")
        col_off = (dx * dims[1] + dy) * dims[2]
        qflat = self.flat_sorted[qs]
        out = np.empty(len(qs), dtype=np.int64)
        # Bound the memory of one chunk: queries x candidates.
        est = max(1, int(np.mean(self.cell_sizes)) * len(dx) * 3)
        chunk = max(1, int(4_000_000 // est))
        for s in range(0, len(qs), chunk):
            q = qs[s:s + chunk]
            f = qflat[s:s + chunk]
            lo_flat = f[:, None] + (col_off - m)[None, :]
            hi_flat = f[:, None] + (col_off + m + 1)[None, :]
            a = np.searchsorted(self.flat_sorted, lo_flat.ravel(), side="left")
            b = np.searchsorted(self.flat_sorted, hi_flat.ravel(), side="left")
            lens = b - a
            total = int(lens.sum())
            owner = np.repeat(np.repeat(np.arange(len(q)), len(dx)), lens)
            # ragged arange: positions a..b-1 for every (query, column)
            starts = np.repeat(a - np.concatenate(([0], np.cumsum(lens)[:-1])), lens)
            cand = starts + np.arange(total)
            d = self.sorted_points[cand] - self.sorted_points[q][owner]
            d2 = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2]
            out[s:s + chunk] = np.bincount(owner, weights=(d2 < self.r2), minlength=len(q)).astype(np.int64)
        return out
